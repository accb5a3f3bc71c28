"""PANS ``lec`` parsing speed against what a saturated 115200-baud UART can deliver.

Fast path: LineBuffer + classify_line (what a session does per received chunk). Baseline: the
simulator's full-line regular expression check on the same lines. Target: the parser keeps up
with 100 times the line rate of a UART that sends nothing but ``lec`` lines.
"""

from __future__ import annotations

import time

from app.link.pans import LineBuffer, classify_line
from app.link.pans_sim import PansBoard, wellformed

ANCHORS = [("022E", (0.0, 0.0, 2.5)), ("9280", (8.0, 0.0, 2.7)), ("DCAE", (8.0, 8.0, 2.5)),
           ("5431", (0.0, 8.0, 3.0))]
UART_BYTES_PER_S = 115200 / 10  # 8N1: 10 bits per byte
TARGET_MARGIN = 100.0


def _best(fn, repeat: int = 5) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> int:
    board = PansBoard(ANCHORS, [(2, 2, 1), (6, 3, 1.2)], rate_hz=100, corrupt_fraction=0.2,
                      seed=1, in_shell=True)
    board.feed(b"lec\r", 0.0)
    raw = board.take_output(100.0)
    lines = LineBuffer().feed(raw)
    n = len(lines)
    uart_lines_per_s = UART_BYTES_PER_S / (len(raw) / n)

    def fast():
        buf = LineBuffer()
        for k in range(0, len(raw), 512):  # chunks as a serial read returns them
            for text in buf.feed(raw[k:k + 512]):
                classify_line(text, echoes=("lec",))

    def baseline():
        for text in lines:
            wellformed(text)

    t_fast, t_base = _best(fast), _best(baseline)
    rate_fast, rate_base = n / t_fast, n / t_base
    print(f"{n} lec lines ({board.count('detectable')} damaged), {len(raw) / n:.0f} bytes per line")
    print(f"{'path':<34}{'lines/s':>12}{'x saturated UART':>18}")
    print(f"{'saturated 115200 UART':<34}{uart_lines_per_s:>12.0f}{1.0:>18.1f}")
    print(f"{'LineBuffer + classify_line':<34}{rate_fast:>12.0f}{rate_fast / uart_lines_per_s:>18.1f}")
    print(f"{'baseline: simulator regex check':<34}{rate_base:>12.0f}{rate_base / uart_lines_per_s:>18.1f}")
    print(f"parser / baseline: {rate_fast / rate_base:.2f}; target: >= {TARGET_MARGIN:g}x the UART")
    print("  (not the same work: the baseline only matches already split lines against one regular\n"
          "   expression; the parser also splits the byte chunks into lines and turns each line into\n"
          "   a record with its numbers, so the baseline is a lower bound of the cost, not a rival path)")
    return 0 if rate_fast >= TARGET_MARGIN * uart_lines_per_s else 1


if __name__ == "__main__":
    raise SystemExit(main())
