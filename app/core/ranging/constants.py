"""DW1000 constants (see the DW1000 user manual; values named with their unit)."""

#: Device time unit [s]: 1 / (128 x 499.2 MHz) = 15.65 ps.
TICK_S: float = 1.0 / (128 * 499.2e6)

#: Speed of light in air used by Decawave's reference code [m/s]. The default everywhere.
SPEED_OF_LIGHT_AIR_M_S: float = 299_702_547.0

#: Speed of light in vacuum [m/s], for ``--speed-of-light`` users who want it.
SPEED_OF_LIGHT_VACUUM_M_S: float = 299_792_458.0

#: DW1000 system time counter: 40 bits, wraps every 2^40 ticks (17.2 s).
WRAP_40: int = 1 << 40

#: Logs that keep only the low 32 bits wrap every 2^32 ticks (67 ms).
WRAP_32: int = 1 << 32

#: Default antenna delay register value of Decawave examples [ticks] (split TX / RX).
DEFAULT_ANTENNA_DELAY_TICKS: int = 16436

#: RX level constant A of the DW1000 manual, section 4.7 [dB], by PRF in MHz.
RX_LEVEL_A_DB: dict[int, float] = {16: 113.77, 64: 121.74}

#: DW1000 radio settings (user manual, section 9); a site uses one combination.
CHANNELS: tuple[int, ...] = (1, 2, 3, 4, 5, 7)
PRFS_MHZ: tuple[int, ...] = (16, 64)
PREAMBLES: tuple[int, ...] = (64, 128, 256, 512, 1024, 1536, 2048, 4096)
DATA_RATES_KBPS: tuple[int, ...] = (110, 850, 6800)
