"""Compute kernels: pure array in, array out (Taichi kernels and numpy references).

No I/O, logging or hardware here.  Taichi is initialized only by
:mod:`kernels.runtime`; importing this package does not initialize it.

Modules: ``runtime`` (Taichi init), ``lambertian`` (photometric stereo, Eq. 1–3),
``brdf`` (Ward model, Eq. 4), ``phase_shift`` (four-frame step and fringe mean),
``render`` (cast shadows).
"""
