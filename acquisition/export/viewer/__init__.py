"""The offline relighting viewer: ``reliefscan view OUT`` writes ``OUT/viewer/`` (see
:mod:`acquisition.export.viewer.build` for the layout and :mod:`acquisition.export.viewer.serve` for
``--serve``).  The page itself is hand-written WebGL2 in ``assets/`` (package data)."""

from .build import (
    VIEWER_DIR,
    VIEWER_KIND,
    ViewerConfig,
    ViewerMaps,
    build_levels,
    load_maps,
    viewer_inputs,
    write_viewer,
)
from .serve import serve_viewer

__all__ = [
    "VIEWER_DIR",
    "VIEWER_KIND",
    "ViewerConfig",
    "ViewerMaps",
    "build_levels",
    "load_maps",
    "viewer_inputs",
    "write_viewer",
    "serve_viewer",
]
