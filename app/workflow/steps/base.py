"""What every step controller shares: its life cycle, the station it works over, its requests.

A step controller holds one step's *procedure* (what to record, when it is enough, what to
compute and to store), without Qt and without threads of its own. Its driver (the wizard's
page, or :func:`app.workflow.steps.driver.drive` for ``uwbc commission``) calls

* :meth:`Step.start` once, when the step is entered;
* :meth:`Step.poll` ``(now, snapshot)`` regularly with the current exchanges;
* :meth:`Step.hands_done` when the technician did what :attr:`Step.request` asked (a human on
  the wizard, the simulator's hands headless), with the laser reading where one is asked;
* :meth:`Step.task_done` / :meth:`Step.task_failed` with the result of :attr:`Step.task`, a
  computation the driver runs where it likes (the wizard: the background runner);
* :meth:`Step.cancel` to stop what runs.

The step says what happened through :meth:`Step.take_messages` (every line for the screen or
stderr) and :attr:`Step.progress`. ``done`` and ``failed`` end it; ``result`` is its product.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from app.core.site.flow import Flow, PageId, Session, Verdict

log = logging.getLogger(__name__)


class StationPort(Protocol):
    """The laptop's side of the devices, as a step sees it (small on purpose).

    A USB station (app.workflow.station.Station), the wizard's link workers and, later, a
    gateway relaying anchors heard over the air implement it.
    """

    def set_ranging(self, active: set[str] | None) -> None:
        """Only the devices in ``active`` range (a pair on the bench); None: every device."""

    def new_phase(self):
        """Collect afresh from now on (the devices were moved); returns the new Collector."""

    def write_calibration(self, device_id: str, record) -> None:
        """Store a calibration record in a device's own memory (raises LinkError)."""


@dataclass(frozen=True)
class HandsRequest:
    """Something only the technician can do: ``action`` with ``args``; ``text`` says it.

    Actions: ``place_pair`` (a, b, distance_m) replies with the laser reading [m];
    ``mount`` (device,) and ``tag_to_stop`` (tag, stop index) reply with nothing.
    ``wait`` False: the step goes on without waiting for the reply.
    """

    action: str
    args: tuple
    text: str
    wait: bool = True


@dataclass(frozen=True)
class Task:
    """A computation the driver runs (off the GUI thread): ``fn(*args, **kwargs)``."""

    name: str
    fn: Callable
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)

    def run(self, progress=None, should_stop=None) -> Any:
        kw = dict(self.kwargs)
        if progress is not None and "progress" in kw:
            kw["progress"] = progress
        if should_stop is not None and "should_stop" in kw:
            kw["should_stop"] = should_stop
        return self.fn(*self.args, **kw)


@dataclass(frozen=True)
class Message:
    """One line for the technician. level: info, warning, error or question."""

    level: str
    text: str


@dataclass(frozen=True)
class StepOptions:
    """How much to record and how long to wait (shared by the wizard and the CLI).

    stop_dwell_s : host seconds the tag stays at a stop (device seconds / simulator speed).
    timeout_s : host seconds to wait for a pair's or a stop's data beyond the dwell.
    """

    pair_exchanges: int = 60
    min_ranges_per_link: int = 10
    stop_dwell_s: float = 1.5
    timeout_s: float = 60.0
    recalibrate: bool = False
    write_devices: bool = False
    reference_clock: str | None = None
    sigma_uwb_m: float | None = None
    heatmap_step_m: float | None = None
    #: (height [m], std [m]) of every tag stop in the survey frame (the tag on a tripod).
    tag_height: tuple[float, float] | None = None
    #: One range offset per device estimated with the positions (app.core.topology.offsets).
    device_offsets: bool = False


@dataclass
class StepContext:
    """What the steps of one commissioning share (mutable: the steps fill it in).

    session/flow : the rules' view (app.core.site.flow). store : the calibration database.
    station : the :class:`StationPort`. progress : the run's resume record
    (app.workflow.steps.resume.RunProgress) or None. radio : the devices' radio
    configuration (app.link.protocol.Config); shape : the RSSI bias shape in force.
    avoid : pairs of devices that cannot see each other (no calibration pair).
    """

    session: Session
    flow: Flow
    store: Any
    station: StationPort
    options: StepOptions = field(default_factory=StepOptions)
    progress: Any = None
    radio: Any = None
    shape: Any = None
    store_session: int | None = None
    avoid: set = field(default_factory=set)
    #: Set by the steps as they finish: pair recordings, the delay fit, the topology data.
    pairs: list = field(default_factory=list)
    delays: Any = None
    exchanges: Any = None
    solve: Any = None
    survey: Any = None
    warnings: list = field(default_factory=list)
    #: How database writes are done: ``defer(fn, *args, **kwargs)`` (app.workflow.steps.writer).
    defer: Callable = field(default=lambda fn, *a, **kw: fn(*a, **kw))

    @property
    def anchors(self) -> list[str]:
        return [d.id for d in self.session.devices if d.role == "anchor"]

    @property
    def tags(self) -> list[str]:
        return [d.id for d in self.session.devices if d.role == "tag"]

    @property
    def ranging(self) -> list[str]:
        return [d.id for d in self.session.devices if d.ranges and d.usb]

    @property
    def uwb_config(self) -> str:
        return self.session.devices[0].uwb_config if self.session.devices else ""

    def bias_shape(self):
        if self.shape is None and self.store is not None:
            self.shape = self.store.default_bias(self.uwb_config)
        return self.shape


class Step:
    """Base of the step controllers (see the module docstring for the protocol)."""

    page_id: PageId = PageId.WELCOME

    def __init__(self, ctx: StepContext) -> None:
        self.ctx = ctx
        self.started = False
        self.done = False
        self.failed = ""
        self.result: Any = None
        self.request: HandsRequest | None = None
        self.task: Task | None = None
        self.progress: tuple[float, str] = (0.0, "")
        self._messages: list[Message] = []

    # --- the protocol ----------------------------------------------------------------------
    def start(self, now: float) -> None:
        """Enter the step (again: a step started once keeps what it recorded)."""
        self.started = True

    def poll(self, now: float, snapshot) -> None:
        """Look at the exchanges collected so far; moves the step on when it is time."""

    def hands_done(self, now: float, value: Any = None) -> None:
        """The technician did :attr:`request` (``value``: the laser reading, if asked)."""
        self.request = None

    def task_done(self, now: float, value: Any) -> None:
        """:attr:`task` finished with ``value``."""
        self.task = None

    def task_failed(self, now: float, message: str) -> None:
        self.task = None
        self.fail(message)

    def cancel(self, now: float) -> None:
        """Stop what runs; what was finished is kept."""
        self.request = None
        self.task = None

    # --- helpers ---------------------------------------------------------------------------
    @property
    def busy(self) -> bool:
        return self.started and not self.done and not self.failed

    def verdict(self) -> Verdict:
        return self.ctx.flow.check(self.page_id, self.ctx.session)

    def say(self, text: str, level: str = "info") -> None:
        log.info("%s: %s", self.page_id.name.lower(), text)
        self._messages.append(Message(level, text))
        if level == "warning":
            self.ctx.warnings.append(text)

    def take_messages(self) -> list[Message]:
        out, self._messages = self._messages, []
        return out

    def fail(self, message: str) -> None:
        self.failed = message
        self.say(message, "error")

    def finish(self, result: Any = None) -> None:
        self.result = result
        self.done = True
        if self.ctx.progress is not None:
            self.ctx.progress.save_state(self.ctx, self.page_id)
