"""``uwbc record PORT...``: record ranging exchanges into the journal and an exchanges CSV."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from app.commands import SignalFlag

log = logging.getLogger(__name__)

_ROLE_NAMES = {1: "anchor", 2: "listener", 3: "tag"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "record", help="record ranging exchanges from serial ports",
        description="Record the ranging exchanges the devices on PORT... report. Every exchange "
        "is journaled in the calibration database as it arrives; at the end (or on Ctrl-C) the "
        "exchanges CSV is written with one row per exchange.")
    p.add_argument("ports", nargs="*", metavar="PORT",
                   help="serial port paths or URLs (socket://host:port, rfc2217://...); with "
                   "--ports-file also device ids from that file")
    p.add_argument("--ports-file", metavar="FILE",
                   help="'ID PATH' lines, as 'uwbc simulate' writes: all of them, or the PORT ids given")
    p.add_argument("--scan", action="store_true", help="also record from every port with a known UWB USB id")
    p.add_argument("--seconds", type=float, required=True, metavar="S", help="how long to record")
    p.add_argument("-o", "--output", required=True, metavar="OUT.csv", help="exchanges CSV to write")
    p.add_argument("--db", metavar="PATH", help="calibration database (default: the user's data folder)")
    p.add_argument("--baud", type=int, default=921_600, help="line rate of real UARTs (default 921600)")
    p.add_argument("--gateway", action="append", default=[], metavar="ID",
                   help="put the device ID (its label, or its port) in gateway mode first: it then "
                   "reports every Final it overhears, so the ranges of radio-only devices reach "
                   "the laptop (rows marked over_air); repeatable. A listener on USB needs no "
                   "option")
    p.set_defaults(func=run)


#: Longest recording one command accepts [s] (one day).
MAX_SECONDS = 86_400.0
#: A recording stops when every port has been disconnected this long [s] (a re-plugged USB
#: device is back well within it).
ALL_PORTS_GONE_S = 5.0


def _finish(*steps) -> None:
    """Run every clean-up step; re-raise the first failure after all have run."""
    first: BaseException | None = None
    for step in steps:
        if step is None:
            continue
        try:
            step()
        except Exception as exc:  # noqa: BLE001 - re-raised below, after the other steps
            if first is None:
                first = exc
            else:
                log.warning("clean-up after a failed step also failed: %s", exc)
    if first is not None:
        raise first


def _gateway_mode(rec, infos: dict, wanted: list[str]) -> list[str]:
    """Put the --gateway devices in gateway mode (SetMonitor FINALS); their labels.

    InputError (exit 2, before anything is recorded) naming an id that is on none of the ports.
    """
    from app.errors import InputError
    from app.link import protocol as P
    from app.workflow.station import client

    by_label = {i.label: p for p, i in infos.items()}
    done = []
    for g in wanted:
        port = by_label.get(g) or (g if g in infos else None)
        if port is None:
            raise InputError(f"--gateway {g}: no device with that id on the ports recorded "
                             f"(they are {', '.join(sorted(by_label)) or 'none'})")
        reader = next(r for r in rec.readers if r.name == port)
        client(reader).set_monitor(P.Monitor.FINALS)
        label = infos[port].label
        print(f"uwbc record: {label} in gateway mode: it reports every Final it overhears",
              file=sys.stderr, flush=True)
        done.append(label)
    return done


def run(args: argparse.Namespace) -> int:
    from app.core.files.outputs import check_output
    from app.errors import InputError
    from app.link.discovery import candidate_ports, read_ports_file
    from app.link.recorder import CsvSpool, Progress, Recorder
    from app.link.transport import SerialLink
    from app.store import CalibrationStore, default_db_path

    if not args.seconds > 0:
        raise InputError(f"--seconds {args.seconds}: expected a positive duration")
    if not args.seconds <= MAX_SECONDS:
        raise InputError(f"--seconds {args.seconds}: at most {MAX_SECONDS:.0f} s (one day) per recording")
    db_path = Path(args.db) if args.db else default_db_path()
    # Checked before any port is opened: the CSV must never replace the database or an input.
    out = check_output(args.output, [db_path, args.ports_file], "exchanges CSV")
    if args.ports and args.ports_file:
        by_id = {c.device_id: c.path for c in read_ports_file(args.ports_file)}
        ports = [c.path for c in candidate_ports([by_id.get(p, p) for p in args.ports], scan=args.scan)]
    else:
        ports = [c.path for c in candidate_ports(args.ports, args.ports_file, scan=args.scan)]
    if not ports:
        raise InputError("no port to record from: give PORT..., --ports-file or --scan")
    store = CalibrationStore(db_path)
    stop = SignalFlag()  # set from signal handlers: no lock

    def progress(p: Progress) -> None:
        print(f"uwbc record: {p.elapsed_s:6.1f} s  {p.exchanges} exchanges  {p.rate_per_s:.0f}/s  "
              f"lost {p.lost}  ports {p.connected}/{p.ports}", file=sys.stderr, flush=True)

    spool = CsvSpool(out, inputs=[db_path, args.ports_file])
    rec = Recorder(ports, None, link_factory=lambda name: SerialLink(name, args.baud),
                   progress=progress, should_stop=stop.is_set, sink=spool,
                   all_gone_s=ALL_PORTS_GONE_S)
    previous = {s: signal.signal(s, stop.set) for s in (signal.SIGINT, signal.SIGTERM)}
    sid = None
    writer = None
    opened = False
    try:
        infos = rec.open()
        opened = True
        for port, info in infos.items():
            store.upsert_device(info.eui64, short_id=info.label, role=_ROLE_NAMES.get(int(info.role)),
                                board=info.board, antenna=info.antenna, firmware=info.firmware,
                                label=info.label,
                                uwb_config={"channel": info.config.channel, "prf_mhz": info.config.prf_mhz,
                                            "preamble": info.config.preamble,
                                            "data_rate_kbps": info.config.data_rate_kbps})
        gateways = _gateway_mode(rec, infos, args.gateway)
        sid = store.begin_session(kind="record", meta={
            "ports": ports, "seconds": args.seconds,
            "devices": {p: i.label for p, i in infos.items()}, "gateways": gateways})
        writer = store.journal(sid)
        rec.journal = writer
        rec.run(args.seconds)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        # Each step runs even when an earlier one fails (a locked database): the CSV of what
        # was recorded is written first, whatever happens to the journal.
        _finish(rec.close, lambda: spool.finish() if opened else spool.discard(),
                writer.close if writer is not None else None,
                (lambda: store.end_session(sid, received=rec.exchanges, lost=rec.lost,
                                           meta={"ports_summary": rec.summary(),
                                                 **({"stopped": "every port lost",
                                                     "all_ports_lost_at_s": rec.all_gone}
                                                    if rec.all_gone is not None else {})}))
                if sid is not None else None,
                store.close)
    if rec.all_gone is not None:
        print(f"uwbc record: every port lost its device ({len(ports)} of {len(ports)} "
              f"disconnected at {rec.all_gone:.1f} s, none back within {ALL_PORTS_GONE_S:.0f} s): "
              f"recording stopped early; kept {rec.exchanges} exchanges in {out} ({spool.rows} "
              f"rows) and session {sid} in {store.path}", file=sys.stderr)
        return 3
    how = "interrupted; " if stop.is_set() else ""
    print(f"uwbc record: {how}{rec.exchanges} exchanges ({rec.reports} reports) from {len(ports)} "
          f"port(s); lost {rec.lost} events; wrote {out} ({spool.rows} rows); session {sid} in "
          f"{store.path}", file=sys.stderr)
    return 0
