"""Deprecated path, kept until the import rewrite: use acquisition.capture.sequence."""

# ruff: noqa: F401
from .capture.sequence import (BUILTIN_PLAN, CALIBRATION_ORDERS, Capture, LIGHTS, LOCK_NAME,
                               LOG_NAME, OperatorFn, Plan, PlanError, ProgressFn, ResumeError,
                               SCENE_PROMPTS, ScanInterrupted, ScanResult, build_sequence,
                               check_scan_folder, console_operator, load_plan,
                               measure_projector_response, resolve_plan, rig_inputs, run_scan,
                               _GROUPS, _Log, _ResumingWriter, _Runner, _SCAN_ENTRIES, _bad,
                               _bool, _clean_temporaries, _close, _compare_journal, _float,
                               _folder_lock, _frame_ok, _int, _journal_count, _manifest_sections,
                               _matches, _prepare_folder, _projector_section, _read_journal,
                               _restorable, _same, _toml_load)

__all__ = [
    "Plan", "Capture", "ScanResult", "PlanError", "ResumeError", "ScanInterrupted",
    "SCENE_PROMPTS", "LOG_NAME", "build_sequence", "resolve_plan", "run_scan", "console_operator",
    "load_plan",
]
