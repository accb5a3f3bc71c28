"""The ``uwbc`` command: parses arguments and dispatches to ``app.commands.<name>``.

Errors meant for the user (``app.errors.UwbcError`` and ``ValueError`` from input checks)
become one line on stderr and the exit code of INTERFACES; never a traceback for bad input.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from app import __version__
from app.commands import COMMAND_MODULES
from app.errors import InputError, UwbcError, one_line

log = logging.getLogger(__name__)


class _Parser(argparse.ArgumentParser):
    """argparse with exit code 2 and a one-line error (argparse already uses 2)."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse override
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser with every available sub-command registered, or with only the
    command module ``only`` (importing every command's libraries costs a second)."""
    parser = _Parser(
        prog="uwbc",
        description="Commission DW1000 UWB anchors: device calibration, topology discovery, "
        "geometric alignment and localization uncertainty.",
    )
    parser.add_argument("--version", action="version", version=f"uwbc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES if only is None else (only,):
        try:
            module = importlib.import_module(f"app.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"app.commands.{name}":
                continue  # command not part of this build
            raise
        module.register(sub)
    return parser


def _has_command(parser: argparse.ArgumentParser, name: str) -> bool:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return name in action.choices
    return False


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``uwbc``; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv == ["--version"]:  # answered before the sub-commands (numpy, scipy) are imported
        print(f"uwbc {__version__}")
        return 0
    first = argv[0].replace("-", "_") if argv else ""
    parser = build_parser(only=first if first in COMMAND_MODULES else None)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        if args.command is None and _has_command(parser, "wizard"):
            args = parser.parse_args(["wizard", *argv])  # bare ``uwbc`` opens the wizard
        else:
            parser.print_help()
            return 2
    try:
        return int(args.func(args) or 0)
    except UwbcError as exc:
        print(f"uwbc {args.command}: {one_line(str(exc))}", file=sys.stderr)
        return exc.exit_code
    except (ValueError, OSError) as exc:
        if args.debug:
            raise
        print(f"uwbc {args.command}: {one_line(str(InputError(str(exc))))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"uwbc {args.command}: interrupted", file=sys.stderr)
        return 130
