"""What the PNG pre-check costs against the decode it protects (issue 14).

    python -m scripts.bench.png_check [FILE.png ...]

Per file, the best of 7 runs of: the chunk walk with CRCs only, the full
:func:`acquisition.scan.png_check.check_png_chunks` (CRCs + inflating the IDAT stream and
checking its size), and OpenCV's decode (libpng).  Without files it writes and times a
5 Mpx 16-bit frame (2448 x 2048, a sine pattern with noise, like a fringe frame).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _best_ms(fn, n: int = 7) -> float:
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * min(times)


def _synthetic(folder: Path) -> Path:
    from acquisition.scan.imageio import write_png

    rng = np.random.default_rng(0)
    cols = np.arange(2448)[None, :]
    img = 30000 + 20000 * np.sin(cols / 7.0) + rng.normal(0, 300, (2048, 2448))
    return write_png(
        folder / "frame_5mpx.png", np.clip(img, 0, 65535).astype(np.uint16), fsync=False
    )


def measure(path: Path) -> dict:
    import cv2

    from acquisition.scan import png_check

    data = path.read_bytes()
    full = _best_ms(lambda: png_check.check_png_chunks(path, data))
    inflate = png_check._check_idat_stream
    png_check._check_idat_stream = lambda *a: None  # the chunk walk alone
    try:
        crc = _best_ms(lambda: png_check.check_png_chunks(path, data))
    finally:
        png_check._check_idat_stream = inflate
    buf = np.frombuffer(data, np.uint8)
    decode = _best_ms(lambda: cv2.imdecode(buf, cv2.IMREAD_UNCHANGED))
    return {
        "file": str(path),
        "mb": len(data) / 1e6,
        "crc_ms": crc,
        "check_ms": full,
        "decode_ms": decode,
    }


def main(argv: list[str]) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        files = [Path(a) for a in argv] or [_synthetic(Path(tmp))]
        for f in files:
            r = measure(f)
            print(
                f"{r['file']}: {r['mb']:.1f} MB: CRCs {r['crc_ms']:.1f} ms, CRCs + inflate "
                f"{r['check_ms']:.1f} ms, OpenCV decode {r['decode_ms']:.1f} ms"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
