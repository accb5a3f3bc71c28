"""Device ids: one charset for every id that enters the tool (site, CSV, imports, wire).

An id is a name, never a path: it may be used to build a file name (``uwb-<ID>`` port links,
per-device outputs), so it holds only letters, digits, ``_``, ``.``, ``-`` and ``@`` (tag stops
are ``TAG@K``), starts with a letter, digit or ``_`` (so never ``.``, ``..``, an option or a
spreadsheet formula) and is at most :data:`MAX_ID_CHARS` characters long.
"""

from __future__ import annotations

import json
import re

from app.errors import InputError

#: Longest id accepted anywhere (site ids are further limited to 16, the device label).
MAX_ID_CHARS = 64
_ID_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.@\-]*")
RULE = ("letters, digits, '_', '.', '-' and '@' only, starting with a letter, digit or '_', "
        f"at most {MAX_ID_CHARS} characters")


def is_valid_id(value: object, max_chars: int = MAX_ID_CHARS) -> bool:
    """True when ``value`` is a string in the id charset (see the module docstring)."""
    return (isinstance(value, str) and 0 < len(value) <= max_chars
            and _ID_RE.fullmatch(value) is not None)


def _show(value: object) -> str:
    text = json.dumps(value, ensure_ascii=True) if isinstance(value, (str, int, float)) or value is None \
        else type(value).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def check_id(value: object, where: str, max_chars: int = MAX_ID_CHARS) -> str:
    """``value`` itself when it is a valid id; InputError naming ``where`` otherwise.

    The message is always one line: the bad value is shown JSON-escaped and shortened.
    """
    if not is_valid_id(value, max_chars):
        rule = RULE.replace(str(MAX_ID_CHARS), str(max_chars))
        raise InputError(f"{where}: {_show(value)} is not a device id ({rule})")
    return value  # type: ignore[return-value]
