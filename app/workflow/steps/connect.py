"""Step 1 controller: who is connected, and can they be commissioned together.

The driver identifies the ports (the CLI over the serial stack at once, the wizard in one
link worker each) and hands each :class:`app.workflow.station.Identity` to
:meth:`ConnectStep.identified`. The step keeps the devices in the session (with what the
database knows), remembers them in the database, and for a resumed run checks that the same
devices (EUI-64) answer as when the run began.
"""

from __future__ import annotations

from dataclasses import replace

from app.core.site.flow import PageId
from app.workflow.station import remember_devices, statuses
from app.workflow.steps.base import Step


class ConnectStep(Step):
    """The identified devices, checked by the flow."""

    page_id = PageId.CONNECT

    def __init__(self, ctx, order: list[str] | None = None) -> None:
        super().__init__(ctx)
        self.identities: dict = {}
        self.order = {d: k for k, d in enumerate(order or [])}

    def identified(self, idents, *, use_database: bool = True) -> None:
        """Devices that answered (more may follow in the wizard)."""
        ctx = self.ctx
        for ident in idents:
            self.identities[ident.port] = ident  # by port: two devices may share a label
        ctx.defer(remember_devices, ctx.store, list(idents))
        ordered = sorted(self.identities.values(), key=lambda i: (self.order.get(i.id, 999), i.id))
        devices = statuses(ordered, ctx.store if use_database else None)
        prog = ctx.progress
        if prog is not None and prog.resumed:
            before = {d.id: d for d in prog.devices()}
            # what the database knew when the run began, not what the run itself stored
            devices = tuple(replace(d, known_delay=before[d.id].known_delay) if d.id in before
                            else d for d in devices)
        ctx.session.devices = devices
        ident = next(iter(self.identities.values()), None)
        if ident is not None:
            ctx.radio = ident.info.config

    def same_devices_as_before(self) -> bool:
        """For a resumed run: every device of the run answers again with its EUI-64."""
        prog = self.ctx.progress
        if prog is None or not prog.resumed:
            return True
        before = {d.id: d.eui64 for d in prog.devices()}
        now = {d.id: d.eui64 for d in self.ctx.session.devices}
        return not before or before == now

    def accept(self) -> bool:
        """The technician goes on: True when the flow lets them (then the step is done)."""
        verdict = self.verdict()
        for w in verdict.warnings:
            self.say(w, "warning")
        if not verdict.ok:
            self.fail("the devices cannot be commissioned: " + "; ".join(verdict.blockers))
            return False
        self.finish(self.ctx.session.devices)
        return True
