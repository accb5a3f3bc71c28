"""The site file of INTERFACES: parse, validate, and fill omitted device properties.

A site describes a (simulated) installation: the shared UWB configuration, every device
with its true position and, optionally, its clock offset and hardware delay. Properties a
site leaves out are drawn from realistic distributions with a generator seeded by the site
seed and the device id, so that a device's drawn values do not change when another device
is added, removed or given explicit values.
"""

from __future__ import annotations

import math
import os
import re
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.core.files.checks import shown
from app.core.ranging.constants import CHANNELS, DATA_RATES_KBPS, PREAMBLES, PRFS_MHZ
from app.core.files.ids import check_id
from app.core.files.textfiles import read_json
from app.errors import InputError

ROLES = ("anchor", "tag", "listener")

#: Longest device id: devices store it as their label (16 bytes on the wire).
MAX_ID_LENGTH = 16
#: Longest site name (it is stored and shown as the site's title).
MAX_NAME_CHARS = 100
#: Omitted clock offsets are drawn uniformly in +-CLOCK_PPM_SPREAD [ppm].
CLOCK_PPM_SPREAD = 5.0
#: Omitted hardware delays are drawn uniformly in +-HW_DELAY_SPREAD_NS [ns].
HW_DELAY_SPREAD_NS = 1.0

_BOARDS = (
    ("DWM1001-DEV", "DWM1001 integrated chip antenna"),
    ("MDEK1001", "DWM1001 integrated chip antenna"),
    ("TREK1000", "TREK1000 original antenna"),
    ("TREK1000", "Taoglas FXUWB10"),
    ("EVB1000", "Taoglas TU.60.3H31"),
)
_FIRMWARES = ("aura-1.4.2", "aura-1.4.3", "aura-1.5.0")


@dataclass(frozen=True)
class UwbConfig:
    """A DW1000 radio configuration; all devices of one site share one."""

    channel: int = 5
    prf_mhz: int = 64
    preamble: int = 128
    data_rate_kbps: int = 6800
    #: TX gain setting [dB], 0 ... 33.5 in 0.5 dB steps (coarse + fine gain of the DW1000).
    tx_power_db: float = 15.0

    def validate(self, where: str = "uwb") -> None:
        """Raise InputError when a value is not a DW1000 setting."""
        if self.channel not in CHANNELS:
            raise InputError(f"{where}.channel: {self.channel} is not a DW1000 channel {CHANNELS}")
        if self.prf_mhz not in PRFS_MHZ:
            raise InputError(f"{where}.prf_mhz: {self.prf_mhz} is not 16 or 64")
        if self.preamble not in PREAMBLES:
            raise InputError(f"{where}.preamble: {self.preamble} is not one of {PREAMBLES}")
        if self.data_rate_kbps not in DATA_RATES_KBPS:
            raise InputError(f"{where}.data_rate_kbps: {self.data_rate_kbps} is not 110, 850 or 6800")
        if not (0.0 <= self.tx_power_db <= 33.5):
            raise InputError(f"{where}.tx_power_db: {self.tx_power_db} is outside 0 ... 33.5 dB")

    # --- the calibration database's key (coefficients are stored per configuration) ---------
    @property
    def key(self) -> str:
        """Canonical text key, e.g. ``ch5-prf64-p128-6800kbps`` (the TX power is not part of it)."""
        return f"ch{self.channel}-prf{self.prf_mhz}-p{self.preamble}-{self.data_rate_kbps}kbps"

    def as_dict(self) -> dict[str, int]:
        """The site-file form ``{"channel":..,"prf_mhz":..,"preamble":..,"data_rate_kbps":..}``."""
        return {"channel": self.channel, "prf_mhz": self.prf_mhz, "preamble": self.preamble,
                "data_rate_kbps": self.data_rate_kbps}

    def checked(self) -> "UwbConfig":
        """Itself, or InputError naming the first value the DW1000 does not have."""
        checks = (("channel", self.channel, CHANNELS), ("PRF [MHz]", self.prf_mhz, PRFS_MHZ),
                  ("preamble length", self.preamble, PREAMBLES),
                  ("data rate [kbit/s]", self.data_rate_kbps, DATA_RATES_KBPS))
        for what, value, allowed in checks:
            if value not in allowed:
                raise InputError(f"UWB {what} {value!r} does not exist on the DW1000 "
                                 f"(one of {', '.join(map(str, allowed))})")
        return self

    @classmethod
    def from_key(cls, key: str) -> "UwbConfig":
        """Parse a canonical key (checked)."""
        m = _KEY_RE.match(str(key).strip())
        if not m:
            raise InputError(f"UWB configuration {key!r} is not of the form ch5-prf64-p128-6800kbps")
        return cls(*(int(g) for g in m.groups())).checked()

    @classmethod
    def coerce(cls, value) -> "UwbConfig":
        """A checked UwbConfig from itself, a site-file dict or a canonical key."""
        if isinstance(value, cls):
            return value.checked()
        if isinstance(value, str):
            return cls.from_key(value)
        if isinstance(value, dict) or hasattr(value, "keys"):
            try:
                return cls(*(_config_int(value[k], k) for k in
                             ("channel", "prf_mhz", "preamble", "data_rate_kbps"))).checked()
            except KeyError as exc:
                raise InputError(f"UWB configuration {dict(value)!r} lacks {exc.args[0]!r}") from None
        raise InputError(f"UWB configuration {value!r} is neither a dict nor a key")


