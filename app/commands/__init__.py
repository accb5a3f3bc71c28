"""One module per ``uwbc`` sub-command.

Each module defines ``register(subparsers)``, which adds its parser and sets
``func=run`` where ``run(args) -> int`` returns the exit code. Modules stay thin: they parse,
call core/link/store, and write files.
"""

# Order shown in ``uwbc --help``.
COMMAND_MODULES = (
    "wizard",
    "simulate",
    "record",
    "twr",
    "hw_delay",
    "rss_fit",
    "solve",
    "heatmap",
    "commission",
    "check",
    "export",
    "devices",
    "pans_record",
)
