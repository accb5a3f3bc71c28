"""Gateway benchmark: a 30-anchor radio-only network at full AURA rate through one gateway.

Every anchor is radio-only; a listener on USB in gateway mode (Finals only) carries every
range to the laptop. The simulation runs ``UWBC_BENCH_GW_SPEED`` times faster than the wall
clock (default 2) for ``UWBC_BENCH_GW_S`` simulated seconds (default 600, ten minutes). Printed
against a baseline from the same run: the ranges the gateway's port delivered against the
Final entries the simulated gateway generated (ratio 1.0: nothing lost on the host side),
and memory after warm-up.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from app.core.site.layout import UwbConfig
from tests.bench.bench_link import ROOT, _rss_mb


def _site(tmp: Path) -> Path:
    devices = [{"id": f"A{k + 1}", "role": "anchor", "position": [(k % 6) * 8.0, (k // 6) * 8.0, 4.0 + 0.1 * (k % 3)],
                "usb": False} for k in range(30)]
    devices.append({"id": "GW", "role": "listener", "position": [20.0, 16.0, 2.0], "usb": True})
    site = tmp / "site30.json"
    site.write_text(json.dumps({"name": "bench30", "seed": 12, "uwb": UwbConfig().__dict__ | {},
                                "range_noise_m": 0.03, "devices": devices}))
    return site


def bench_gateway(sim_seconds: float, speed: float) -> bool:
    from app.link import protocol as P
    from app.link.device import DeviceClient
    from app.link.recorder import CsvSpool, Recorder
    from app.link.sim.control import SimControl
    from app.store import CalibrationStore

    tmp = Path(tempfile.mkdtemp(prefix="uwbc-bench-gw-"))
    ports = tmp / "ports.txt"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    log = (tmp / "sim.log").open("w")
    sim = subprocess.Popen([sys.executable, "-m", "app", "simulate", str(_site(tmp)), "--ports-file", str(ports),
                            "--port-dir", str(tmp / "dev"), "--control", str(tmp / "ctl.sock"),
                            "--speed", f"{speed:g}"], stdout=log, stderr=log, env=env)
    seconds = sim_seconds / speed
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
        rec = Recorder(paths, store.journal(sid, synchronous="NORMAL"), sink=spool, device_rate=speed)
        rec.open()
        DeviceClient(rec.readers[0]).set_monitor(P.Monitor.FINALS)
        samples = []
        t_start = time.monotonic()
        next_sample = t_start
        while time.monotonic() - t_start < seconds:
            rec.poll(0.2)
            if time.monotonic() >= next_sample:
                samples.append((time.monotonic() - t_start, _rss_mb(), rec.exchanges, rec.lost, rec.queue.qsize()))
                next_sample += max(5.0, seconds / 20)
        ctl = SimControl(tmp / "ctl.sock")
        before = ctl.stats()
        rec.close()
        spool.finish()
        rec.journal.close()
        store.end_session(sid, received=rec.exchanges, lost=rec.lost)
        store.close()
    finally:
        sim.send_signal(signal.SIGTERM)
        sim.wait(30)
        log.close()
    gw = before["devices"]["GW"]
    net = before["network"]
    elapsed = samples[-1][0] if samples else seconds
    overheard = rec.state[paths[0]].overheard
    print(f"{'30 radio-only anchors, gateway':34s} {sim_seconds:9.0f} s simulated at {speed:g}x   "
          f"{net['slots']:,} slots ({net['slots'] / before['sim_time_s']:,.0f}/s of at most 200)")
    received = rec.state[paths[0]].loss.received
    sent = gw["generated"] - gw["dropped"]["no_host"] - gw["buffered"]
    print(f"{'ranges relayed over the air':34s} {overheard:12,d}   ({overheard / elapsed:,.0f}/s wall)")
    print(f"{'gateway events received / sent':34s} {received:12,d} / {sent:,}   ratio {received / max(sent, 1):.4f} "
          "(target 1: the rest was still on the line when counted)")
    print(f"{'gateway link':34s} {gw['port']['written_bytes'] / before['sim_time_s'] / 1e3:9.1f} kB/s of "
          "1000 kB/s (USB CDC)")
    print(f"{'loss (recorder / gateway device)':34s} {rec.lost:9d} / {gw['dropped']['overflow']}   target 0")
    for t, rss, n, lost, depth in samples:
        print(f"    t={t:6.0f} s  rss {rss:7.1f} MB  exchanges {n:10,d}  lost {lost}  queue {depth:6d}")
    ref = next((s for s in samples if s[0] >= min(60.0, elapsed / 3)), samples[0])
    half = next((s for s in samples if s[0] >= elapsed / 2), samples[0])
    growth, late = samples[-1][1] - ref[1], samples[-1][1] - half[1]
    print(f"{'memory growth after warm-up':34s} {growth:9.1f} MB   target < 30 MB")
    print(f"{'memory growth over the second half':34s} {late:9.1f} MB   target < 10 MB")
    return rec.lost == 0 and gw["dropped"]["overflow"] == 0 and growth < 30.0 and late < 10.0 and overheard > 0


def main() -> int:
    ok = bench_gateway(float(os.environ.get("UWBC_BENCH_GW_S", "600")),
                       float(os.environ.get("UWBC_BENCH_GW_SPEED", "2")))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
