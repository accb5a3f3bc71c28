"""Floor plans from PNG, JPEG or a PDF page (app.core.site.floorplan placement).

A PDF page is rendered to a PNG by poppler's ``pdftoppm`` (Debian package poppler-utils,
installed by packaging/system-deps.sh) in a temporary folder removed when the program ends;
the placement's pixels are those of the page rendered at its ``dpi``. A missing pdftoppm,
a PDF it cannot read, a page the PDF does not have, or a render taking longer than
:data:`TIMEOUT_S` is one InputError naming the file.
"""

from __future__ import annotations

import atexit
import logging
import shutil
import subprocess
import tempfile
from pathlib import Path

from app.core.site import floorplan
from app.errors import InputError

log = logging.getLogger(__name__)

#: Seconds pdftoppm may take for one page.
TIMEOUT_S = 60.0
_folder: Path | None = None


def _temp_folder() -> Path:
    global _folder
    if _folder is None or not _folder.is_dir():
        _folder = Path(tempfile.mkdtemp(prefix="uwbc-plan-"))
        atexit.register(shutil.rmtree, _folder, True)
    return _folder


def pdf_page_png(pdf, page: int = 1, dpi: float = floorplan.DEFAULT_DPI, *,
                 pdftoppm: str | None = None) -> Path:
    """Page ``page`` (1-based) of ``pdf`` rendered at ``dpi`` into a PNG; its path."""
    exe = pdftoppm or shutil.which("pdftoppm")
    if exe is None:
        raise InputError(f"{pdf}: a PDF floor plan needs pdftoppm (Debian package "
                         "poppler-utils); install it or give the plan as PNG or JPEG")
    out = Path(tempfile.mkdtemp(prefix="page-", dir=_temp_folder())) / "plan"
    cmd = [exe, "-f", str(page), "-l", str(page), "-r", f"{dpi:g}", "-png", "-singlefile",
           str(pdf), str(out)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise InputError(f"{pdf}: pdftoppm took more than {TIMEOUT_S:g} s for page {page}") from None
    except OSError as exc:
        raise InputError(f"{pdf}: cannot run pdftoppm ({exc.strerror})") from None
    png = out.with_suffix(".png")
    if proc.returncode != 0 or not png.is_file():
        why = " ".join(proc.stderr.split())[:200] or f"exit status {proc.returncode}"
        raise InputError(f"{pdf}: not a readable PDF with a page {page} ({why})")
    log.info("floor plan %s page %d rendered at %g dpi into %s", pdf, page, dpi, png)
    return png


def load_plan(path, anchors: dict | None = None) -> floorplan.FloorPlan:
    """A placement file read (app.core.site.floorplan.load), a PDF page rendered for it."""
    return floorplan.load(path, anchors, rasterise=pdf_page_png)
