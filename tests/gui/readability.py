"""Checks that the text on screen can be read in full: no elided or clipped button, check-box
or label text, no table header cut, no two plot labels on each other.

Each check measures the text with the widget's own font metrics and compares it with the
room the widget's style gives it; it returns plain-words problems (empty when all fits).
"""

from __future__ import annotations

import re

from PySide6.QtCore import Qt
from PySide6.QtGui import QTextDocument
from PySide6.QtWidgets import (QAbstractButton, QCheckBox, QHeaderView, QLabel, QPushButton,
                               QRadioButton, QStyle, QStyleOptionButton, QTableView, QWidget)

#: Pixels of slack before a text counts as clipped (rounding of font metrics).
SLACK_PX = 1


def _shown(w: QWidget) -> bool:
    return w.isVisible() and w.width() > 0 and w.height() > 0


def _name(w: QWidget) -> str:
    return w.objectName() or type(w).__name__


def _plain(text: str) -> str:
    return re.sub(r"&(?!&)", "", text).replace("&&", "&")


def button_problems(b: QAbstractButton) -> list[str]:
    text = _plain(b.text())
    if not text:
        return []
    opt = QStyleOptionButton()
    b.initStyleOption(opt)
    style = b.style()
    if isinstance(b, QCheckBox):
        room = style.subElementRect(QStyle.SubElement.SE_CheckBoxContents, opt, b).width()
    elif isinstance(b, QRadioButton):
        room = style.subElementRect(QStyle.SubElement.SE_RadioButtonContents, opt, b).width()
    elif isinstance(b, QPushButton):
        room = style.subElementRect(QStyle.SubElement.SE_PushButtonContents, opt, b).width()
    else:
        room = b.contentsRect().width()
    need = b.fontMetrics().horizontalAdvance(text)
    if need > room + SLACK_PX:
        return [f"{type(b).__name__} '{text}' is clipped: needs {need} px, has {room} px"]
    if isinstance(b, QPushButton) and b.width() + SLACK_PX < b.minimumSizeHint().width():
        return [f"QPushButton '{text}' is narrower ({b.width()} px) than its text needs "
                f"({b.minimumSizeHint().width()} px)"]
    return []


def label_problems(lab: QLabel) -> list[str]:
    text = lab.text()
    if not text or lab.pixmap() is not None and not lab.pixmap().isNull():
        return []
    rect = lab.contentsRect()
    m = lab.margin() * 2
    rich = lab.textFormat() == lab.textFormat().RichText or (
        lab.textFormat() == lab.textFormat().AutoText and "<" in text and ">" in text)
    if lab.wordWrap():
        need_h = lab.heightForWidth(lab.width())
        if need_h > lab.height() + SLACK_PX:
            return [f"QLabel '{text[:50]}' is cut at the bottom: needs {need_h} px high, has "
                    f"{lab.height()} px"]
        return []
    if rich:
        doc = QTextDocument()
        doc.setDefaultFont(lab.font())
        doc.setDocumentMargin(0)
        doc.setHtml(text)
        need = int(doc.idealWidth() + 0.999)
    else:
        need = max(lab.fontMetrics().horizontalAdvance(line) for line in text.split("\n"))
    room = rect.width() - m - max(lab.indent(), 0)
    if need > room + SLACK_PX:
        return [f"QLabel '{text[:50]}' is clipped: needs {need} px, has {room} px"]
    return []


def header_problems(h: QHeaderView) -> list[str]:
    model = h.model()
    if model is None:
        return []
    out = []
    fm = h.fontMetrics()
    orient = h.orientation()
    for k in range(h.count()):
        if h.isSectionHidden(k):
            continue
        text = str(model.headerData(k, orient) or "")
        size = h.sectionSize(k)
        need = fm.horizontalAdvance(text) + 8  # the section's padding
        if orient.name == "Horizontal" and need > size + SLACK_PX:
            out.append(f"table header '{text}' is cut: needs {need} px, has {size} px")
    return out


def table_problems(t: QTableView) -> list[str]:
    """Cells whose text does not fit their column (tables that elide on the left, such as
    the ports' paths that keep their tail on purpose, are left out)."""
    if t.textElideMode() != Qt.TextElideMode.ElideRight or t.model() is None:
        return []
    out = []
    fm = t.fontMetrics()
    model = t.model()
    for r in range(model.rowCount()):
        for c in range(model.columnCount()):
            if t.isColumnHidden(c):
                continue
            text = str(model.data(model.index(r, c)) or "")
            need = fm.horizontalAdvance(text) + 8  # the cell's padding
            if text and need > t.columnWidth(c) + SLACK_PX:
                out.append(f"table cell '{text}' is cut: needs {need} px, has {t.columnWidth(c)} px")
    return out


