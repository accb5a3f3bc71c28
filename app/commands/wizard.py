"""``uwbc wizard``: the commissioning wizard (the default command)."""

from __future__ import annotations

import argparse
import os
import sys

from app.errors import InputError
from app.resources import DEMO_SITE


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("wizard", help="the commissioning wizard (default)",
                       description="Open the step-by-step commissioning wizard (docs/wizard.md).")
    p.add_argument("--simulate", metavar="SITE", help="run against the simulated site SITE "
                   f"(site JSON; the demo is {DEMO_SITE})")
    p.add_argument("--db", metavar="PATH", help="calibration database (default: $UWBC_DB, else "
                   "the user's data folder)")
    p.add_argument("--autopilot", action="store_true",
                   help="walk every page with simulated inputs (needs --simulate)")
    p.add_argument("--screenshots", metavar="DIR",
                   help="with --autopilot: save one PNG per page in DIR and export into DIR")
    p.add_argument("--window", metavar="WxH", default="1280x820",
                   help="with --autopilot: the window's size in pixels (default 1280x820; "
                   "the smallest allowed is 1000x700)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="with --simulate: simulated seconds per real second (default 1)")
    p.add_argument("--stop-seconds", type=float, default=3.0, metavar="S",
                   help="time the tag stays at each stop, in device seconds (default 3)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.autopilot and not args.simulate:
        raise InputError("--autopilot needs --simulate SITE")
    if args.screenshots and not args.autopilot:
        raise InputError("--screenshots needs --autopilot")
    window = _window(args.window)
    if args.window != "1280x820" and not args.autopilot:
        raise InputError("--window needs --autopilot")
    if not 0.01 <= args.speed <= 100:
        raise InputError(f"--speed {args.speed:g}: expected 0.01 ... 100")
    if not args.stop_seconds > 0:
        raise InputError(f"--stop-seconds {args.stop_seconds:g}: expected a positive duration")
    if args.simulate:
        from app.core.site.layout import load_site

        load_site(args.simulate)  # a bad site is one line, before any window opens
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if headless and not args.autopilot and os.environ.get("QT_QPA_PLATFORM") != "offscreen":
        print("uwbc wizard: no display available; use 'uwbc commission' for the headless flow",
              file=sys.stderr)
        return 3
    if headless:
        os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    from app.gui.app import run_wizard  # Qt only from here on

    return run_wizard(site=args.simulate, db=args.db, autopilot=args.autopilot,
                      screenshots=args.screenshots, speed=args.speed,
                      stop_seconds=args.stop_seconds, window=window)


def _window(text: str) -> tuple[int, int]:
    """``WxH`` as (width, height) in pixels; one line naming the option when it is not."""
    parts = text.lower().split("x")
    try:
        w, h = (int(v) for v in parts)
    except ValueError:
        raise InputError(f"--window {text}: expected WIDTHxHEIGHT in pixels, e.g. 1366x768") from None
    if not (1000 <= w <= 7680 and 700 <= h <= 4320):
        raise InputError(f"--window {text}: expected 1000x700 ... 7680x4320 (the wizard's "
                         "minimum is 1000x700)")
    return w, h
