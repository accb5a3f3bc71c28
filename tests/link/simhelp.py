"""Helpers for tests that run the simulator in-process over real pseudo-terminals."""

from __future__ import annotations

import math
import time

from app.core.site.layout import parse_site


def pump(rec, until, timeout_s: float, what: str) -> None:
    """Let the recorder journal batches until ``until()`` holds (fail after ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while not until():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        rec.poll(0.05)


def record_for(rec, seconds: float) -> None:
    """Journal batches for ``seconds`` of host time."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rec.poll(0.05)


def grid_site(n: int, *, seed: int = 7, spacing_m: float = 6.0, noise_m: float = 0.03):
    """n anchors on a square grid at 2.5-3 m height, all USB-connected."""
    side = math.ceil(math.sqrt(n))
    devices = []
    for k in range(n):
        x, y = (k % side) * spacing_m, (k // side) * spacing_m
        devices.append({"id": f"A{k + 1}", "role": "anchor", "position": [x, y, 2.5 + 0.05 * (k % 7)],
                        "usb": True})
    return parse_site({"name": f"grid{n}", "seed": seed,
                       "uwb": {"channel": 5, "prf_mhz": 64, "preamble": 128, "data_rate_kbps": 6800},
                       "range_noise_m": noise_m, "devices": devices})


def installation_site(seed: int, *, usb_anchors: tuple[str, ...] = ("A1", "A2"), gateway: bool = True):
    """A site laid out like a real installation: 10 anchors on the walls of a hall about
    40 m x 24 m (neighbours 10-20 m apart, 4-5 m high), a tag and a listener gateway in the
    middle; only ``usb_anchors`` and the gateway on USB, the tag radio-only; racks block a
    few long links (NLOS). ``seed`` varies the hall, the anchors' places and the devices."""
    import random

    rng = random.Random(seed)
    w, h = rng.uniform(34, 44), rng.uniform(20, 26)
    ring = [(0, 0), (w / 3, 0), (2 * w / 3, 0), (w, 0), (w, h / 2), (w, h), (2 * w / 3, h), (w / 3, h),
            (0, h), (0, h / 2)]
    devices = []
    for k, (x, y) in enumerate(ring):
        devices.append({"id": f"A{k + 1}", "role": "anchor",
                        "position": [x + rng.uniform(-1, 1), y + rng.uniform(-0.4, 0.4), rng.uniform(4.0, 5.2)],
                        "usb": f"A{k + 1}" in usb_anchors})
    stops = [[rng.uniform(4, w - 4), rng.uniform(3, h - 3), rng.uniform(0.9, 1.3)] for _ in range(8)]
    devices.append({"id": "T1", "role": "tag", "position": stops[0], "usb": False})
    if gateway:
        devices.append({"id": "GW", "role": "listener", "position": [w / 2, h / 2, 2.0], "usb": True})
    pairs = [("A1", "A5"), ("A2", "A7"), ("A3", "A9"), ("A10", "A4")]
    nlos = [{"from": a, "to": b, "extra_m": round(rng.uniform(0.4, 1.2), 2)} for a, b in rng.sample(pairs, 3)]
    return parse_site({"name": f"installation {seed}", "seed": seed,
                       "uwb": {"channel": 5, "prf_mhz": 64, "preamble": 128, "data_rate_kbps": 6800},
                       "range_noise_m": 0.03, "devices": devices, "tag_path": stops, "nlos": nlos})