_KEY_RE = re.compile(r"^ch(\d+)-prf(\d+)-p(\d+)-(\d+)kbps$")


def _config_int(value: Any, name: str) -> int:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise InputError(f"UWB configuration {name} {value!r} is not a number") from None
    if not math.isfinite(f) or f != int(f):
        raise InputError(f"UWB configuration {name} {value!r} is not a whole number")
    return int(f)


@dataclass(frozen=True)
class DeviceSpec:
    """One device of a site, every property filled in.

    position_m is (x, y, z) [m]; clock_ppm positive when the crystal runs fast; hw_delay_ns
    is X = X_T + X_R beyond the configured antenna delay (paper eq. 9-11).
    """

    id: str
    role: str
    position_m: tuple[float, float, float]
    usb: bool
    clock_ppm: float
    hw_delay_ns: float
    eui64: str
    short_addr: int
    board: str
    antenna: str
    firmware: str
    #: Temperature of the device's sensor [deg C] (constant in the simulator).
    temperature_c: float


@dataclass(frozen=True)
class NlosLink:
    """Excess path length on one link (both directions) [m]."""

    a: str
    b: str
    extra_m: float


@dataclass(frozen=True)
class Site:
    """A parsed site file."""

    name: str
    seed: int
    uwb: UwbConfig
    range_noise_m: float
    devices: tuple[DeviceSpec, ...]
    #: Stops of the tag path, shape (k, 3) [m] as nested tuples; may be empty.
    tag_path: tuple[tuple[float, float, float], ...]
    nlos: tuple[NlosLink, ...]
    source: str = "<site>"

    def device(self, device_id: str) -> DeviceSpec:
        """The device with this id (InputError if the site has none)."""
        for d in self.devices:
            if d.id == device_id:
                return d
        raise InputError(f"{self.source}: no device '{device_id}' (the site has "
                         f"{', '.join(d.id for d in self.devices)})")

    def extra_m(self, a: str, b: str) -> float:
        """NLOS excess path between a and b [m] (0 for line of sight)."""
        total = 0.0
        for link in self.nlos:
            if {link.a, link.b} == {a, b}:
                total += link.extra_m
        return total

    @property
    def usb_devices(self) -> tuple[DeviceSpec, ...]:
        """Devices connected to the laptop, in site order."""
        return tuple(d for d in self.devices if d.usb)


