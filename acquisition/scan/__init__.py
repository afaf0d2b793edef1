"""The scan format v1: a folder with a JSON manifest ``scan.json`` and lossless frames.

The specification a person can write a scan from is ``acquisition/scan/SCAN_FORMAT.md``;
the structural truth is the JSON Schema ``schema/scan-v1.schema.json``.

* :mod:`.model`: the format's constants, :class:`Geometry`, :class:`Camera`,
  :class:`Response`, :class:`Frame`;
* :mod:`.validation`: the schema and the rules beyond it (:func:`manifest_problems`), the
  frames' rules in :mod:`.frame_rules`;
* :mod:`.reader`: :func:`load_scan` and :class:`Scan`;
* :mod:`.writer`: :class:`ScanWriter` (atomic, journaled) and :func:`projector_section`;
* :mod:`.projector_response`: the projector's response (the manifest's ``projector``
  section), its fit from a gray ramp and its inverse;
* :mod:`.imageio`: lossless image files (header reads, decoding, atomic writes);
* :mod:`.photos`: photo sets with known light directions (DiLiGenT, RTI ``.lp``), the
  other input a reconstruction takes.
"""

from .model import (
    BACKGROUND_COLOR_ROLES,
    BIT_DEPTHS,
    CARRE_STEPS,
    COLOR_ROLES,
    FORMAT,
    FORMAT_VERSION,
    FRINGE_ROLES,
    MANIFEST_NAME,
    MAX_PHASE_STEPS,
    MIN_PHASE_STEPS,
    PARTIAL_NAME,
    PER_AZIMUTH_ROLES,
    ROLES,
    Camera,
    Frame,
    Geometry,
    Response,
)
from .projector_response import ProjectorResponse
from .reader import Scan, load_scan
from .validation import manifest_problems, schema
from .writer import ScanWriter, projector_section

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "PARTIAL_NAME",
    "ROLES",
    "PER_AZIMUTH_ROLES",
    "FRINGE_ROLES",
    "COLOR_ROLES",
    "BACKGROUND_COLOR_ROLES",
    "BIT_DEPTHS",
    "CARRE_STEPS",
    "MIN_PHASE_STEPS",
    "MAX_PHASE_STEPS",
    "Geometry",
    "Response",
    "Camera",
    "Frame",
    "Scan",
    "ScanWriter",
    "ProjectorResponse",
    "load_scan",
    "manifest_problems",
    "schema",
    "projector_section",
]
