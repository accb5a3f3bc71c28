"""Domain values of the calibration database (frozen dataclasses, units in the names)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any, Mapping

from app.core.ranging.constants import CHANNELS, DATA_RATES_KBPS, PREAMBLES, PRFS_MHZ  # noqa: F401
from app.core.site.layout import UwbConfig  # noqa: F401  (one radio configuration type)
from app.errors import InputError

ROLES = ("anchor", "tag", "listener")

_HEX = set("0123456789ABCDEF")


def normalize_eui64(value: Any) -> str:
    """An EUI-64 as 16 upper-case hex digits; accepts ``01:23:..`` and ``01-23-..`` forms.

    Raises
    ------
    InputError
        When the value is not 8 bytes of hex.
    """
    text = str(value).strip().upper().replace(":", "").replace("-", "")
    if text.startswith("0X"):
        text = text[2:]
    if len(text) != 16 or not set(text) <= _HEX:
        raise InputError(f"device EUI-64 {value!r} is not 16 hex digits (e.g. 0123456789ABCDEF)")
    return text


def utc_now() -> str:
    """Now as ISO 8601 UTC text with microseconds (sorts as time)."""
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def iso_time(value: Any = None) -> str:
    """A timestamp as canonical ISO 8601 UTC text; None means now.

    Accepts datetime (naive = UTC), ISO text, or seconds since the epoch.
    """
    if value is None:
        return utc_now()
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            dt = datetime.fromtimestamp(float(value), tz=timezone.utc)
        except (OverflowError, OSError, ValueError):
            raise InputError(f"time {value!r} is not a possible date (seconds since 1970)") from None
    elif isinstance(value, datetime):
        dt = value
    elif isinstance(value, str) and len(value) <= 64:
        text = value.strip()
        try:
            dt = datetime.fromisoformat(text[:-1] + "+00:00" if text.endswith("Z") else text)
        except ValueError:
            raise InputError(f"time {value!r} is not an ISO 8601 date and time") from None
    else:
        shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
        raise InputError(f"time {shown} is not an ISO 8601 date and time")
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.astimezone(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


@dataclass(frozen=True)
class Device:
    """A device known to the database (identified by its EUI-64)."""

    eui64: str
    short_id: str | None
    role: str | None
    label: str | None = None
    board: str | None = None
    antenna: str | None = None
    firmware: str | None = None
    uwb_config: str | None = None  # canonical key of the configuration it was last seen with
    first_seen: str | None = None
    last_seen: str | None = None


@dataclass(frozen=True)
class HwDelayRecord:
    """Hardware delay X = X_T + X_R (paper eq. 9-11) of one device in one configuration."""

    uid: str
    eui64: str
    uwb_config: str
    delay_ns: float
    std_ns: float | None
    method: str | None
    measured_at: str
    site: str | None = None
    session_uid: str | None = None
    origin: str | None = None

    @property
    def uncertainty(self) -> float:
        """Standard deviation used to rank measurements [ns] (unknown ranks last)."""
        return math.inf if self.std_ns is None else float(self.std_ns)


@dataclass(frozen=True)
class BiasRecord:
    """RSSI-bias coefficients of paper eq. 8 for one device; a1..a3 None when only a4 was fitted.

    bias = a1 tanh(a2 (rssi_dbm + a3)) + a4, with a1 and a4 in m, a2 in 1/dB, a3 in dB.
    """

    uid: str
    eui64: str
    uwb_config: str
    a1: float | None
    a2: float | None
    a3: float | None
    a4: float
    a4_std_m: float | None
    rms_m: float | None
    n: int | None
    method: str | None
    measured_at: str
    site: str | None = None
    session_uid: str | None = None
    origin: str | None = None

    @property
    def uncertainty(self) -> float:
        """Standard deviation of a4 [m]: given, else rms / sqrt(n), else rms (unknown: inf)."""
        if self.a4_std_m is not None:
            return float(self.a4_std_m)
        if self.rms_m is not None and self.n:
            return float(self.rms_m) / math.sqrt(self.n)
        return math.inf if self.rms_m is None else float(self.rms_m)


@dataclass(frozen=True)
class ClockOffsetRecord:
    """Crystal offset of a device [ppm], positive when its clock runs fast.

    ``kind`` "absolute": against a reference clock (paper eq. 5-6), ``reference`` names it;
    "relative": against another device (eq. 5 between two devices), ``reference`` is its id.
    """

    uid: str
    eui64: str
    kind: str
    clock_ppm: float
    std_ppm: float | None
    reference: str | None
    temperature_c: float | None
    measured_at: str
    method: str | None = None
    site: str | None = None
    session_uid: str | None = None
    origin: str | None = None

    @property
    def uncertainty(self) -> float:
        """Standard deviation used to rank measurements [ppm] (unknown ranks last)."""
        return math.inf if self.std_ppm is None else float(self.std_ppm)


@dataclass(frozen=True)
class BiasCoefficients:
    """bias(rssi) = a1 tanh(a2 (rssi_dbm + a3)) + a4 [m] (paper eq. 8), with where each came from.

    a1, a4 in m; a2 in 1/dB; a3 in dB.
    """

    a1: float
    a2: float
    a3: float
    a4: float
    shape_source: str  # "device" (a device-specific fit) or "default" (shipped per configuration)
    a4_source: str     # "device" or "default"


@dataclass(frozen=True)
class Calibration:
    """The values in force for one device and configuration (current records, defaults filled in)."""

    eui64: str
    uwb_config: str
    hw_delay: HwDelayRecord | None
    bias: BiasRecord | None
    coefficients: BiasCoefficients | None
    clock_absolute: ClockOffsetRecord | None
    clock_relative: ClockOffsetRecord | None  # the newest relative measurement, if any

    @property
    def calibrated_at(self) -> str | None:
        """Newest measured_at among the records in force (None: never calibrated)."""
        times = [r.measured_at for r in (self.hw_delay, self.bias, self.clock_absolute) if r]
        return max(times) if times else None


@dataclass(frozen=True)
class SessionRecord:
    """A recording or calibration session as the database keeps it (the commissioning's
    live state is app.core.site.flow.Session)."""

    id: int
    uid: str
    kind: str
    site: str | None
    started_at: str
    ended_at: str | None
    received: int | None
    lost: int | None
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SiteAnchor:
    """A device of a site as the site file lists it; position [m] None when not known."""

    id: str
    role: str | None
    eui64: str | None
    position: tuple[float, float, float] | None
    usb: bool | None
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SurveyPoint:
    """One surveyed device: coordinates [m], None where not measured (height-only rows)."""

    id: str
    x: float | None
    y: float | None
    z: float | None
    std_m: float | None


@dataclass(frozen=True)
class SiteRecord:
    """A site with its devices and its newest survey, as the database keeps it (the site
    file is app.core.site.layout.Site)."""

    name: str
    uwb_config: str | None
    anchors: tuple[SiteAnchor, ...]
    survey: tuple[SurveyPoint, ...]
    survey_at: str | None
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class CommissionedDevice:
    """A device position from a commissioning result: position (3,) [m], covariance (3, 3) [m^2]."""

    id: str
    role: str | None
    position: tuple[float, float, float]
    covariance: tuple[tuple[float, float, float], ...]
    surveyed: bool


@dataclass(frozen=True)
class Commissioning:
    """A stored commissioning result (``solve`` output) of a site."""

    id: int
    uid: str
    site: str
    created_at: str
    session_uid: str | None
    sigma_uwb_m: float | None
    warnings: tuple[str, ...]
    devices: tuple[CommissionedDevice, ...]
    result: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Conflict:
    """Two different calibrations of the same quantity met in an import; one was kept in force."""

    eui64: str
    quantity: str            # hw_delay, bias or clock
    uwb_config: str | None   # None for the clock (it does not depend on the configuration)
    local: str               # value, uncertainty and date of the local record
    imported: str
    kept: str                # "local" or "imported"
    reason: str

    def line(self) -> str:
        """One line for the technician."""
        where = f" ({self.uwb_config})" if self.uwb_config else ""
        return (f"conflict {self.eui64} {self.quantity}{where}: local {self.local}, imported "
                f"{self.imported}: kept {self.kept} ({self.reason})")


@dataclass(frozen=True)
class ImportReport:
    """What an import did; nothing of it is silent."""

    source: str
    devices_added: int
    devices_known: int
    records_added: int
    duplicates: int
    conflicts: tuple[Conflict, ...]
    notes: tuple[str, ...]

    def lines(self) -> list[str]:
        """The report as lines of text."""
        out = [f"imported {self.source}: {self.devices_added} new device(s), "
               f"{self.devices_known} known, {self.records_added} calibration record(s) added, "
               f"{self.duplicates} already present, {len(self.conflicts)} conflict(s)"]
        out += [c.line() for c in self.conflicts]
        out += self.notes
        return out
