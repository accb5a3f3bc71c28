"""Checks of the commissioning options against the site, before any device is touched.

Every option whose failure would otherwise show only after the recording (a heatmap step
that makes a grid too large, tag stops the topology cannot use, durations without bound) is
refused here with one line naming the option, so nothing is recorded for nothing.
"""

from __future__ import annotations

import math

import numpy as np

from app.core.uncertainty import heatmap as hm
from app.core.site.flow import MIN_TAG_STOPS
from app.errors import InputError

#: Longest stay at one tag stop [device seconds] (an hour).
MAX_STOP_SECONDS = 3600.0
#: Longest wait for a pair or a stop [s] (an hour).
MAX_TIMEOUT_S = 3600.0
#: Most exchanges per hardware-delay pair and ranges per link one run may ask for.
MAX_COUNT = 100_000


def grid_cells(bounds: tuple[float, float, float, float], step_m: float) -> int:
    """Cells of the heatmap grid over ``bounds`` with spacing ``step_m`` (as hm.grid builds it)."""
    x0, x1, y0, y1 = bounds
    nx = math.floor((x1 - x0) / step_m + 1e-9) + 1
    ny = math.floor((y1 - y0) / step_m + 1e-9) + 1
    return int(nx) * int(ny)


def check_options(site, opts) -> None:
    """Raise InputError (one line naming the option) for an option this site cannot honour."""
    for name, value, hi in (("--stop-seconds", opts.stop_seconds, MAX_STOP_SECONDS),
                            ("--timeout", opts.timeout_s, MAX_TIMEOUT_S)):
        if not (isinstance(value, (int, float)) and 0 < value <= hi):
            raise InputError(f"{name} {value}: expected more than 0 and at most {hi:g} seconds")
    for name, value in (("--min-ranges", opts.min_ranges_per_link),
                        ("--pair-exchanges", opts.pair_exchanges)):
        if not 1 <= value <= MAX_COUNT:
            raise InputError(f"{name} {value}: expected 1 ... {MAX_COUNT}")
    for name, value in (("--sigma-uwb", opts.sigma_uwb_m), ("--max-sigma3", opts.max_sigma3_m)):
        if value is not None and not (math.isfinite(value) and 0 < value <= 100):
            raise InputError(f"{name} {value}: expected a distance above 0 and at most 100 m")
    n_stops = len(site.tag_path) if opts.stops is None else len(opts.stops)
    if n_stops < MIN_TAG_STOPS:
        which = "the site has" if opts.stops is None else "--stops gives"
        raise InputError(f"--stops: {which} {n_stops} tag stop(s); topology discovery needs at "
                         f"least {MIN_TAG_STOPS}")
    anchors = np.array([d.position_m for d in site.devices if d.role == "anchor"], dtype=float)
    step = opts.heatmap_step_m
    if step is not None and len(anchors):
        if not (math.isfinite(step) and step > 0):
            raise InputError(f"--heatmap-step {step}: expected a positive distance in metres")
        # The solved anchors lie within centimetres of the site's; the margin covers that.
        x0, x1, y0, y1 = hm.default_bounds(anchors)
        cells = grid_cells((x0 - 1, x1 + 1, y0 - 1, y1 + 1), step)
        if cells > hm.MAX_CELLS:
            raise InputError(f"--heatmap-step {step:g}: a grid of about {cells} cells over the "
                             f"site (at most {hm.MAX_CELLS}); use a larger step")
