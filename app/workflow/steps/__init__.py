"""The commissioning's step controllers: each step's procedure, without Qt (docs/wizard.md).

One controller per step of :class:`app.core.site.flow.PageId`, over a
:class:`~app.workflow.steps.base.StepContext` (the Session, the Flow, the database and a
small :class:`~app.workflow.steps.base.StationPort`). The wizard's pages render a
controller and forward the technician's input; ``uwbc commission`` drives the same
controllers with :func:`app.workflow.steps.driver.drive`. :data:`STEPS` lists them in
the flow's order, so a step added to the flow (an acceptance gate, a verification) is one
more entry here and one more page.
"""

from app.core.site.flow import PageId
from app.workflow.steps.base import (HandsRequest, Message, StationPort, Step, StepContext,
                                     StepOptions, Task)
from app.workflow.steps.connect import ConnectStep
from app.workflow.steps.devicecal import DeviceCalStep, known_delays
from app.workflow.steps.export import ExportStep, export_task
from app.workflow.steps.resume import RunProgress
from app.workflow.steps.solve import SolveOutcome, SolveStep, SurveyStep, solve_task, take_outcome
from app.workflow.steps.topology import TopologyStep, apply_clocks

#: The controller of each step, in the flow's order (the welcome page has none).
STEPS: dict[PageId, type[Step]] = {
    PageId.CONNECT: ConnectStep,
    PageId.DEVICE_CAL: DeviceCalStep,
    PageId.TOPOLOGY: TopologyStep,
    PageId.SURVEY: SurveyStep,
    PageId.UNCERTAINTY: SolveStep,
    PageId.EXPORT: ExportStep,
}

__all__ = ["STEPS", "Step", "StepContext", "StepOptions", "StationPort", "HandsRequest", "Task",
           "Message", "ConnectStep", "DeviceCalStep", "TopologyStep", "SurveyStep", "SolveStep",
           "ExportStep", "RunProgress", "SolveOutcome", "solve_task", "export_task",
           "take_outcome", "apply_clocks", "known_delays"]
