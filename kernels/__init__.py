"""Compute kernels: pure array in, array out (Taichi kernels and numpy references).

No I/O, logging or hardware here.  Taichi is initialized only by
:mod:`kernels.runtime`; importing this package does not initialize it.

Modules: ``runtime`` (Taichi init), ``lambertian`` (photometric stereo, Eq. 1–3),
``brdf`` (Ward model in numpy, Eq. 4), ``ward`` (Ward fit and normal search, Eq. 4–5),
``phase_shift`` (four-frame step and fringe mean), ``structured_light`` (Carré, unwrapping,
phase to height, selection, Eq. 6–8), ``fusion`` (least-squares fusion, and the paper's
Eq. 9–15), ``color`` (Eq. 16–17), ``render`` (cast shadows), ``relight`` (relit views).
"""

import os as _os

# Taichi prints a banner when it is imported; a lab's scripts and logs want quiet libraries.
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
