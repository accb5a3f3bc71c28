"""The fields of one recorded ranging exchange, shared by the link, the journal and ``twr``.

A row of the exchanges CSV (INTERFACES) and a row of the session journal carry these fields;
any of them may be missing (None / empty cell) when the reporting device does not have it.
"""

from __future__ import annotations

#: (name, type, meaning). Timestamps are device ticks (15.65 ps), 40-bit counters.
EXCHANGE_FIELDS: tuple[tuple[str, type, str], ...] = (
    ("initiator", str, "short id of the device that sent the Poll"),
    ("responder", str, "short id of the device that sent the Response"),
    ("time_s", float, "seconds since the session started, host clock, when the laptop received it"),
    ("range_m", float, "range as the device reported it (uncorrected)"),
    ("rssi_dbm", float, "RX level of the reporting device, DW1000 manual 4.7"),
    ("fp_dbm", float, "first-path level of the reporting device, DW1000 manual 4.7"),
    ("poll_tx", int, "initiator clock"),
    ("poll_rx", int, "responder clock"),
    ("resp_tx", int, "responder clock"),
    ("resp_rx", int, "initiator clock"),
    ("final_tx", int, "initiator clock"),
    ("final_rx", int, "responder clock"),
    ("cir_power", int, "CIR power register C"),
    ("fp_amp1", int, "first-path amplitude F1"),
    ("fp_amp2", int, "first-path amplitude F2"),
    ("fp_amp3", int, "first-path amplitude F3"),
    ("rx_pacc", int, "preamble accumulation count N (RXPACC, uncorrected)"),
    ("std_noise", int, "standard deviation of the CIR noise"),
    ("temperature_c", float, "reporting device's temperature sensor"),
    ("reporter", str, "short id of the device whose port delivered the exchange"),
    ("seq", int, "the reporter's event sequence number (gaps are lost events)"),
)

EXCHANGE_FIELD_NAMES: tuple[str, ...] = tuple(f[0] for f in EXCHANGE_FIELDS)

#: The six DS-TWR timestamps in the order of the exchanges CSV.
TIMESTAMP_FIELDS: tuple[str, ...] = ("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx")
