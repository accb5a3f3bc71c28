"""One module per ``uwbc`` sub-command.

Each module defines ``register(subparsers)``, which adds its parser and sets
``func=run`` where ``run(args) -> int`` returns the exit code. Modules stay thin: they parse,
call core/link/store, and write files.
"""



class SignalFlag:
    """Set by a signal handler (``signal.signal(SIGTERM, flag.set)``), read by the work it
    stops (``should_stop=flag.is_set``): a plain attribute, no lock. ``threading.Event.set``
    takes a lock, and a second signal arriving while the first handler holds it (Ctrl-C
    twice, SIGTERM from the owner and from the kernel) deadlocks the process on it."""

    def __init__(self) -> None:
        self.flag = False

    def set(self, *_signal_args) -> None:
        self.flag = True

    def is_set(self) -> bool:
        return self.flag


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