def _num(value: Any, where: str, *, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: expected a number, got {shown(value)}")
    v = float(value)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise InputError(f"{where}: {v:g} is outside {lo:g} ... {hi:g}")
    return v


def _int(value: Any, where: str) -> int:
    if (isinstance(value, bool) or not isinstance(value, (int, float))
            or (isinstance(value, float) and not math.isfinite(value)) or value != int(value)
            or abs(value) >= 2**63):
        raise InputError(f"{where}: expected an integer, got {shown(value)}")
    return int(value)


def _point(value: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise InputError(f"{where}: expected [x, y, z] in metres, got {shown(value)}")
    x, y, z = (_num(v, f"{where}[{i}]", lo=-1e5, hi=1e5) for i, v in enumerate(value))
    return (x, y, z)


def _ascii(value: Any, where: str, size: int) -> str:
    if not isinstance(value, str) or len(value) > size or any(not (0x20 <= ord(c) <= 0x7E) for c in value):
        raise InputError(f"{where}: expected printable ASCII text of at most {size} characters, "
                         f"got {shown(value)}")
    return value


def _device_rng(seed: int, device_id: str) -> np.random.Generator:
    return np.random.default_rng([seed & 0xFFFFFFFF, zlib.crc32(device_id.encode("utf-8"))])


def _parse_device(raw: Any, i: int, seed: int, src: str) -> DeviceSpec:
    where = f"{src}: devices[{i}]"
    if not isinstance(raw, dict):
        raise InputError(f"{where}: expected an object with id, role and position")
    dev_id = check_id(raw.get("id"), f"{where}.id", MAX_ID_LENGTH)  # a name, never a path
    where = f"{src}: device {dev_id}"
    role = raw.get("role", "anchor")
    if role not in ROLES:
        raise InputError(f"{where}.role: '{role}' is not one of {', '.join(ROLES)}")
    if "position" not in raw:
        raise InputError(f"{where}: missing position [x, y, z]")
    pos = _point(raw["position"], f"{where}.position")
    usb = raw.get("usb", True)
    if not isinstance(usb, bool):
        raise InputError(f"{where}.usb: expected true or false, got {shown(usb)}")
    # Draw every property in a fixed order so given values never shift the drawn ones.
    rng = _device_rng(seed, dev_id)
    drawn_ppm = float(rng.uniform(-CLOCK_PPM_SPREAD, CLOCK_PPM_SPREAD))
    drawn_delay = float(rng.uniform(-HW_DELAY_SPREAD_NS, HW_DELAY_SPREAD_NS))
    eui_low = int(rng.integers(0, 1 << 48))
    board, antenna = _BOARDS[int(rng.integers(0, len(_BOARDS)))]
    firmware = _FIRMWARES[int(rng.integers(0, len(_FIRMWARES)))]
    temperature = float(np.round(rng.uniform(22.0, 31.0), 2))
    ppm = _num(raw["clock_ppm"], f"{where}.clock_ppm", lo=-100, hi=100) if "clock_ppm" in raw else drawn_ppm
    delay = (_num(raw["hw_delay_ns"], f"{where}.hw_delay_ns", lo=-100, hi=100)
             if "hw_delay_ns" in raw else drawn_delay)
    eui = raw.get("eui64", f"DECA{eui_low:012X}")
    if not isinstance(eui, str) or len(eui) != 16 or any(c not in "0123456789ABCDEFabcdef" for c in eui):
        raise InputError(f"{where}.eui64: expected 16 hex digits, got {shown(eui)}")
    eui = eui.upper()
    return DeviceSpec(
        id=dev_id, role=role, position_m=pos, usb=usb, clock_ppm=ppm, hw_delay_ns=delay,
        eui64=eui, short_addr=int(eui[-4:], 16),
        board=_ascii(raw.get("board", board), f"{where}.board", 16),
        antenna=_ascii(raw.get("antenna", antenna), f"{where}.antenna", 32),
        firmware=_ascii(raw.get("firmware", firmware), f"{where}.firmware", 12),
        temperature_c=_num(raw.get("temperature_c", temperature), f"{where}.temperature_c", lo=-40, hi=85),
    )


def parse_site(doc: Any, source: str = "<site>") -> Site:
    """Validate a site document (the parsed JSON) and fill omitted properties from its seed."""
    if not isinstance(doc, dict):
        raise InputError(f"{source}: expected a JSON object with name, seed, uwb and devices")
    seed = _int(doc.get("seed", 0), f"{source}: seed")
    uwb_raw = doc.get("uwb", {})
    if not isinstance(uwb_raw, dict):
        raise InputError(f"{source}: uwb: expected an object with channel, prf_mhz, preamble, data_rate_kbps")
    known = {"channel", "prf_mhz", "preamble", "data_rate_kbps", "tx_power_db"}
    unknown = sorted(set(uwb_raw) - known)
    if unknown:
        raise InputError(f"{source}: uwb: unknown setting '{unknown[0]}' (known: {', '.join(sorted(known))})")
    base = UwbConfig()
    uwb = UwbConfig(
        channel=_int(uwb_raw.get("channel", base.channel), f"{source}: uwb.channel"),
        prf_mhz=_int(uwb_raw.get("prf_mhz", base.prf_mhz), f"{source}: uwb.prf_mhz"),
        preamble=_int(uwb_raw.get("preamble", base.preamble), f"{source}: uwb.preamble"),
        data_rate_kbps=_int(uwb_raw.get("data_rate_kbps", base.data_rate_kbps), f"{source}: uwb.data_rate_kbps"),
        tx_power_db=_num(uwb_raw.get("tx_power_db", base.tx_power_db), f"{source}: uwb.tx_power_db"),
    )
    uwb.validate(f"{source}: uwb")
    noise = _num(doc.get("range_noise_m", 0.03), f"{source}: range_noise_m", lo=0.0, hi=1.0)
    raw_devices = doc.get("devices")
    if not isinstance(raw_devices, list) or not raw_devices:
        raise InputError(f"{source}: devices: expected a non-empty list of devices")
    devices = tuple(_parse_device(d, i, seed, source) for i, d in enumerate(raw_devices))
    seen: dict[str, int] = {}
    addrs: dict[int, str] = {}
    for d in devices:
        if d.id in seen:
            raise InputError(f"{source}: device id '{d.id}' appears twice")
        seen[d.id] = 1
        if d.short_addr in addrs:
            raise InputError(f"{source}: devices {addrs[d.short_addr]} and {d.id} have the same "
                             f"short address {d.short_addr:04X} (last 4 digits of eui64)")
        addrs[d.short_addr] = d.id
    path_raw = doc.get("tag_path", [])
    if not isinstance(path_raw, list):
        raise InputError(f"{source}: tag_path: expected a list of [x, y, z] points")
    tag_path = tuple(_point(p, f"{source}: tag_path[{i}]") for i, p in enumerate(path_raw))
    nlos_raw = doc.get("nlos", [])
    if not isinstance(nlos_raw, list):
        raise InputError(f"{source}: nlos: expected a list of {{from, to, extra_m}}")
    nlos = []
    for i, link in enumerate(nlos_raw):
        where = f"{source}: nlos[{i}]"
        if not isinstance(link, dict):
            raise InputError(f"{where}: expected {{\"from\": .., \"to\": .., \"extra_m\": ..}}")
        a, b = link.get("from"), link.get("to")
        for key, v in (("from", a), ("to", b)):
            if not isinstance(v, str) or v not in seen:
                raise InputError(f"{where}.{key}: no device {shown(v)} in the site")
        if a == b:
            raise InputError(f"{where}: a link needs two different devices, not {a} twice")
        nlos.append(NlosLink(a, b, _num(link.get("extra_m"), f"{where}.extra_m", lo=0.0, hi=100.0)))
    name = doc.get("name", Path(source).stem)
    if not isinstance(name, str) or not 0 < len(name) <= MAX_NAME_CHARS or any(
            ord(c) < 0x20 or 0x7F <= ord(c) < 0xA0 or c in "\u2028\u2029" for c in name):
        raise InputError(f"{source}: name: expected one line of 1 to {MAX_NAME_CHARS} "
                         f"characters, got {shown(name)}")
    return Site(name=str(name), seed=seed, uwb=uwb, range_noise_m=noise, devices=devices,
                tag_path=tag_path, nlos=tuple(nlos), source=source)


def load_site(path: str | os.PathLike[str]) -> Site:
    """Read and validate a site JSON file (InputError naming the file and the key)."""
    p = Path(path)
    doc = read_json(p, "site file")
    return parse_site(doc, source=str(p))


def site_to_json(site: Site) -> dict:
    """The site with every drawn property written out (ground truth for tests and logs)."""
    return {
        "name": site.name, "seed": site.seed,
        "uwb": {"channel": site.uwb.channel, "prf_mhz": site.uwb.prf_mhz, "preamble": site.uwb.preamble,
                "data_rate_kbps": site.uwb.data_rate_kbps, "tx_power_db": site.uwb.tx_power_db},
        "range_noise_m": site.range_noise_m,
        "devices": [{"id": d.id, "role": d.role, "position": list(d.position_m), "usb": d.usb,
                     "hw_delay_ns": d.hw_delay_ns, "clock_ppm": d.clock_ppm, "eui64": d.eui64,
                     "board": d.board, "antenna": d.antenna, "firmware": d.firmware,
                     "temperature_c": d.temperature_c} for d in site.devices],
        "tag_path": [list(p) for p in site.tag_path],
        "nlos": [{"from": n.a, "to": n.b, "extra_m": n.extra_m} for n in site.nlos],
    }
