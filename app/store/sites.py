"""Sites of the calibration database: their devices, surveys and commissioning results."""

from __future__ import annotations

import math
import sqlite3
import uuid
from typing import Any, Iterable, Mapping

from app.errors import InputError
from app.store.base import guarded
from app.store.journal import to_json
from app.store.values import (CommissionedDevice, Commissioning, SiteAnchor, SiteRecord, SurveyPoint,
                              UwbConfig, normalize_eui64, utc_now)

_SITE_DEVICE_KEYS = ("id", "role", "eui64", "position", "usb")


def _get(item: Any, key: str) -> Any:
    return item.get(key) if isinstance(item, Mapping) else getattr(item, key, None)


def _coord(value: Any, what: str) -> float | None:
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{what} {value!r} is not a number") from None
    if math.isnan(f):
        return None  # "not measured", as an empty survey cell
    if not math.isfinite(f):
        raise InputError(f"{what} {value!r} is not a finite number")
    return f


def _position(value: Any, what: str) -> tuple[float, float, float]:
    try:
        xyz = [float(v) for v in value]
    except (TypeError, ValueError):
        raise InputError(f"{what}: position {value!r} is not three numbers [m]") from None
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
        raise InputError(f"{what}: position {value!r} is not three finite numbers [m]")
    return xyz[0], xyz[1], xyz[2]


def _covariance(value: Any, what: str) -> tuple[tuple[float, ...], ...] | None:
    """A symmetric 3 x 3 covariance [m^2] (tiny numerical asymmetry is averaged out)."""
    if value is None:
        return None
    try:
        c = [[float(v) for v in row] for row in value]
    except (TypeError, ValueError):
        raise InputError(f"{what}: covariance is not a 3 x 3 matrix of numbers") from None
    if len(c) != 3 or any(len(row) != 3 for row in c):
        raise InputError(f"{what}: covariance is not 3 x 3")
    flat = [v for row in c for v in row]
    if not all(math.isfinite(v) for v in flat):
        raise InputError(f"{what}: covariance has values that are not finite")
    scale = max(abs(v) for v in flat)
    for i in range(3):
        if c[i][i] < 0:
            raise InputError(f"{what}: covariance has a negative variance")
        for j in range(i):
            if abs(c[i][j] - c[j][i]) > 1e-6 * scale + 1e-15:
                raise InputError(f"{what}: covariance is not symmetric")
    sym = [[(c[i][j] + c[j][i]) / 2 for j in range(3)] for i in range(3)]
    return tuple(tuple(row) for row in sym)


