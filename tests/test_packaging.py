"""Packaging: one version, the frozen child command, the per-user installer, the spec's data.

The bundle itself is built and smoke-tested by ``make dist && make dist-test`` (too slow for
``make test``); these tests check the pieces the bundle relies on.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import app
from app import resources
from tests.helpers import ROOT, run_uwbc

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
INSTALLER = ROOT / "packaging" / "install-linux.sh"


def test_the_version_is_the_one_in_pyproject():
    assert app.__version__ == PYPROJECT["project"]["version"]
    p = run_uwbc("--version")
    assert p.returncode == 0 and p.stdout.strip() == f"uwbc {PYPROJECT['project']['version']}"


def test_the_bundle_reads_the_version_file_the_build_wrote(tmp_path):
    """Without pyproject.toml beside the package (a bundle), app/_version.txt is the source."""
    pkg = tmp_path / "app"
    pkg.mkdir()
    (pkg / "__init__.py").write_text((ROOT / "app" / "__init__.py").read_text())
    (pkg / "_version.txt").write_text("9.8.7\n")
    code = "import app; print(app.__version__)"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(tmp_path)}, cwd=tmp_path, timeout=60)
    assert p.stdout.strip() == "9.8.7", p.stderr


def test_a_child_uwbc_is_the_bundle_itself_when_frozen(monkeypatch):
    assert resources.uwbc_command() == [sys.executable, "-m", "app"]
    monkeypatch.setattr(sys, "frozen", True, raising=False)
    monkeypatch.setattr(sys, "executable", "/opt/uwbc/uwbc")
    assert resources.uwbc_command() == ["/opt/uwbc/uwbc"]


def test_the_spec_ships_every_data_folder_the_app_reads():
    spec = (ROOT / "packaging" / "uwbc.spec").read_text()
    for folder in ("resources", "calibration_db"):
        assert f'(str(root / "{folder}"), "{folder}")' in spec
    # The migrations and shipped defaults the bundle's store needs are in those folders.
    assert list(resources.CALIBRATION_DB.glob("0001_*.sql"))
    assert (resources.RESOURCES / "icons" / "uwbc.png").exists()
    assert (resources.RESOURCES / "icons" / "uwbc.ico").exists()
    assert PYPROJECT["project"]["optional-dependencies"]["dist"][0].startswith("pyinstaller==")


def _fake_uwbc(bindir: Path) -> Path:
    bindir.mkdir(parents=True)
    exe = bindir / "uwbc"
    exe.write_text("#!/bin/sh\necho 'uwbc 0.0.0'\n")
    exe.chmod(0o755)
    return exe


def _env(home: Path, path_extra: str = "") -> dict:
    return {"PATH": f"{path_extra}:/usr/bin:/bin" if path_extra else "/usr/bin:/bin",
            "HOME": str(home), "XDG_DATA_HOME": str(home / "share")}


def test_installer_installs_a_bundle_per_user_and_keeps_the_database(tmp_path):
    release = tmp_path / "uwbc-1.0-linux-x86_64"
    bundle = release / "uwbc"
    _fake_uwbc(bundle)
    (bundle / "_internal").mkdir()
    (bundle / "_internal" / "old-only.txt").write_text("from the old version")
    for name in ("install-linux.sh",):
        (release / name).write_bytes(INSTALLER.read_bytes())
        (release / name).chmod(0o755)
    (release / "uwbc.desktop").write_bytes((ROOT / "packaging" / "uwbc.desktop").read_bytes())
    (release / "uwbc.png").write_bytes((ROOT / "resources" / "icons" / "uwbc.png").read_bytes())
    home = tmp_path / "home"
    db = home / "share" / "uwbc" / "calibration.db"
    db.parent.mkdir(parents=True)
    db.write_bytes(b"the user's calibrations")
    prefix = tmp_path / "prefix"

    p = subprocess.run([str(release / "install-linux.sh"), "--prefix", str(prefix)],
                       env=_env(home), capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    exe = prefix / "bin" / "uwbc"
    assert subprocess.run([str(exe)], capture_output=True, text=True).stdout.strip() == "uwbc 0.0.0"
    desktop = (home / "share" / "applications" / "uwbc.desktop").read_text()
    assert f"Exec={prefix}/lib/uwbc/uwbc wizard" in desktop
    assert (home / "share" / "icons" / "hicolor" / "256x256" / "apps" / "uwbc.png").exists()

    # An upgrade replaces the program (a file only the old version had is gone), not the data.
    (bundle / "_internal" / "old-only.txt").unlink()
    p = subprocess.run([str(release / "install-linux.sh"), "--prefix", str(prefix)],
                       env=_env(home), capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert not (prefix / "lib" / "uwbc" / "_internal" / "old-only.txt").exists()
    assert db.read_bytes() == b"the user's calibrations"

    p = subprocess.run([str(release / "install-linux.sh"), "--prefix", str(prefix), "--uninstall"],
                       env=_env(home), capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and not exe.exists() and not (prefix / "lib" / "uwbc").exists()
    assert db.read_bytes() == b"the user's calibrations"


def test_installer_from_a_source_checkout_adds_the_menu_entry_for_uwbc_on_path(tmp_path):
    home = tmp_path / "home"
    exe = _fake_uwbc(tmp_path / "bin")
    p = subprocess.run([str(INSTALLER)], env=_env(home, str(exe.parent)), capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert f"Exec={exe} wizard" in (home / "share" / "applications" / "uwbc.desktop").read_text()


@pytest.mark.parametrize("args", [["--bogus"], ["--prefix"]])
def test_installer_refuses_bad_options_with_one_line(tmp_path, args):
    p = subprocess.run([str(INSTALLER), *args], env=_env(tmp_path), capture_output=True,
                       text=True, timeout=60)
    assert p.returncode != 0 and len(p.stderr.strip().splitlines()) == 1
