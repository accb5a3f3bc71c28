"""SQLite calibration store and migration runner. Never imports Qt.

``CalibrationStore`` is the one class through which everything reads and writes the
calibration database; ``default_db_path()`` is where the user's database lives.
"""

from app.store.base import default_db_path
from app.store.journal import JournalWriter
from app.store.store import CalibrationStore, open_store
from app.store.values import (BiasCoefficients, BiasRecord, Calibration, ClockOffsetRecord,
                              Device, HwDelayRecord, SessionRecord, UwbConfig, normalize_eui64)

__all__ = ["CalibrationStore", "JournalWriter", "default_db_path", "open_store", "UwbConfig",
           "Device", "SessionRecord", "HwDelayRecord", "BiasRecord", "ClockOffsetRecord",
           "BiasCoefficients", "Calibration", "normalize_eui64"]
