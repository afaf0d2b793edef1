"""Where the tests find the DiLiGenT photometric-stereo benchmark (Shi et al. 2016):
``$RELIEFSCAN_DATA/DiLiGenT``, else ``shared/data/DiLiGenT`` beside the checkout.  The tests
that read it are marked :data:`needs_data` and are skipped where it is not found."""

import os
from pathlib import Path

import pytest

DATA = (
    Path(os.environ.get("RELIEFSCAN_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    / "DiLiGenT"
)
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"DiLiGenT data not found at {DATA}")
