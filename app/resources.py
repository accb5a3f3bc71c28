"""Paths of files shipped with the application (``resources/``, ``calibration_db/``).

In a source checkout (and an editable install or a PyInstaller bundle) they sit beside the
``app`` package; a wheel installs them under ``<prefix>/share/uwbc/``.
"""

from __future__ import annotations

import sys
from pathlib import Path


def _data_root() -> Path:
    beside = Path(__file__).resolve().parent.parent
    if (beside / "calibration_db").is_dir():
        return beside
    installed = Path(sys.prefix) / "share" / "uwbc"
    return installed if (installed / "calibration_db").is_dir() else beside


ROOT = _data_root()
RESOURCES = ROOT / "resources"
CALIBRATION_DB = ROOT / "calibration_db"
DEMO_SITE = RESOURCES / "sites" / "demo.json"
DEMO_SURVEY = RESOURCES / "sites" / "demo_survey.csv"


def uwbc_command() -> list[str]:
    """The command line that starts this same ``uwbc`` in a child process.

    From a source tree or a wheel: this interpreter with ``-m app``; from the PyInstaller
    bundle (``sys.frozen``): the bundle's executable itself, which takes no interpreter flags.
    """
    if getattr(sys, "frozen", False):
        return [sys.executable]
    return [sys.executable, "-m", "app"]
