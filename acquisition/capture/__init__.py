"""The scanner: its devices opened as a rig, the scan plan, the frame order, the resumable run.

* :mod:`.rig`: :class:`Rig` and :func:`open_rig` (a rig file, or ``sim:TARGET``), with
  :mod:`.rig_config` (rig tables checked and made into devices; the simulated rig's settings);
* :mod:`.plan`: :class:`Plan`, :func:`load_plan`, :func:`resolve_plan` (what to capture);
* :mod:`.sequence`: :func:`build_sequence`, the scan's frame order (the simulator's too);
* :mod:`.run`: :func:`run_scan` (format-v1 scan folder), with :mod:`.journal` (resume);
* :mod:`.projector`: :func:`measure_projector_response` (a gray ramp with the rig).

The rig file, the plan file, the order of the frames and resuming are described in
``ACQUISITION.md`` beside this file.
"""

from .journal import LOG_NAME, ResumeError
from .plan import BUILTIN_PLAN, Plan, PlanError, load_plan, resolve_plan
from .projector import measure_projector_response
from .rig import Rig, load_rig_file, open_rig, parse_sim_spec
from .run import ScanInterrupted, ScanResult, check_scan_folder, rig_inputs, run_scan
from .sequence import SCENE_PROMPTS, Capture, build_sequence, console_operator

__all__ = [
    "Rig",
    "open_rig",
    "load_rig_file",
    "parse_sim_spec",
    "Plan",
    "PlanError",
    "BUILTIN_PLAN",
    "load_plan",
    "resolve_plan",
    "Capture",
    "SCENE_PROMPTS",
    "build_sequence",
    "console_operator",
    "ScanResult",
    "ScanInterrupted",
    "ResumeError",
    "LOG_NAME",
    "run_scan",
    "rig_inputs",
    "check_scan_folder",
    "measure_projector_response",
]
