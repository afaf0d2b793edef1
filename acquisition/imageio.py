"""Deprecated path, kept until the import rewrite: use acquisition.scan.imageio."""

# ruff: noqa: F401
from .scan.imageio import (ImageHeader, JPEG_SIGNATURE, MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE,
                           PNG_SIGNATURE, TIFF_SIGNATURES, atomic_write, check_png_chunks,
                           image_kind, image_size, jpeg_size, read_header, read_image,
                           size_problem, write_bytes_atomic, write_json_atomic, write_png,
                           write_tiff, write_tiff_float32, _PNG_COLOR, _PNG_DEPTHS,
                           _check_integer_image, _fsync_dir, _imdecode, _one_line, _open_error,
                           _png_header, _read_tiff, _tiff_header, _tiff_width_height)

__all__ = [
    "ImageHeader", "image_kind", "read_header", "read_image", "write_png", "write_tiff",
    "write_tiff_float32", "atomic_write", "write_bytes_atomic", "write_json_atomic",
]
