"""Link benchmarks: frame decoder throughput; a 20-device network recorded at full AURA rate.

``UWBC_BENCH_LINK_S`` sets the recording length (default 600 s, the target's 10 minutes).
"""

from __future__ import annotations

import json
import os
import random
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from app.core.site.layout import UwbConfig
from app.link import protocol as P
from app.link.framing import FrameDecoder

DECODER_TARGET_FPS = 50_000
ROOT = Path(__file__).resolve().parents[2]


def _frames(n: int) -> bytes:
    rng = random.Random(1)
    d = P.RxDiag(-80.5, -82.25, 1640, 8000, 8100, 7900, 123, 40, 25.5)
    out = []
    for k in range(n):
        if k % 10 == 9:
            m = P.Heartbeat(k, k * 10, 0, 0, k, True)
        else:
            ts = tuple(rng.randrange(1 << 40) for _ in range(6))
            m = P.Exchange(k, P.Side.RESPONDER, 0x1234, 0x5678, "A1", "A2", k & 0xFFFF, ts,
                           rng.uniform(1, 30), rng.uniform(-5, 5), d)
        out.append(m.encode())
    return b"".join(out)


def _naive_decode(stream: bytes) -> int:
    """Baseline: a byte-at-a-time SLIP decoder with the same checks."""
    import binascii

    n, buf, esc = 0, bytearray(), False
    for b in stream:
        if b == 0xC0:
            if len(buf) >= 6 and binascii.crc_hqx(bytes(buf[:-2]), 0xFFFF) == buf[-2] | (buf[-1] << 8):
                P.decode_message(buf[1], bytes(buf[4:-2]))
                n += 1
            buf.clear()
        elif esc:
            buf.append(0xC0 if b == 0xDC else 0xDB)
            esc = False
        elif b == 0xDB:
            esc = True
        else:
            buf.append(b)
    return n


def bench_decoder() -> bool:
    n = 100_000
    stream = _frames(n)
    dec = FrameDecoder()
    t0 = time.perf_counter()
    framed = sum(len(dec.feed(stream[i:i + 4096])) for i in range(0, len(stream), 4096))
    framing = time.perf_counter() - t0
    dec = FrameDecoder()
    t0 = time.perf_counter()
    got = 0
    for i in range(0, len(stream), 4096):
        for t, p in dec.feed(stream[i:i + 4096]):
            P.decode_message(t, p)
            got += 1
    fast = time.perf_counter() - t0
    part = stream[: len(stream) // 10]
    t0 = time.perf_counter()
    base_n = _naive_decode(part)
    base = time.perf_counter() - t0
    fps, base_fps = got / fast, base_n / base
    print(f"{'framing only (SLIP + CRC)':34s} {framed / framing:12,.0f} frames/s")
    print(f"{'decoder (frames + messages)':34s} {fps:12,.0f} frames/s   target >= {DECODER_TARGET_FPS:,}")
    print(f"{'baseline byte-by-byte decoder':34s} {base_fps:12,.0f} frames/s   ratio {fps / base_fps:5.1f}x")
    assert got == n
    return fps >= DECODER_TARGET_FPS


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench_network(seconds: float) -> bool:
    from app.link.recorder import CsvSpool, Recorder
    from app.store import CalibrationStore

    tmp = Path(tempfile.mkdtemp(prefix="uwbc-bench-"))
    devices = [{"id": f"A{k + 1}", "role": "anchor", "position": [(k % 5) * 6.0, (k // 5) * 6.0, 2.6],
                "usb": True} for k in range(20)]
    site = tmp / "site20.json"
    site.write_text(json.dumps({"name": "bench20", "seed": 11, "uwb": UwbConfig().__dict__ | {},
                                "range_noise_m": 0.03, "devices": devices}))
    ports = tmp / "ports.txt"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    log = (tmp / "sim.log").open("w")
    sim = subprocess.Popen([sys.executable, "-m", "app", "simulate", str(site), "--ports-file", str(ports),
                            "--port-dir", str(tmp / "dev"), "--control", str(tmp / "ctl.sock")],
                           stdout=log, stderr=log, env=env)
    try:
        deadline = time.monotonic() + 60
        while not ports.exists():
            if time.monotonic() > deadline or sim.poll() is not None:
                print("simulator did not start")
                return False
            time.sleep(0.1)
        paths = [line.split()[1] for line in ports.read_text().splitlines()]
        store = CalibrationStore(tmp / "bench.db")
        sid = store.begin_session(kind="record")
        spool = CsvSpool(tmp / "bench.csv")
        rec = Recorder(paths, store.journal(sid, synchronous="NORMAL"), sink=spool)
        rec.open()
        samples = []
        t_start = time.monotonic()
        next_sample = t_start
        while time.monotonic() - t_start < seconds:
            rec.poll(0.2)
            if time.monotonic() >= next_sample:
                samples.append((time.monotonic() - t_start, _rss_mb(), rec.exchanges, rec.lost, rec.queue.qsize(),
                                os.times()))
                next_sample += max(5.0, seconds / 20)
        rec.close()
        spool.finish()
        rec.journal.close()
        from app.link.sim.control import SimControl

        stats = SimControl(tmp / "ctl.sock").stats()
        store.end_session(sid, received=rec.exchanges, lost=rec.lost)
        store.close()
    finally:
        sim.send_signal(signal.SIGTERM)
        sim.wait(30)
        log.close()
    elapsed = samples[-1][0] if samples else seconds
    print(f"{'20 devices, recorded':34s} {seconds:9.0f} s   {rec.exchanges:,} exchanges "
          f"({rec.exchanges / seconds:,.0f}/s, {rec.reports:,} reports)")
    sim_drops = sum(d["dropped"]["total"] for d in stats["devices"].values())
    print(f"{'loss (recorder / simulator)':34s} {rec.lost:9d} / {sim_drops}   target 0")
    prev = None
    for t, rss, n, lost, depth, cpu in samples:
        busy = "" if prev is None else f"  cpu {100 * (cpu.user + cpu.system - prev[1]) / max(t - prev[0], 1e-9):4.0f} %"
        print(f"    t={t:6.0f} s  rss {rss:7.1f} MB  exchanges {n:9,d}  lost {lost}  queue {depth:6d}{busy}")
        prev = (t, cpu.user + cpu.system)
    ref = next((s for s in samples if s[0] >= min(60.0, elapsed / 3)), samples[0])
    half = next((s for s in samples if s[0] >= elapsed / 2), samples[0])
    growth = samples[-1][1] - ref[1]
    late = samples[-1][1] - half[1]
    print(f"{'memory growth after warm-up':34s} {growth:9.1f} MB   target < 30 MB "
          f"(reference: {rec.reports * 400 / 1e6:,.0f} MB if every report were kept)")
    print(f"{'memory growth over the second half':34s} {late:9.1f} MB   target < 10 MB")
    return rec.lost == 0 and sim_drops == 0 and growth < 30.0 and late < 10.0 and rec.exchanges > 0


def main() -> int:
    ok = bench_decoder()
    ok = bench_network(float(os.environ.get("UWBC_BENCH_LINK_S", "600"))) and ok
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
