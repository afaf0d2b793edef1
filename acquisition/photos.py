"""Deprecated path, kept until the import rewrite: use acquisition.scan.photos."""

# ruff: noqa: F401
from .scan.photos import (PhotoSet, PhotoSetError, RESPONSES, SATURATION, load_photo_set,
                          parse_image_selection, photo_geometry, photo_inputs, srgb_to_linear,
                          _Listing, _is_jpeg, _listing, _load_images, _load_mask, _read_rows,
                          _read_text, _to_gray, _unit_lights)
