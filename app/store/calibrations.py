"""Device calibrations: hardware delay, RSSI-bias coefficients, clock offsets, with history.

A new local measurement is put in force for its device and configuration when it is the
newest; older ones stay as history. ``current_calibration`` returns what is in force with the
shipped defaults (``bias_defaults``, seeded from ``rssi_bias_defaults.json``) filled in.
"""

from __future__ import annotations

import math
import sqlite3
import uuid
from dataclasses import dataclass, replace
from typing import Any, Mapping

from app.core.ranging.defaults import band_of
from app.errors import InputError
from app.store.base import guarded
from app.store.values import (BiasCoefficients, BiasRecord, Calibration, ClockOffsetRecord,
                              HwDelayRecord, UwbConfig, iso_time, normalize_eui64, utc_now)

ConfigLike = UwbConfig | Mapping[str, Any] | str

HW_COLS = ("h.uid, d.eui64, h.uwb_config, h.delay_ns, h.std_ns, h.method, h.measured_at, "
           "h.site, h.session_uid, h.origin")
BIAS_COLS = ("b.uid, d.eui64, b.uwb_config, b.a1, b.a2, b.a3, b.a4, b.a4_std_m, b.rms_m, b.n, "
             "b.method, b.measured_at, b.site, b.session_uid, b.origin")
CLOCK_COLS = ("c.uid, d.eui64, c.kind, c.clock_ppm, c.std_ppm, c.reference, c.temperature_c, "
              "c.measured_at, c.method, c.site, c.session_uid, c.origin")

# Bounds beyond which a value cannot be a DW1000 measurement (typing errors, wrong units).
MAX_DELAY_NS = 1000.0      # 300 m of range
MAX_CLOCK_PPM = 100.0      # crystals are specified to +-20 ppm
MAX_A4_M = 10.0

#: Method of a hardware delay estimated with the positions from the ranges of a site
#: (``uwbc solve --device-offsets --store-offsets``): it ranks below a measured delay (any
#: other method, e.g. ``hw-delay`` pairs at laser distances), which it never displaces.
TOPOLOGY_METHOD = "topology"


def method_rank(method: str | None) -> int:
    """Rank of a hardware-delay method: 0 for a topology estimate, 1 for a measurement."""
    return 0 if method == TOPOLOGY_METHOD else 1


@dataclass(frozen=True)
class StoredDelay:
    """Outcome of :meth:`CalibrationsMixin.record_topology_delay`: the record, whether it
    is in force now, and the record kept in force instead (a measured one, or a newer
    topology estimate), else None."""

    record: HwDelayRecord
    in_force: bool
    kept: HwDelayRecord | None = None


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def finite(value: Any, what: str, *, low: float = -math.inf, high: float = math.inf,
           optional: bool = False) -> float | None:
    """A finite float within [low, high], or InputError naming ``what``."""
    if value is None:
        if optional:
            return None
        raise InputError(f"{what} is missing")
    if isinstance(value, (bool, str, bytes)):
        raise InputError(f"{what} {_short(value)} is not a number")
    try:
        f = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{what} {_short(value)} is not a number") from None
    if not math.isfinite(f) or not low <= f <= high:
        raise InputError(f"{what} {_short(value)} is impossible (expected {low:g} to {high:g})")
    return f


