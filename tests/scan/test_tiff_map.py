"""Uncompressed TIFF frames are memory-mapped, not decoded (issue 20), after their header is
checked: the map gives the same samples as tifffile's decoder, a damaged file a clear error
naming it.  Small images in tmp_path; no Taichi."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import tifffile

from acquisition.errors import ImageFileError
from acquisition.scan import Camera, ScanWriter, load_scan
from acquisition.scan.imageio import map_tiff, read_image, write_png, write_tiff

from ._scanformat_helpers import AZ, _geometry, _image


def _frame(dtype=np.uint16, shape=(37, 53), seed=0) -> np.ndarray:
    top = np.iinfo(dtype).max
    return np.random.default_rng(seed).integers(0, top, shape, endpoint=True).astype(dtype)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_written_frame_is_mapped_and_equals_the_decoded_samples(tmp_path, dtype):
    a = _frame(dtype)
    p = write_tiff(tmp_path / "f.tif", a, fsync=False)
    m = map_tiff(p)
    assert m is not None and not m.flags.owndata  # a view of the map, not a decoded copy
    assert m.dtype == dtype and m.shape == a.shape and m.flags.c_contiguous
    np.testing.assert_array_equal(m, a)
    np.testing.assert_array_equal(m, tifffile.imread(p))  # the independent decoder
    np.testing.assert_array_equal(read_image(p, mapped=True), read_image(p))


def test_writing_into_the_map_never_changes_the_file(tmp_path):
    a = _frame()
    p = write_tiff(tmp_path / "f.tif", a, fsync=False)
    before = p.read_bytes()
    m = read_image(p, mapped=True)
    m[...] = 7  # copy-on-write: this process's pages only
    assert p.read_bytes() == before
    np.testing.assert_array_equal(read_image(p, mapped=True), a)


def test_contiguous_strips_are_mapped_as_one_run(tmp_path):
    a = _frame()
    p = tmp_path / "strips.tif"
    tifffile.imwrite(p, a, photometric="minisblack", rowsperstrip=5)  # 8 strips, back to back
    assert len(tifffile.TiffFile(p).pages[0].dataoffsets) == 8
    m = map_tiff(p)
    assert m is not None
    np.testing.assert_array_equal(m, a)


@pytest.mark.parametrize(
    "kwargs", [{"compression": "zlib"}, {"tile": (16, 16)}, {"byteorder": ">"}]
)
def test_other_layouts_are_decoded_not_mapped(tmp_path, kwargs):
    a = _frame(shape=(32, 48))
    p = tmp_path / "other.tif"
    tifffile.imwrite(p, a, photometric="minisblack", **kwargs)
    assert map_tiff(p) is None
    np.testing.assert_array_equal(read_image(p, mapped=True), a)


def test_png_and_multipage_files_are_not_mapped(tmp_path):
    a = _frame()
    assert map_tiff(write_png(tmp_path / "f.png", a, fsync=False)) is None
    p = tmp_path / "two.tif"
    tifffile.imwrite(p, np.stack([a, a]), photometric="minisblack")
    assert map_tiff(p) is None


def test_truncated_frame_names_the_file_and_the_bytes(tmp_path):
    p = write_tiff(tmp_path / "short.tif", _frame(), fsync=False)
    size = p.stat().st_size
    p.write_bytes(p.read_bytes()[: size - 100])
    with pytest.raises(ImageFileError) as info:
        read_image(p, mapped=True)
    assert str(p) in str(info.value)
    assert "truncated TIFF (pixel data end at byte" in str(info.value)
    assert f"the file has {size - 100} bytes" in str(info.value)


def _patch_tag(path: Path, tag: int, value: int) -> None:
    """Overwrite a LONG/SHORT tag's value in the first IFD of a little-endian classic TIFF."""
    data = bytearray(path.read_bytes())
    (ifd,) = struct.unpack_from("<I", data, 4)
    (n,) = struct.unpack_from("<H", data, ifd)
    for k in range(n):
        at = ifd + 2 + 12 * k
        code, kind, count = struct.unpack_from("<HHI", data, at)
        if code == tag:
            assert count == 1
            fmt = "<H" if kind == 3 else "<I"
            struct.pack_into(fmt, data, at + 8, value)
            path.write_bytes(bytes(data))
            return
    raise AssertionError(f"tag {tag} not in the first IFD")


def test_strip_size_that_disagrees_with_the_header_is_refused(tmp_path):
    a = _frame()
    p = write_tiff(tmp_path / "odd.tif", a, fsync=False)
    _patch_tag(p, 279, a.nbytes - 2)  # StripByteCounts one sample short
    with pytest.raises(ImageFileError, match=r"corrupt TIFF \(the strips hold .* need "):
        read_image(p, mapped=True)


def test_header_claiming_too_many_pixels_is_refused_before_mapping(tmp_path):
    p = write_tiff(tmp_path / "big.tif", _frame(), fsync=False)
    _patch_tag(p, 256, 60000)  # ImageWidth
    _patch_tag(p, 257, 60000)  # ImageLength
    with pytest.raises(ImageFileError) as info:
        read_image(p, mapped=True)
    assert str(p) in str(info.value) and "pixels" in str(info.value)


def test_damaged_directory_is_a_clear_error(tmp_path):
    p = write_tiff(tmp_path / "bad.tif", _frame(), fsync=False)
    data = bytearray(p.read_bytes())
    struct.pack_into("<I", data, 4, len(data) + 1000)  # first IFD beyond the end of the file
    p.write_bytes(bytes(data))
    with pytest.raises(ImageFileError) as info:
        read_image(p, mapped=True)
    assert str(p) in str(info.value) and "TIFF" in str(info.value)


def test_scan_writer_writes_tiff_by_default_and_reads_it_back_mapped(tmp_path):
    camera = Camera(12)
    frames = {}
    with ScanWriter(tmp_path / "s", geometry=_geometry(), camera=camera, fsync=False) as w:
        for k, a in enumerate(AZ):
            for r in ("white", "background_white"):
                frames[w.add_frame(_image(camera, k), r, azimuth_deg=a).file] = _image(camera, k)
    assert all(name.endswith(".tif") for name in frames)
    scan = load_scan(tmp_path / "s")
    for f in scan.frames:
        got = scan.read(f)
        assert not got.flags.owndata  # mapped
        np.testing.assert_array_equal(got, frames[f.file])
    scan.verify()
    with pytest.raises(ValueError, match="frame_format 'jpeg'; expected one of tiff, png"):
        ScanWriter(tmp_path / "t", geometry=_geometry(), camera=camera, frame_format="jpeg")
