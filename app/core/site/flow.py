"""The commissioning flow: the step order and the "can I go on?" rules, without Qt.

A :class:`Session` holds what the commissioning has established so far (connected devices,
calibrations, tag stops, the survey check, the solve result, the exports). :class:`Flow`
reads a session and answers, for each step, whether the technician may go on and why not,
in plain words. The wizard, the headless ``uwbc commission`` and the tests share it.

The steps follow the paper's procedure: device calibration (Section II), then topology
discovery from anchor-to-anchor and anchor-to-tag ranges, geometric alignment with a few
surveyed anchors (Section III-B/C, eq. 16), the predicted localization uncertainty
(Section III-E, eq. 18), and the export.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace
from enum import IntEnum

from app.core.site.acceptance import Acceptance

#: Anchors the survey needs with x, y and z measured (paper Section III-A, step 4).
MIN_SURVEYED_ANCHORS = 4
#: Tag stops the topology needs (each seen by enough anchors).
MIN_TAG_STOPS = 4
#: A tag stop counts when this many anchors ranged to the tag there ...
MIN_ANCHORS_PER_STOP = 4
#: ... each with at least this many ranges.
MIN_RANGES_PER_LINK = 10
#: Anchors needed to locate anything in 3-D and to align it.
MIN_ANCHORS = 4
#: An anchor needs ranges to this many other devices to be located.
MIN_PARTNERS = 3
#: Share of verification points that must lie within their predicted 3-sigma.
MIN_VERIFIED_SHARE = 0.9


class PageId(IntEnum):
    """The steps of the commissioning, in order (also the wizard's page ids)."""

    WELCOME = 0
    CONNECT = 1
    DEVICE_CAL = 2
    TOPOLOGY = 3
    SURVEY = 4
    UNCERTAINTY = 5
    VERIFY = 6
    EXPORT = 7


TITLES = {
    PageId.WELCOME: "Welcome",
    PageId.CONNECT: "Connect the devices",
    PageId.DEVICE_CAL: "Device calibration",
    PageId.TOPOLOGY: "Topology discovery",
    PageId.SURVEY: "Surveyed anchors",
    PageId.UNCERTAINTY: "Localization uncertainty",
    PageId.VERIFY: "Verification points",
    PageId.EXPORT: "Export",
}


@dataclass(frozen=True)
class DeviceStatus:
    """A device as the commissioning knows it.

    ``usb`` True for a device on a port of this laptop; False for one only heard over the air
    (its label appears in the exchanges). ``uwb_config`` is the configuration key
    (``ch5-prf64-p128-6800kbps``), "" when unknown (radio-only devices).
    """

    id: str
    role: str  # anchor, tag or listener
    usb: bool = True
    eui64: str = ""
    port: str = ""
    firmware: str = ""
    board: str = ""
    uwb_config: str = ""
    connected: bool = True
    #: The calibration database has a hardware delay for this device and configuration.
    known_delay: bool = False

    @property
    def ranges(self) -> bool:
        """True for devices that take part in two-way ranging (anchors and tags)."""
        return self.role in ("anchor", "tag")


@dataclass(frozen=True)
class DeviceCal:
    """The calibration of one device in force for this commissioning.

    source: ``measured`` (now), ``database`` (a previous calibration), ``none``.
    """

    id: str
    delay_ns: float
    std_ns: float
    source: str
    clock_ppm: float | None = None
    clock_kind: str = ""


@dataclass(frozen=True)
class StopStatus:
    """One tag stop: how many ranges each anchor recorded to the tag there."""

    id: str
    index: int
    ranges_per_anchor: tuple[tuple[str, int], ...] = ()

    def anchors_with(self, at_least: int = MIN_RANGES_PER_LINK) -> int:
        """Anchors with at least ``at_least`` ranges to this stop."""
        return sum(1 for _, n in self.ranges_per_anchor if n >= at_least)


@dataclass(frozen=True)
class SurveyStatus:
    """Outcome of checking the survey table (app.workflow.survey)."""

    full: tuple[str, ...] = ()
    height_only: tuple[str, ...] = ()
    errors: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class ResultStatus:
    """Summary of the newest solve."""

    success: bool
    message: str
    surveyed: bool
    anchors: int = 0
    outliers: int = 0
    worst_sigma3_m: float = float("nan")
    warnings: tuple[str, ...] = ()


@dataclass
class Session:
    """What the commissioning has established so far (mutable; values inside are frozen)."""

    site: str = ""
    simulated: bool = False
    devices: tuple[DeviceStatus, ...] = ()
    calibrations: dict[str, DeviceCal] = field(default_factory=dict)
    #: The technician chose to go on with devices that have no hardware delay (zero used).
    accept_uncalibrated: bool = False
    stops: dict[str, StopStatus] = field(default_factory=dict)
    #: Anchor id -> the other anchors it has enough ranges to.
    anchor_links: dict[str, tuple[str, ...]] = field(default_factory=dict)
    survey: SurveyStatus | None = None
    topology: ResultStatus | None = None
    result: ResultStatus | None = None
    #: The survey judged against the ranges (app.core.site.acceptance) for the newest result.
    acceptance: Acceptance | None = None
    exported: tuple[str, ...] = ()
    #: Verification points: (id, passed) of each point measured (None: not measured).
    verification: tuple[tuple[str, bool], ...] | None = None
    #: The technician chose to go on without verification points ...
    skip_verification: bool = False
    #: ... or to go on although too many points lie outside their predicted 3-sigma.
    accept_failed_verification: bool = False

    def device(self, device_id: str) -> DeviceStatus | None:
        for d in self.devices:
            if d.id == device_id:
                return d
        return None

    def set_connected(self, device_id: str, connected: bool) -> None:
        """Record that a device's link was lost or came back."""
        self.devices = tuple(replace(d, connected=connected) if d.id == device_id else d
                             for d in self.devices)

    @property
    def anchors(self) -> tuple[DeviceStatus, ...]:
        return tuple(d for d in self.devices if d.role == "anchor")

    @property
    def ranging_devices(self) -> tuple[DeviceStatus, ...]:
        return tuple(d for d in self.devices if d.ranges)

    def uncalibrated(self, usb: bool = True) -> tuple[str, ...]:
        """Ranging devices (on USB, or only heard over the air) without a hardware delay."""
        return tuple(d.id for d in self.ranging_devices if d.usb == usb and (
            d.id not in self.calibrations or self.calibrations[d.id].source == "none"))


@dataclass(frozen=True)
class Verdict:
    """Whether a step is complete: ``blockers`` say why not, ``warnings`` what to look at,
    ``notes`` what is worth knowing but needs no action (a delay taken from the database)."""

    ok: bool
    blockers: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    @classmethod
    def of(cls, blockers: list[str], warnings: list[str], notes: list[str] = ()) -> "Verdict":
        return cls(not blockers, tuple(blockers), tuple(warnings), tuple(notes))


def _names(ids, limit: int = 6) -> str:
    ids = list(ids)
    text = ", ".join(ids[:limit])
    return text + (f" and {len(ids) - limit} more" if len(ids) > limit else "")


def device_findings(devices: tuple[DeviceStatus, ...]) -> Verdict:
    """Consistency of the connected devices: one configuration, unique ids, roles, firmware."""
    blockers: list[str] = []
    warnings: list[str] = []
    usb = [d for d in devices if d.usb]
    if not usb:
        return Verdict.of(["no device is connected: plug the anchors in over USB "
                           "(or type a port path)"], [])
    configs = Counter(d.uwb_config for d in usb if d.uwb_config)
    if len(configs) > 1:
        main = configs.most_common(1)[0][0]
        odd = [f"{d.id} ({d.uwb_config})" for d in usb if d.uwb_config and d.uwb_config != main]
        blockers.append(f"mixed UWB configurations: most devices use {main}, but "
                        f"{_names(odd)} do not; a site needs one configuration for every device")
    ids = Counter(d.id for d in devices)
    dup = sorted(i for i, n in ids.items() if n > 1)
    if dup:
        blockers.append(f"device id {_names(dup)} is used by more than one device; give every "
                        "device its own id")
    euis = Counter(d.eui64 for d in usb if d.eui64)
    twice = sorted(e for e, n in euis.items() if n > 1)
    if twice:
        blockers.append(f"the same device ({_names(twice)}) answers on two ports; "
                        "connect each device once")
    lost = [d.id for d in usb if not d.connected]
    if lost:
        blockers.append(f"no link to {_names(lost)}: check the USB cable (the wizard carries on "
                        "when it is back)")
    firmwares = Counter(d.firmware for d in usb if d.firmware)
    if len(firmwares) > 1:
        parts = "; ".join(f"{fw}: {_names(sorted(d.id for d in usb if d.firmware == fw))}"
                          for fw, _ in firmwares.most_common())
        warnings.append(f"firmware versions differ ({parts}); update them to one version if "
                        "ranging misbehaves")
    anchors = [d for d in devices if d.role == "anchor"]
    if len(anchors) < MIN_ANCHORS:
        blockers.append(f"only {len(anchors)} anchor(s); at least {MIN_ANCHORS} are needed to "
                        "locate tags in 3-D")
    if not any(d.role == "tag" for d in devices):
        warnings.append("no tag found: topology discovery needs a tag carried to several stops")
    return Verdict.of(blockers, warnings)


class Flow:
    """Step order and the "can I go on?" rules over a :class:`Session`."""

    order: tuple[PageId, ...] = tuple(PageId)

    def __init__(self, *, min_tag_stops: int = MIN_TAG_STOPS,
                 min_ranges_per_link: int = MIN_RANGES_PER_LINK,
                 max_sigma3_m: float | None = None) -> None:
        self.min_tag_stops = min_tag_stops
        self.min_ranges_per_link = min_ranges_per_link
        self.max_sigma3_m = max_sigma3_m

    def next_page(self, page: PageId) -> PageId | None:
        """The step after ``page`` (None after the last)."""
        k = self.order.index(page)
        return self.order[k + 1] if k + 1 < len(self.order) else None

    def check(self, page: PageId, s: Session) -> Verdict:
        """May the technician leave ``page``? Blockers and warnings in plain words."""
        return getattr(self, f"_check_{PageId(page).name.lower()}")(s)

    def first_blocked(self, s: Session) -> tuple[PageId, Verdict] | None:
        """The first step whose rules are not met, with its verdict (None: all done)."""
        for page in self.order:
            v = self.check(page, s)
            if not v.ok:
                return page, v
        return None

    # --- the rules -----------------------------------------------------------------------
    def _check_welcome(self, s: Session) -> Verdict:
        return Verdict(True)

    def _check_connect(self, s: Session) -> Verdict:
        return device_findings(s.devices)

    def _check_device_cal(self, s: Session) -> Verdict:
        blockers: list[str] = []
        warnings: list[str] = []
        missing = s.uncalibrated()
        if missing and not s.accept_uncalibrated:
            blockers.append(f"{_names(missing)} {'has' if len(missing) == 1 else 'have'} no "
                            "hardware delay yet: calibrate them (or choose to go on "
                            "uncalibrated, with ranges up to tens of centimetres long)")
        elif missing:
            warnings.append(f"going on without hardware delays for {_names(missing)} "
                            "(zero assumed)")
        radio = s.uncalibrated(usb=False)
        if radio:
            warnings.append(f"{_names(radio)}: not on USB, so not calibrated here (zero "
                            "hardware delay assumed)")
        known = [c.id for c in s.calibrations.values() if c.source == "database"]
        notes = []
        if known:
            notes.append(f"{_names(sorted(known))}: hardware delay from the calibration "
                         "database (calibrated before for this configuration)")
        return Verdict.of(blockers, warnings, notes)

    def _check_topology(self, s: Session) -> Verdict:
        blockers: list[str] = []
        warnings: list[str] = []
        good = [st for st in s.stops.values()
                if st.anchors_with(self.min_ranges_per_link) >= MIN_ANCHORS_PER_STOP]
        if len(good) < self.min_tag_stops:
            blockers.append(f"{len(good)} of at least {self.min_tag_stops} tag stops recorded "
                            f"(a stop counts when {MIN_ANCHORS_PER_STOP} anchors have "
                            f"{self.min_ranges_per_link} ranges to the tag there)")
        weak = [st.id for st in s.stops.values() if st not in good]
        if weak:
            warnings.append(f"tag stop {_names(weak)} is seen by fewer than "
                            f"{MIN_ANCHORS_PER_STOP} anchors; it helps little")
        few = sorted(a.id for a in s.anchors if len(s.anchor_links.get(a.id, ())) < MIN_PARTNERS)
        if s.anchors and few:
            blockers.append(f"anchor {_names(few)} has ranges to fewer than {MIN_PARTNERS} other "
                            "anchors; keep the anchors ranging (check power and line of sight)")
        if s.topology is not None and not s.topology.success:
            blockers.append(f"topology discovery failed: {s.topology.message}")
        if s.topology is not None:
            warnings += list(s.topology.warnings)
        return Verdict.of(blockers, warnings)

    def _check_survey(self, s: Session) -> Verdict:
        if s.survey is None:
            return Verdict.of([f"enter the surveyed positions of at least "
                               f"{MIN_SURVEYED_ANCHORS} anchors"], [])
        blockers = list(s.survey.errors)
        if len(s.survey.full) < MIN_SURVEYED_ANCHORS:
            blockers.append(f"{len(s.survey.full)} anchor(s) with x, y and z surveyed; at least "
                            f"{MIN_SURVEYED_ANCHORS} are needed for the geometric alignment")
        return Verdict.of(blockers, list(s.survey.warnings))

    def _check_uncertainty(self, s: Session) -> Verdict:
        r = s.result
        if r is None:
            return Verdict.of(["no solve with the survey yet: wait for the first result"], [])
        bad = s.acceptance is not None and not s.acceptance.ok
        if not r.success:
            return Verdict.of([f"the solve failed: {r.message}"]
                              + (list(s.acceptance.messages) if bad else []), list(r.warnings))
        if not r.surveyed:
            return Verdict.of(["the newest solve has no survey; wait for the aligned result"], [])
        warnings = list(r.warnings)
        a = s.acceptance
        if a is None:
            return Verdict.of(["the survey is being checked against the ranges"], warnings)
        if not a.ok:
            return Verdict.of(["the survey contradicts the ranges, so the site cannot be "
                               "accepted: correct the survey rows named below"]
                              + list(a.messages), warnings)
        if r.outliers:
            warnings.append(f"{r.outliers} range(s) rejected as outliers (NLOS or reflections)")
        if self.max_sigma3_m is not None and not (r.worst_sigma3_m <= self.max_sigma3_m):
            warnings.append(f"the worst covered 3-sigma error is {r.worst_sigma3_m:.3f} m, above "
                            f"the {self.max_sigma3_m:.3f} m asked for: add an anchor where the "
                            "map is brightest, or record more tag stops")
        return Verdict.of([], warnings)

    def _check_verify(self, s: Session) -> Verdict:
        v = s.verification
        if v is None:
            if s.skip_verification:
                return Verdict.of([], ["no verification points: the accuracy is predicted, not "
                                       "measured"])
            return Verdict.of(["put the tag on the tape-measured verification points (or choose "
                               "to go on without)"], [])
        if not v:
            return Verdict.of(["no verification point was measured"], [])
        ok = sum(1 for _, passed in v if passed)
        failed = [p for p, passed in v if not passed]
        line = (f"{ok} of {len(v)} verification points within their predicted 3-sigma")
        if ok < MIN_VERIFIED_SHARE * len(v):
            text = (f"{line}, fewer than {100 * MIN_VERIFIED_SHARE:.0f} %: the site is not "
                    f"accepted (outside: {_names(failed)}); check the survey and the anchors near "
                    "those points")
            if s.accept_failed_verification:
                return Verdict.of([], [text])
            return Verdict.of([text], [])
        if failed:  # accepted, but some points are worth a look
            return Verdict.of([], [f"{line}; outside: {_names(failed)}"])
        return Verdict.of([], [], [line])

    def _check_export(self, s: Session) -> Verdict:
        if not s.exported:
            return Verdict.of(["nothing exported yet"], [])
        return Verdict(True)
