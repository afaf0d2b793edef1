"""Deprecated path, kept until the import rewrite: use acquisition.scan."""

# ruff: noqa: F401
from .scan.model import (AZIMUTH_TOL_DEG, BACKGROUND_COLOR_ROLES, BIT_DEPTHS, CARRE_STEPS,
                         COLOR_ROLES, Camera, FORMAT, FORMAT_VERSION, FRAMES_DIR, FRINGE_ROLES,
                         Frame, Geometry, MANIFEST_NAME, MAX_PHASE_STEPS, MIN_PHASE_STEPS,
                         PARTIAL_NAME, PERIOD_TOL_MM, PER_AZIMUTH_ROLES, PHASE_DIRECTIONS,
                         RESPONSE_TYPES, ROLES, Response, _SHOW_MAX, _angle_diff,
                         _azimuth_problems, _describe_key, _fmt, _fmt_list, _is_int, _is_number,
                         _num, _show, _table_problems)
from .scan.validation import (manifest_problems, schema, _ABS_RE, _Checked, _SECTION_ORDER,
                              _check, _check_frames, _check_fringe_role, _check_sets, _clean,
                              _dotted, _expected, _file_problems, _found, _frame_label, _label,
                              _schema_dict, _schema_problems, _schema_text, _subschema, _validator)
from .scan.reader import (Scan, load_scan, _BadConstant, _read_manifest, _reject_constant)
from .scan.writer import (ScanWriter, projector_section)

__all__ = [
    "FORMAT", "FORMAT_VERSION", "MANIFEST_NAME", "PARTIAL_NAME", "ROLES", "PER_AZIMUTH_ROLES",
    "FRINGE_ROLES", "COLOR_ROLES", "BACKGROUND_COLOR_ROLES", "BIT_DEPTHS", "CARRE_STEPS",
    "MIN_PHASE_STEPS", "MAX_PHASE_STEPS", "Geometry", "Response", "Camera", "Frame", "Scan",
    "ScanWriter", "load_scan", "manifest_problems", "schema", "projector_section",
]