class CalibrationsMixin:
    """Calibration methods of :class:`app.store.CalibrationStore`."""

    # -- writing ----------------------------------------------------------------------------
    @guarded
    def record_hw_delay(self, eui64: str, uwb_config: ConfigLike, delay_ns: float,
                        std_ns: float | None = None, method: str | None = "hw-delay",
                        site: str | None = None, session: int | str | None = None,
                        measured_at: Any = None) -> HwDelayRecord:
        """Store a hardware delay X = X_T + X_R [ns] (paper eq. 9-11) with its std [ns]. A
        record of a lower :func:`method_rank` than the one in force (a topology estimate over
        a measurement) goes to the history only."""
        rec = self._hw_record(eui64, uwb_config, delay_ns, std_ns, method, site, measured_at)
        return self._record_hw(rec, session).record

    @guarded
    def record_topology_delay(self, eui64: str, uwb_config: ConfigLike, delay_ns: float,
                              std_ns: float | None, site: str | None = None,
                              session: int | str | None = None,
                              measured_at: Any = None) -> StoredDelay:
        """Store a hardware delay X [ns] estimated from a site's ranges with the positions
        (method :data:`TOPOLOGY_METHOD`). It goes in force only over nothing or another
        topology estimate (when newest); a measured delay in force stays in force (the
        estimate is history then, and ``kept`` names the measured record)."""
        return self._record_hw(self._hw_record(eui64, uwb_config, delay_ns, std_ns,
                                               TOPOLOGY_METHOD, site, measured_at), session)

    def _hw_record(self, eui64, uwb_config, delay_ns, std_ns, method, site,
                   measured_at) -> HwDelayRecord:
        eui, cfg = normalize_eui64(eui64), UwbConfig.coerce(uwb_config).key
        return HwDelayRecord(
            uid=uuid.uuid4().hex, eui64=eui, uwb_config=cfg,
            delay_ns=finite(delay_ns, f"device {eui}: delay_ns", low=-MAX_DELAY_NS, high=MAX_DELAY_NS),
            std_ns=finite(std_ns, f"device {eui}: std_ns", low=0, high=MAX_DELAY_NS, optional=True),
            method=_text(method), measured_at=iso_time(measured_at), site=_text(site))

    def _record_hw(self, rec: HwDelayRecord, session: int | str | None) -> StoredDelay:
        """Insert a hardware-delay record; in force when newest, unless the record in force
        has a higher :func:`method_rank` (then history only)."""
        with self._tx() as conn:
            rec = _with_session(rec, self._session_uid(conn, session))
            current = _one(conn, HwDelayRecord, f"SELECT {HW_COLS} FROM hw_delays h JOIN devices "
                           "d ON d.id = h.device_id WHERE d.eui64 = ? AND h.uwb_config = ? AND "
                           "h.is_current", (rec.eui64, rec.uwb_config))
            outranked = current is not None and method_rank(current.method) > method_rank(rec.method)
            self._insert_hw(conn, rec, origin=None,
                            make_current="never" if outranked else "if-newest")
            row = conn.execute("SELECT is_current FROM hw_delays WHERE uid = ?",
                               (rec.uid,)).fetchone()
        in_force = bool(row and row[0])
        return StoredDelay(rec, in_force, None if in_force else current)

    @guarded
    def record_bias(self, eui64: str, uwb_config: ConfigLike, a4: float,
                    a1: float | None = None, a2: float | None = None, a3: float | None = None,
                    rms_m: float | None = None, n: int | None = None,
                    a4_std_m: float | None = None, method: str | None = "rss-fit",
                    site: str | None = None, session: int | str | None = None,
                    measured_at: Any = None) -> BiasRecord:
        """Store RSSI-bias coefficients of paper eq. 8: a4 alone, or a1..a4 of a device fit.

        Takes the keys of ``uwbc rss-fit`` output (a1, a2, a3, a4 [m], rms_m, n) directly.
        """
        eui, cfg = normalize_eui64(eui64), UwbConfig.coerce(uwb_config).key
        shape = (a1, a2, a3)
        if any(v is None for v in shape) and any(v is not None for v in shape):
            raise InputError(f"device {eui}: give a1, a2 and a3 together, or only a4")
        if n is not None and (isinstance(n, bool) or int(n) != n or n < 0):
            raise InputError(f"device {eui}: sample count n {n!r} is not a whole number >= 0")
        rec = BiasRecord(
            uid=uuid.uuid4().hex, eui64=eui, uwb_config=cfg,
            a1=finite(a1, f"device {eui}: a1", low=-MAX_A4_M, high=MAX_A4_M, optional=True),
            a2=finite(a2, f"device {eui}: a2", optional=True),
            a3=finite(a3, f"device {eui}: a3", optional=True),
            a4=finite(a4, f"device {eui}: a4", low=-MAX_A4_M, high=MAX_A4_M),
            a4_std_m=finite(a4_std_m, f"device {eui}: a4_std_m", low=0, high=MAX_A4_M, optional=True),
            rms_m=finite(rms_m, f"device {eui}: rms_m", low=0, high=MAX_A4_M, optional=True),
            n=None if n is None else int(n), method=_text(method),
            measured_at=iso_time(measured_at), site=_text(site))
        with self._tx() as conn:
            rec = _with_session(rec, self._session_uid(conn, session))
            self._insert_bias(conn, rec, origin=None, make_current="if-newest")
        return rec

    @guarded
    def record_clock_offset(self, eui64: str, clock_ppm: float, std_ppm: float | None = None,
                            kind: str = "absolute", reference: str | None = None,
                            temperature_c: float | None = None, measured_at: Any = None,
                            site: str | None = None, session: int | str | None = None,
                            method: str | None = None) -> ClockOffsetRecord:
        """Store a crystal offset [ppm] (positive: the clock runs fast).

        ``kind="absolute"``: against a reference clock (paper eq. 5-6), put in force;
        ``kind="relative"``: against device ``reference``, kept as history with time and
        temperature (crystals drift).
        """
        eui = normalize_eui64(eui64)
        if kind not in ("absolute", "relative"):
            raise InputError(f"device {eui}: clock offset kind {kind!r} is not absolute or relative")
        if kind == "relative" and not reference:
            raise InputError(f"device {eui}: a relative clock offset needs the reference device")
        rec = ClockOffsetRecord(
            uid=uuid.uuid4().hex, eui64=eui, kind=kind,
            clock_ppm=finite(clock_ppm, f"device {eui}: clock_ppm", low=-MAX_CLOCK_PPM,
                             high=MAX_CLOCK_PPM),
            std_ppm=finite(std_ppm, f"device {eui}: std_ppm", low=0, high=MAX_CLOCK_PPM,
                           optional=True),
            reference=_text(reference),
            temperature_c=finite(temperature_c, f"device {eui}: temperature_c", low=-60, high=150,
                                 optional=True),
            measured_at=iso_time(measured_at), method=_text(method), site=_text(site))
        with self._tx() as conn:
            rec = _with_session(rec, self._session_uid(conn, session))
            self._insert_clock(conn, rec, origin=None, make_current="if-newest")
        return rec

    # -- inserting (shared with the import) ---------------------------------------------------
    def _insert_hw(self, conn: sqlite3.Connection, r: HwDelayRecord, origin: str | None,
                   make_current: str) -> None:
        dev = self._device_id(conn, r.eui64)
        cur = conn.execute(
            "INSERT INTO hw_delays (uid, device_id, uwb_config, delay_ns, std_ns, method, site, "
            "session_uid, measured_at, recorded_at, origin) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
            (r.uid, dev, r.uwb_config, r.delay_ns, r.std_ns, r.method, r.site, r.session_uid,
             r.measured_at, utc_now(), origin))
        self._set_current(conn, "hw_delays", cur.lastrowid, "device_id = ? AND uwb_config = ?",
                          (dev, r.uwb_config), r.measured_at, make_current)

    def _insert_bias(self, conn: sqlite3.Connection, r: BiasRecord, origin: str | None,
                     make_current: str) -> None:
        dev = self._device_id(conn, r.eui64)
        cur = conn.execute(
            "INSERT INTO bias_records (uid, device_id, uwb_config, a1, a2, a3, a4, a4_std_m, "
            "rms_m, n, method, site, session_uid, measured_at, recorded_at, origin) "
            "VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (r.uid, dev, r.uwb_config, r.a1, r.a2, r.a3, r.a4, r.a4_std_m, r.rms_m, r.n,
             r.method, r.site, r.session_uid, r.measured_at, utc_now(), origin))
        self._set_current(conn, "bias_records", cur.lastrowid, "device_id = ? AND uwb_config = ?",
                          (dev, r.uwb_config), r.measured_at, make_current)

    def _insert_clock(self, conn: sqlite3.Connection, r: ClockOffsetRecord, origin: str | None,
                      make_current: str) -> None:
        dev = self._device_id(conn, r.eui64)
        cur = conn.execute(
            "INSERT INTO clock_offsets (uid, device_id, kind, clock_ppm, std_ppm, reference, "
            "temperature_c, method, site, session_uid, measured_at, recorded_at, origin) "
            "VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (r.uid, dev, r.kind, r.clock_ppm, r.std_ppm, r.reference, r.temperature_c, r.method,
             r.site, r.session_uid, r.measured_at, utc_now(), origin))
        if r.kind == "absolute":
            self._set_current(conn, "clock_offsets", cur.lastrowid, "device_id = ?", (dev,),
                              r.measured_at, make_current)

    @staticmethod
    def _set_current(conn: sqlite3.Connection, table: str, row_id: int, scope: str,
                     params: tuple, measured_at: str, make_current: str) -> None:
        """Put a record in force: ``always``, ``if-newest`` (local), or ``never`` (history)."""
        if make_current == "never":
            return
        if make_current == "if-newest":
            newer = conn.execute(f"SELECT 1 FROM {table} WHERE {scope} AND is_current AND "
                                 f"measured_at > ?", (*params, measured_at)).fetchone()
            if newer:
                return
        conn.execute(f"UPDATE {table} SET is_current = 0 WHERE {scope} AND is_current", params)
        conn.execute(f"UPDATE {table} SET is_current = 1 WHERE id = ?", (row_id,))

    def _session_uid(self, conn: sqlite3.Connection, session: int | str | None) -> str | None:
        if session is None:
            return None
        if isinstance(session, str) and not session.isdigit():
            return session  # a session uid (possibly of another laptop)
        row = conn.execute("SELECT uid FROM sessions WHERE id = ?", (int(session),)).fetchone()
        if row is None:
            raise InputError(f"session {session} does not exist in {self.path}")
        return str(row[0])

    # -- reading ----------------------------------------------------------------------------
    @guarded
    def default_bias(self, uwb_config: ConfigLike) -> BiasCoefficients:
        """Shipped a1..a4 for a configuration, from the database's ``bias_defaults``."""
        cfg = UwbConfig.coerce(uwb_config)
        row = self._conn().execute("SELECT a1, a2, a3, a4 FROM bias_defaults WHERE band = ? AND "
                                   "prf_mhz = ?", (band_of(cfg.channel), cfg.prf_mhz)).fetchone()
        if row is None:
            raise InputError(f"no default bias coefficients for {cfg.key} in {self.path}")
        return BiasCoefficients(*map(float, row), shape_source="default", a4_source="default")

    @guarded
    def current_calibration(self, eui64: str, uwb_config: ConfigLike) -> Calibration:
        """What is in force for a device and configuration; defaults fill what was not measured.

        An unknown device gets no records and the shipped coefficients.
        """
        eui, cfg = normalize_eui64(eui64), UwbConfig.coerce(uwb_config)
        with self._snapshot() as conn:
            hw = _one(conn, HwDelayRecord, f"SELECT {HW_COLS} FROM hw_delays h JOIN devices d ON "
                      "d.id = h.device_id WHERE d.eui64 = ? AND h.uwb_config = ? AND h.is_current",
                      (eui, cfg.key))
            bias = _one(conn, BiasRecord, f"SELECT {BIAS_COLS} FROM bias_records b JOIN devices d "
                        "ON d.id = b.device_id WHERE d.eui64 = ? AND b.uwb_config = ? AND "
                        "b.is_current", (eui, cfg.key))
            clock_abs = _one(conn, ClockOffsetRecord, f"SELECT {CLOCK_COLS} FROM clock_offsets c "
                             "JOIN devices d ON d.id = c.device_id WHERE d.eui64 = ? AND "
                             "c.is_current", (eui,))
            clock_rel = _one(conn, ClockOffsetRecord, f"SELECT {CLOCK_COLS} FROM clock_offsets c "
                             "JOIN devices d ON d.id = c.device_id WHERE d.eui64 = ? AND c.kind = "
                             "'relative' ORDER BY c.measured_at DESC, c.id DESC LIMIT 1", (eui,))
            default = self.default_bias(cfg)
        coeffs = default
        if bias is not None:
            device_shape = bias.a1 is not None
            coeffs = BiasCoefficients(
                a1=bias.a1 if device_shape else default.a1, a2=bias.a2 if device_shape else default.a2,
                a3=bias.a3 if device_shape else default.a3, a4=bias.a4,
                shape_source="device" if device_shape else "default", a4_source="device")
        return Calibration(eui64=eui, uwb_config=cfg.key, hw_delay=hw, bias=bias,
                           coefficients=coeffs, clock_absolute=clock_abs, clock_relative=clock_rel)

    @guarded
    def hw_delay_history(self, eui64: str, uwb_config: ConfigLike | None = None
                         ) -> list[HwDelayRecord]:
        """Every hardware-delay record of a device (one configuration or all), newest first."""
        where, params = _scope("h", eui64, uwb_config)
        return _all(self._conn(), HwDelayRecord, f"SELECT {HW_COLS} FROM hw_delays h JOIN devices "
                    f"d ON d.id = h.device_id WHERE {where} ORDER BY h.measured_at DESC, h.id DESC",
                    params)

    @guarded
    def bias_history(self, eui64: str, uwb_config: ConfigLike | None = None) -> list[BiasRecord]:
        """Every bias record of a device (one configuration or all), newest first."""
        where, params = _scope("b", eui64, uwb_config)
        return _all(self._conn(), BiasRecord, f"SELECT {BIAS_COLS} FROM bias_records b JOIN "
                    f"devices d ON d.id = b.device_id WHERE {where} ORDER BY b.measured_at DESC, "
                    "b.id DESC", params)

    @guarded
    def clock_history(self, eui64: str, kind: str | None = None) -> list[ClockOffsetRecord]:
        """Clock offsets of a device (``absolute``, ``relative`` or both), newest first."""
        sql = (f"SELECT {CLOCK_COLS} FROM clock_offsets c JOIN devices d ON d.id = c.device_id "
               "WHERE d.eui64 = ?")
        params: tuple = (normalize_eui64(eui64),)
        if kind is not None:
            sql, params = sql + " AND c.kind = ?", (*params, kind)
        return _all(self._conn(), ClockOffsetRecord, sql + " ORDER BY c.measured_at DESC, c.id DESC",
                    params)

    @guarded
    def calibrated_configs(self, eui64: str) -> list[str]:
        """Configuration keys for which the device has a hardware delay or bias in force."""
        rows = self._conn().execute(
            "SELECT h.uwb_config FROM hw_delays h JOIN devices d ON d.id = h.device_id WHERE "
            "d.eui64 = ? AND h.is_current UNION SELECT b.uwb_config FROM bias_records b JOIN "
            "devices d ON d.id = b.device_id WHERE d.eui64 = ? AND b.is_current ORDER BY 1",
            (normalize_eui64(eui64),) * 2).fetchall()
        return [r[0] for r in rows]


def _text(value: Any) -> str | None:
    return None if value is None or str(value).strip() == "" else str(value)


def _with_session(rec: Any, session_uid: str | None) -> Any:
    return rec if session_uid is None else replace(rec, session_uid=session_uid)


def _scope(alias: str, eui64: str, uwb_config: ConfigLike | None) -> tuple[str, tuple]:
    where, params = "d.eui64 = ?", (normalize_eui64(eui64),)
    if uwb_config is not None:
        where, params = where + f" AND {alias}.uwb_config = ?", (*params, UwbConfig.coerce(uwb_config).key)
    return where, params


def _one(conn: sqlite3.Connection, cls: type, sql: str, params: tuple) -> Any:
    row = conn.execute(sql, params).fetchone()
    return None if row is None else cls(*row)


def _all(conn: sqlite3.Connection, cls: type, sql: str, params: tuple) -> list:
    return [cls(*row) for row in conn.execute(sql, params).fetchall()]
