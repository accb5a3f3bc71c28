"""``report.pdf``: the customer report, drawn with Qt's own PDF writer (QTextDocument).

Input is an :class:`app.workflow.report.ReportContent` (plain text, built without Qt); the
heatmap picture is the PNG the export already wrote, with the floor plan under it when one
was placed. One to three A4 pages: the verdict first, then the devices, the anchors, the
map, the rejected ranges, the verification points and the warnings.
"""

from __future__ import annotations

import html
import logging
from pathlib import Path

from PySide6.QtCore import QMarginsF, QSizeF, QUrl
from PySide6.QtGui import QGuiApplication, QImage, QPageLayout, QPageSize, QPdfWriter, QTextDocument

from app.errors import InputError

log = logging.getLogger(__name__)
_app = None

_CSS = """
body { font-family: 'DejaVu Sans', sans-serif; font-size: 8.5pt; color: #222; }
h1 { font-size: 15pt; margin-bottom: 2px; }
h2 { font-size: 10.5pt; margin-top: 10px; margin-bottom: 3px; color: #1a3a5a; }
table.grid { border-collapse: collapse; }
table.grid th { background: #dfe7ef; padding: 2px 5px; font-weight: bold; }
table.grid td { padding: 1px 5px; }
.ok { color: #1b5e20; font-weight: bold; font-size: 12pt; }
.bad { color: #b71c1c; font-weight: bold; font-size: 12pt; }
.note { color: #555; font-size: 7.5pt; }
.warn { color: #7a5b00; }
"""


def _ensure_app() -> None:
    global _app
    if QGuiApplication.instance() is None:
        _app = QGuiApplication([])


def _table(t) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in t.header)
    body = []
    for k, row in enumerate(t.rows):
        bg = " style='background:#f4f6f8'" if k % 2 else ""
        cells = "".join(f"<td>{html.escape(c)}</td>" for c in row)
        body.append(f"<tr{bg}>{cells}</tr>")
    out = f"<h2>{html.escape(t.title)}</h2>"
    if t.rows:
        out += (f"<table class='grid' border='1' cellspacing='0' cellpadding='2'>"
                f"<tr>{head}</tr>{''.join(body)}</table>")
    if t.note:
        out += f"<p class='note'>{html.escape(t.note)}</p>"
    return out


def report_html(c, image_names: dict[str, str]) -> str:
    """The report as HTML (images by resource name)."""
    verdict_cls = "ok" if c.accepted else "bad"
    verdict = ("ACCEPTED: the site is commissioned" if c.accepted
               else "NOT ACCEPTED: the site is not commissioned")
    parts = [f"<html><head><style>{_CSS}</style></head><body>",
             f"<h1>UWB site commissioning report</h1>",
             "<table><tr><td><b>Site</b></td><td>" + html.escape(c.site) + "</td></tr>"
             "<tr><td><b>Date</b></td><td>" + html.escape(c.date) + "</td></tr>"
             "<tr><td><b>Technician</b></td><td>" + html.escape(c.technician) + "</td></tr></table>",
             f"<h2>Verdict</h2><p class='{verdict_cls}'>{verdict}</p><ul>"]
    parts += [f"<li>{html.escape(v)}</li>" for v in c.verdict]
    parts.append("</ul>")
    parts += [f"<p>{html.escape(s)}</p>" for s in c.summary]
    tables = list(c.tables)
    for t in tables[:2]:
        parts.append(_table(t))
    if "heatmap" in image_names:
        caption = ("Predicted horizontal tag error (3σ) over the floor, anchors with their 3σ "
                   "ellipses" + (", on the floor plan" if "plan" in image_names else "") + ".")
        parts.append(f"<h2 style='page-break-before: always'>Localization uncertainty map</h2>"
                     f"<p><img src='{image_names['heatmap']}' width='560'></p>"
                     f"<p class='note'>{html.escape(caption)}</p>")
    for t in tables[2:]:
        parts.append(_table(t))
    parts.append("<h2>Warnings</h2>")
    if c.warnings:
        parts.append("<ul>" + "".join(f"<li class='warn'>{html.escape(w)}</li>"
                                      for w in c.warnings) + "</ul>")
    else:
        parts.append("<p>None.</p>")
    parts.append("</body></html>")
    return "".join(parts)


def write_pdf(path, c) -> int:
    """Write ``report.pdf`` from a ReportContent; returns the number of pages."""
    _ensure_app()
    path = Path(path)
    writer = QPdfWriter(str(path))
    writer.setResolution(150)
    writer.setPageLayout(QPageLayout(QPageSize(QPageSize.PageSizeId.A4),
                                     QPageLayout.Orientation.Portrait,
                                     QMarginsF(15, 15, 15, 15), QPageLayout.Unit.Millimeter))
    writer.setTitle(f"Commissioning report: {c.site}")
    writer.setCreator("uwbc")
    doc = QTextDocument()
    names: dict[str, str] = {}
    img_path = c.extra.get("composite_png") or c.heatmap_png
    if img_path:
        img = QImage(str(img_path))
        if img.isNull():
            raise InputError(f"{img_path}: cannot read the map picture")
        doc.addResource(QTextDocument.ResourceType.ImageResource, QUrl("heatmap.png"), img)
        names["heatmap"] = "heatmap.png"
        if c.floor_plan:
            names["plan"] = str(c.floor_plan)
    doc.setHtml(report_html(c, names))
    # lay the text out on the page's printable width, in the writer's device pixels
    rect = writer.pageLayout().paintRectPixels(writer.resolution())
    scale = writer.resolution() / 96.0
    doc.setPageSize(QSizeF(rect.width() / scale, rect.height() / scale))
    pages = doc.pageCount()
    doc.print_(writer)
    del writer  # the file is complete once the writer is gone
    log.info("report: %s, %d page(s)", path, pages)
    return pages


def export_extras(ctx, folder: Path, files: dict) -> dict:
    """The wizard's export: verification.csv (when points were measured) and report.pdf.

    ``files`` are those the export already wrote (the heatmap PNG goes into the report).
    """
    from app.workflow import report, verify

    out = ctx.aligned
    extra = {}
    if ctx.verification:
        extra["verification"] = Path(folder) / "verification.csv"
        verify.write_csv_file(extra["verification"], ctx.verification)
    png = files.get("heatmap_png")
    if getattr(ctx, "floor_plan", None) is not None and out.map is not None:
        from app.gui.heatmap_image import render_png

        png = Path(folder) / "heatmap.png"  # the map on the floor plan
        render_png(png, out.map.grid, list(out.map.ellipsoids), relative=out.result.relative,
                   plan=ctx.floor_plan)
        files["heatmap_png"] = png
    content = report.content(site=ctx.session.site or "site", technician=getattr(ctx, "technician", ""),
                             result=out.result, heatmap=out.map, devices=ctx.session.devices,
                             calibrations=ctx.session.calibrations,
                             acceptance=ctx.session.acceptance, verification=ctx.verification,
                             warnings=list(out.result.warnings), heatmap_png=png,
                             floor_plan=getattr(ctx, "floor_plan_path", None))
    extra["report"] = Path(folder) / "report.pdf"
    write_pdf(extra["report"], content)
    return extra