def widget_problems(root: QWidget) -> list[str]:
    """Every readability problem among the visible widgets under ``root``."""
    out = []
    for w in [root] + root.findChildren(QWidget):
        if not _shown(w):
            continue
        if isinstance(w, QAbstractButton):
            out += button_problems(w)
        elif isinstance(w, QLabel):
            out += label_problems(w)
        elif isinstance(w, QHeaderView):
            out += header_problems(w)
        elif isinstance(w, QTableView):
            out += table_problems(w)
    return out


def text_item_problems(name: str, items) -> list[str]:
    """Pairs of plot labels (pyqtgraph TextItems) whose boxes overlap in scene coordinates,
    and labels outside their plot's view box."""
    boxes = []
    for t in items:
        if not t.isVisible():
            continue
        boxes.append((t.textItem.toPlainText(), t.mapRectToScene(t.boundingRect())))
    out = []
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            inter = boxes[i][1].intersected(boxes[j][1])
            if inter.width() > SLACK_PX and inter.height() > SLACK_PX:
                out.append(f"{name}: labels '{boxes[i][0]}' and '{boxes[j][0]}' overlap")
    for t in items:
        vb = t.getViewBox()
        if vb is None or not t.isVisible():
            continue
        frame = vb.sceneBoundingRect().adjusted(-2, -2, 2, 2)
        if not frame.contains(t.mapRectToScene(t.boundingRect())):
            out.append(f"{name}: label '{t.textItem.toPlainText()}' sticks out of the plot")
    return out


def sibling_problems(root: QWidget) -> list[str]:
    """Visible widgets of one parent that sit on each other (a layout squeezed below the
    minimum its contents need spills one widget over the next)."""
    out = []
    for parent in [root] + root.findChildren(QWidget):
        if not _shown(parent):
            continue
        kids = [w for w in parent.children() if isinstance(w, QWidget) and _shown(w)
                and not w.isWindow()]
        for i in range(len(kids)):
            for j in range(i + 1, len(kids)):
                inter = kids[i].geometry().intersected(kids[j].geometry())
                if inter.width() > SLACK_PX and inter.height() > SLACK_PX:
                    out.append(f"{_name(kids[i])} and {_name(kids[j])} overlap by "
                               f"{inter.width()} x {inter.height()} px")
    return out


def plot_problems(name: str, pw) -> list[str]:
    """A pyqtgraph PlotWidget: its title fits, its legend is inside the widget and off the
    data."""
    if not _shown(pw):
        return []
    pi = pw.getPlotItem()
    out = []
    if pi.width() > pw.width() + SLACK_PX or pi.height() > pw.height() + SLACK_PX:
        out.append(f"{name}: the plot ({pi.width():.0f} x {pi.height():.0f} px) is cut by its "
                   f"widget ({pw.width()} x {pw.height()} px)")
    title = pi.titleLabel
    if title.isVisible() and title.text:
        need = title.item.boundingRect().width()
        if need > pi.width() + SLACK_PX:
            out.append(f"{name}: title '{title.text}' is cut: needs {need:.0f} px, has {pi.width():.0f}")
    legend = getattr(pi, "legend", None)
    if legend is not None and legend.isVisible() and legend.items:
        box = legend.sceneBoundingRect()
        frame = type(box)(0, 0, pw.width(), pw.height())
        if not frame.adjusted(-SLACK_PX, -SLACK_PX, SLACK_PX, SLACK_PX).contains(box):
            out.append(f"{name}: the legend is cut by the widget's edge")
        inter = box.intersected(pi.getViewBox().sceneBoundingRect())
        if inter.width() > SLACK_PX and inter.height() > SLACK_PX:
            out.append(f"{name}: the legend covers the data")
        for _, label in legend.items:
            need, room = label.item.boundingRect().width(), label.geometry().width()
            if need > room + SLACK_PX:
                out.append(f"{name}: legend entry '{label.text}' is cut: needs {need:.0f} px, "
                           f"has {room:.0f}")
    for k in range(pi.layout.count()):
        item = pi.layout.itemAt(k)
        if hasattr(item, "text_width_px") and item.isVisible():
            need, room = item.text_width_px(), item.geometry().width()
            if need > room + SLACK_PX:
                out.append(f"{name}: '{item.text}' is cut: needs {need:.0f} px, has {room:.0f}")
    return out