class SitesMixin:
    """Site methods of :class:`app.store.CalibrationStore`."""

    @staticmethod
    def _site_id(conn: sqlite3.Connection, name: str, create: bool = False) -> int | None:
        """Row id of a site by name; a bare entry is added when ``create``."""
        row = conn.execute("SELECT id FROM sites WHERE name = ?", (str(name),)).fetchone()
        if row is not None:
            return int(row[0])
        if not create:
            return None
        now = utc_now()
        cur = conn.execute("INSERT INTO sites (name, created_at, updated_at) VALUES (?, ?, ?)",
                           (str(name), now, now))
        return int(cur.lastrowid)

    @guarded
    def save_site(self, name: str, anchors: Iterable[Any] = (), survey: Iterable[Any] | None = None,
                  uwb_config: UwbConfig | Mapping[str, Any] | str | None = None,
                  meta: Mapping[str, Any] | None = None) -> SiteRecord:
        """Save a site: its devices (replacing the stored list) and, if given, a new survey.

        Parameters
        ----------
        anchors : the site file's devices: dicts with ``id`` and optionally ``role``,
            ``eui64``, ``position`` [m] and ``usb``; other keys are kept as the device's meta.
        survey : rows ``id, x, y, z, std_m`` [m] (dicts or objects), None where not measured.
            Stored as a new survey unless it equals the newest one.
        """
        name = str(name).strip()
        if not name:
            raise InputError("a site needs a name")
        cfg = None if uwb_config is None else UwbConfig.coerce(uwb_config).key
        devices = [self._site_device_values(a, i, name) for i, a in enumerate(anchors)]
        ids = [d[0] for d in devices]
        if len(set(ids)) != len(ids):
            raise InputError(f"site {name}: device id {_first_duplicate(ids)!r} appears twice")
        points = None if survey is None else self._survey_values(survey, name)
        now = utc_now()
        with self._tx() as conn:
            site_id = self._site_id(conn, name, create=True)
            conn.execute("UPDATE sites SET updated_at = ?, uwb_config = coalesce(?, uwb_config), "
                         "meta = coalesce(?, meta) WHERE id = ?",
                         (now, cfg, None if meta is None else to_json(dict(meta)), site_id))
            if devices:
                conn.execute("DELETE FROM site_devices WHERE site_id = ?", (site_id,))
            for dev, role, eui, xyz, usb, extra in devices:
                device_id = None
                if eui is not None:
                    device_id = self._device_id(conn, eui)
                    conn.execute("UPDATE devices SET short_id = coalesce(short_id, ?), "
                                 "role = coalesce(role, ?) WHERE id = ?", (dev, role, device_id))
                x, y, z = xyz if xyz else (None, None, None)
                conn.execute("INSERT INTO site_devices (site_id, device, device_id, role, x, y, z, "
                             "usb, meta) VALUES (?,?,?,?,?,?,?,?,?)",
                             (site_id, dev, device_id, role, x, y, z, usb, to_json(extra)))
            if points is not None and points != self._latest_survey(conn, site_id)[1]:
                survey_id = conn.execute("INSERT INTO surveys (site_id, created_at) VALUES (?, ?)",
                                         (site_id, now)).lastrowid
                conn.executemany("INSERT INTO survey_points (survey_id, device, x, y, z, std_m) "
                                 "VALUES (?, ?, ?, ?, ?, ?)",
                                 [(survey_id, p.id, p.x, p.y, p.z, p.std_m) for p in points])
        return self.site(name)

    @staticmethod
    def _site_device_values(item: Any, i: int, site: str) -> tuple:
        if not isinstance(item, Mapping):
            raise InputError(f"site {site}: device {i + 1} is not a dict")
        dev = item.get("id")
        if dev is None or not str(dev).strip():
            raise InputError(f"site {site}: device {i + 1} has no id")
        dev = str(dev)
        eui = None if item.get("eui64") is None else normalize_eui64(item["eui64"])
        pos = item.get("position")
        xyz = None if pos is None else _position(pos, f"site {site}: device {dev}")
        usb = None if item.get("usb") is None else int(bool(item["usb"]))
        role = None if item.get("role") is None else str(item["role"])
        extra = {k: v for k, v in item.items() if k not in _SITE_DEVICE_KEYS}
        return dev, role, eui, xyz, usb, extra

    @staticmethod
    def _survey_values(survey: Iterable[Any], site: str) -> tuple[SurveyPoint, ...]:
        points = []
        for i, row in enumerate(survey):
            dev = _get(row, "id")
            if dev is None or not str(dev).strip():
                raise InputError(f"site {site}: survey row {i + 1} has no id")
            where = f"site {site}: survey of {dev}"
            std = _coord(_get(row, "std_m"), f"{where}: std_m")
            if std is not None and std < 0:
                raise InputError(f"{where}: std_m {std} is negative")
            points.append(SurveyPoint(str(dev), _coord(_get(row, "x"), f"{where}: x"),
                                      _coord(_get(row, "y"), f"{where}: y"),
                                      _coord(_get(row, "z"), f"{where}: z"), std))
        ids = [p.id for p in points]
        if len(set(ids)) != len(ids):
            raise InputError(f"site {site}: survey lists {_first_duplicate(ids)!r} twice")
        return tuple(sorted(points, key=lambda p: p.id))

    @staticmethod
    def _latest_survey(conn: sqlite3.Connection, site_id: int
                       ) -> tuple[str | None, tuple[SurveyPoint, ...] | None]:
        row = conn.execute("SELECT id, created_at FROM surveys WHERE site_id = ? ORDER BY id DESC "
                           "LIMIT 1", (site_id,)).fetchone()
        if row is None:
            return None, None
        pts = conn.execute("SELECT device, x, y, z, std_m FROM survey_points WHERE survey_id = ? "
                           "ORDER BY device", (row[0],)).fetchall()
        return row[1], tuple(SurveyPoint(*p) for p in pts)

    @guarded
    def site(self, name: str) -> SiteRecord | None:
        """A stored site with its devices and newest survey, or None."""
        with self._snapshot() as conn:
            row = conn.execute("SELECT id, name, uwb_config, meta FROM sites WHERE name = ?",
                               (str(name),)).fetchone()
            if row is None:
                return None
            devs = conn.execute(
                "SELECT s.device, s.role, d.eui64, s.x, s.y, s.z, s.usb, s.meta FROM site_devices s "
                "LEFT JOIN devices d ON d.id = s.device_id WHERE s.site_id = ? ORDER BY s.device",
                (row[0],)).fetchall()
            survey_at, points = self._latest_survey(conn, row[0])
        anchors = tuple(SiteAnchor(
            id=d[0], role=d[1], eui64=d[2], position=None if d[3] is None else (d[3], d[4], d[5]),
            usb=None if d[6] is None else bool(d[6]), meta=self._load_json(d[7], f"site {name}"))
            for d in devs)
        return SiteRecord(name=row[1], uwb_config=row[2], anchors=anchors, survey=points or (),
                    survey_at=survey_at, meta=self._load_json(row[3], f"site {name}"))

    @guarded
    def sites(self) -> list[str]:
        """Names of the stored sites."""
        return [r[0] for r in self._conn().execute("SELECT name FROM sites ORDER BY name")]

    @guarded
    def save_commissioning(self, site: str, result: Mapping[str, Any],
                           session: int | str | None = None) -> Commissioning:
        """Store a commissioning result (the ``solve`` result document) for a site.

        Positions [m] and covariances [m^2] of every device are stored in columns; the whole
        document is kept too. The site is created if it is not stored yet.
        """
        if not isinstance(result, Mapping) or not isinstance(result.get("devices"), list):
            raise InputError(f"site {site}: a commissioning result needs a 'devices' list")
        rows = []
        for i, dev in enumerate(result["devices"]):
            if not isinstance(dev, Mapping) or dev.get("id") is None:
                raise InputError(f"site {site}: result device {i + 1} has no id")
            what = f"site {site}: result device {dev['id']}"
            cov = _covariance(dev.get("covariance"), what)
            rows.append((str(dev["id"]), dev.get("role"), _position(dev.get("position"), what),
                         cov, bool(dev.get("surveyed", False))))
        sigma = _coord(result.get("sigma_uwb_m"), f"site {site}: sigma_uwb_m")
        warnings = [str(w) for w in result.get("warnings", []) or []]
        uid, now = uuid.uuid4().hex, utc_now()
        with self._tx() as conn:
            site_id = self._site_id(conn, site, create=True)
            session_uid = self._session_uid(conn, session)
            rid = conn.execute(
                "INSERT INTO commissioning_results (uid, site_id, session_uid, created_at, "
                "sigma_uwb_m, warnings, result) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (uid, site_id, session_uid, now, sigma, to_json(warnings), to_json(dict(result)))
            ).lastrowid
            for dev, role, xyz, cov, surveyed in rows:
                c = (None,) * 6 if cov is None else (cov[0][0], cov[0][1], cov[0][2], cov[1][1],
                                                     cov[1][2], cov[2][2])
                conn.execute("INSERT INTO commissioning_positions (result_id, device, role, x, y, "
                             "z, cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz, surveyed) VALUES "
                             "(?,?,?,?,?,?,?,?,?,?,?,?,?)", (rid, dev, role, *xyz, *c, int(surveyed)))
        return self.commissioning_results(site)[-1]

    @guarded
    def commissioning_results(self, site: str) -> list[Commissioning]:
        """Commissioning results of a site, oldest first."""
        with self._snapshot() as conn:
            results = conn.execute(
                "SELECT r.id, r.uid, s.name, r.created_at, r.session_uid, r.sigma_uwb_m, r.warnings, "
                "r.result FROM commissioning_results r JOIN sites s ON s.id = r.site_id WHERE "
                "s.name = ? ORDER BY r.id", (str(site),)).fetchall()
            out = []
            for r in results:
                pos = conn.execute(
                    "SELECT device, role, x, y, z, cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz, "
                    "surveyed FROM commissioning_positions WHERE result_id = ? ORDER BY device",
                    (r[0],)).fetchall()
                devices = tuple(CommissionedDevice(
                    id=p[0], role=p[1], position=(p[2], p[3], p[4]),
                    covariance=() if p[5] is None else
                    ((p[5], p[6], p[7]), (p[6], p[8], p[9]), (p[7], p[9], p[10])),
                    surveyed=bool(p[11])) for p in pos)
                out.append(Commissioning(
                    id=r[0], uid=r[1], site=r[2], created_at=r[3], session_uid=r[4],
                    sigma_uwb_m=r[5], warnings=tuple(self._load_json(r[6], "warnings") or ()),
                    devices=devices, result=self._load_json(r[7], "commissioning result")))
        return out

    @guarded
    def latest_commissioning(self, site: str) -> Commissioning | None:
        """The newest commissioning result of a site, or None."""
        results = self.commissioning_results(site)
        return results[-1] if results else None


def _first_duplicate(items: list[str]) -> str:
    seen: set[str] = set()
    for it in items:
        if it in seen:
            return it
        seen.add(it)
    return ""
