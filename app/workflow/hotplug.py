"""The connect step's hot-plug logic for the wizard (Qt-free; the page only calls it)."""

from __future__ import annotations

from app.link.portwatch import PortWatcher


def watch_step(watcher: PortWatcher, ctx) -> tuple[str, list[str]]:
    """Poll ``watcher``; forget failures of ports that are retried; returns (the ports line
    for the page, ports to connect now). ``ctx`` has ``failed_ports`` {path: message} and
    ``identities`` (objects with ``port``)."""
    for port in list(getattr(ctx, "failed_ports", {})):
        if port not in watcher.failed_at and port not in watcher.working:
            watcher.mark_failed(port)
    for ident in getattr(ctx, "identities", {}).values():
        watcher.mark_working(ident.port)
    ch = watcher.poll()
    for port in ch.due:
        ctx.failed_ports.pop(port, None)
        ctx.asked_ports.discard(port)
    found = watcher.present.values()
    text = ", ".join(f"{c.path} ({c.reason})" for c in found) or "no UWB board found on USB"
    if ch.problem:
        text += f" ({ch.problem})"
    return f"Ports: {text}", list(ch.due)
