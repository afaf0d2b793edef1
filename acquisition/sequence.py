"""Deprecated path, kept until the import rewrite: use acquisition.capture."""

# ruff: noqa: F401
from .capture.plan import (BUILTIN_PLAN, CALIBRATION_ORDERS, LIGHTS, Plan, PlanError, load_plan,
                           resolve_plan, _GROUPS, _bad, _bool, _float, _int, _toml_load)
from .capture.sequence import (Capture, OperatorFn, SCENE_PROMPTS, build_sequence,
                               console_operator)
from .capture.journal import (LOCK_NAME, LOG_NAME, ResumeError, _Log, _ResumingWriter,
                              _clean_temporaries, _close, _compare_journal, _folder_lock,
                              _frame_ok, _journal_count, _manifest_sections, _matches,
                              _read_journal, _restorable, _same)
from .capture.run import (ProgressFn, ScanInterrupted, ScanResult, check_scan_folder, rig_inputs,
                          run_scan, _Runner, _SCAN_ENTRIES, _prepare_folder, _projector_section)
from .capture.projector import (measure_projector_response)

__all__ = [
    "Plan", "Capture", "ScanResult", "PlanError", "ResumeError", "ScanInterrupted",
    "SCENE_PROMPTS", "LOG_NAME", "build_sequence", "resolve_plan", "run_scan", "console_operator",
    "load_plan",
]
