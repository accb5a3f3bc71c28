"""The architecture contract: core, link and store never import Qt; core is pure numerics."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_import_contracts_hold(tmp_path):
    exe = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run(
        [str(exe), "--config", str(ROOT / "pyproject.toml"), "--no-cache"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Contracts: 5 kept, 0 broken" in proc.stdout
    assert "core packages: site > uncertainty > topology > ranging > files KEPT" in proc.stdout
    assert "the layers: commands over gui over workflow over link | store over core KEPT" in proc.stdout


def test_contract_detects_a_violation(tmp_path):
    """The checker really fails on a Qt import in core (so the test above can fail)."""
    pkg = tmp_path / "app"
    (pkg / "core").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "core" / "__init__.py").write_text("import PySide6\n")
    cfg = tmp_path / "contracts.toml"
    cfg.write_text(
        '[tool.importlinter]\nroot_packages = ["app"]\ninclude_external_packages = true\n'
        '[[tool.importlinter.contracts]]\nname = "no qt"\ntype = "forbidden"\n'
        'source_modules = ["app.core"]\nforbidden_modules = ["PySide6"]\n'
    )
    exe = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run([str(exe), "--config", str(cfg), "--no-cache"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "broken" in proc.stdout.lower()


def test_the_layers_contract_detects_an_upward_import(tmp_path):
    """A workflow module importing the GUI breaks the layers contract (so it can fail)."""
    pkg = tmp_path / "app"
    for sub in ("gui", "workflow", "link", "store", "core"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "workflow" / "steps.py").write_text("import app.gui\n")
    cfg = tmp_path / "contracts.toml"
    cfg.write_text(
        '[tool.importlinter]\nroot_packages = ["app"]\n'
        '[[tool.importlinter.contracts]]\nname = "layers"\ntype = "layers"\n'
        'layers = ["app.gui", "app.workflow", "app.link | app.store", "app.core"]\n')
    exe = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run([str(exe), "--config", str(cfg), "--no-cache"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "app.workflow.steps -> app.gui" in proc.stdout, proc.stdout


def test_the_architecture_page_names_only_files_that_exist():
    """docs/architecture.md's pictures and tables point at real modules and folders."""
    import re

    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    paths = set(re.findall(r"\b(app/[\w/]+(?:\.py)?)", text))
    assert len(paths) > 25
    missing = sorted(p for p in paths if not (ROOT / p).exists())
    assert not missing, missing
    # every package of the core is in the layer picture
    core = sorted(d.name for d in (ROOT / "app" / "core").iterdir()
                  if d.is_dir() and (d / "__init__.py").exists())
    assert core == ["files", "ranging", "site", "topology", "uncertainty"]
    assert all(f"     {name}/" in text for name in core)
