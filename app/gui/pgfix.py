"""One pyqtgraph workaround, applied once when a view module is imported.

pyqtgraph issue 472: when Python's garbage collector frees a plot whose Qt half lives a moment
longer, Qt may still ask one of its LabelItems for its size hint after the label's Python
attributes are gone, and pyqtgraph raises AttributeError inside Qt's event loop (a traceback
on the console, long after the page that owned the plot was closed). A label in that state
has no size: it answers 0 x 0.
"""

from __future__ import annotations

from pyqtgraph.graphicsItems.LabelItem import LabelItem
from PySide6.QtCore import QSizeF

_size_hint = LabelItem.sizeHint


def _safe_size_hint(self, hint, constraint=None):
    if getattr(self, "_sizeHint", None) is None:
        return QSizeF(0, 0)
    return _size_hint(self, hint, constraint)


if not getattr(LabelItem.sizeHint, "_uwbc_safe", False):
    _safe_size_hint._uwbc_safe = True
    LabelItem.sizeHint = _safe_size_hint
