"""Device-level ranging (paper Section II): TWR (eq. 1-7), clocks, the RSSI bias (eq. 8), hardware delays (eq. 9-12)."""
