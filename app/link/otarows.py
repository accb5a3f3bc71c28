"""Exchanges CSV rows from overheard Finals: every range a gateway hears, marked over-the-air.

A version-2 Final (app/link/overheard.py) holds, per responder, everything the initiator
knows of that exchange: poll_tx, resp_rx and final_tx on its clock, the reply delay and clock
factor the responder sent, the clock-corrected SS-TWR ToF (paper eq. 7) and its RX level of
the Response. The gateway that overhears it (a listener, or an anchor in monitor mode) reports
it; each entry becomes one row of the exchanges CSV with ``over_air`` = 1, the initiator's
three timestamps, its range and its RX level (what the bias-shape correction, eq. 8, needs).
"""

from __future__ import annotations

import math

from app.link.overheard import OverheardFinal


def overheard_rows(msg: OverheardFinal, time_s: float, reporter: str) -> list[dict]:
    """One row per responder of the Final (the columns of ``app.link.recorder.CSV_COLUMNS``).

    ``reporter`` is the gateway whose port delivered the Final. The row of an entry whose
    clock factor the initiator did not have yet (the first exchange of a pair) keeps the plain
    eq. 1 range with ``reported_ppm`` empty, as an initiator's own report does.
    """
    rows = []
    for e in msg.entries:
        ppm = e.clock_ppm
        rows.append({
            "initiator": msg.initiator, "responder": e.responder, "time_s": time_s,
            "range_m": e.range_m, "rssi_dbm": e.rssi_dbm, "fp_dbm": e.fp_dbm,
            "poll_tx": msg.poll_tx, "poll_rx": None, "resp_tx": None, "resp_rx": e.resp_rx,
            "final_tx": msg.final_tx, "final_rx": None, "cir_power": None, "fp_amp1": None,
            "fp_amp2": None, "fp_amp3": None, "rx_pacc": None, "std_noise": None,
            "temperature_c": None, "reporter": reporter, "seq": msg.seq, "side": "initiator",
            "slot": msg.slot, "reported_ppm": ppm if math.isfinite(ppm) else None,
            "over_air": 1, "reply_delay_ticks": e.reply_delay_ticks,
        })
    return rows
