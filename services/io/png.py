"""Fast lossless 8-bit grayscale PNG writer for the simulator's frames, and its fast reader.

A noisy rendered frame barely compresses (≈ 0.5 byte per pixel whatever the zlib effort), so the cost of a
PNG is the encoder's speed. This writer builds the file directly: the PNG "Up" row filter (one vectorised
subtraction; every row gets filter type 2), one zlib stream from ISA-L (``isal``, level 1: several times
faster than zlib's Huffman-only mode, which OpenCV's fastest setting uses, and it releases the GIL) and the
three chunks IHDR, IDAT, IEND. Any PNG reader decodes it (the pixels are exactly the input's).

Measured on a rendered 1280×1024 frame (CPU time of the encoding thread): 6.3 ms and 0.55 byte/pixel, against
16.5 ms and 0.47 byte/pixel for ``cv2.imencode`` at level 1, Huffman-only, AVG filter.

The reader (:func:`read_png_gray`) decodes the files of this writer (and any 8-bit grayscale, non-interlaced
PNG whose rows are all "Up"- or all un-filtered) with one ISA-L inflate (GIL released) and the Up filter
undone by a compiled loop (:mod:`services.io.png_kernel`, GIL released); any other PNG is read by OpenCV.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError

__all__ = ["PNG_ZLIB_LEVEL", "decode_png_gray", "encode_png_gray", "read_png_gray", "write_png_gray"]

PNG_ZLIB_LEVEL = 1
"""ISA-L compression level (0..3) of the IDAT stream."""

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FILTER_UP = 2


def _chunk(tag: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(data, zlib.crc32(tag)) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", crc)


def encode_png_gray(image: NDArray[np.uint8]) -> bytes:
    """The PNG file (bytes) of an 8-bit grayscale image (H, W) uint8 (lossless; rows "Up"-filtered)."""
    from isal import isal_zlib

    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim != 2 or img.size == 0:
        raise RigInputError(f"PNG writer: expected a non-empty (H, W) uint8 image, got {img.dtype} {img.shape}")
    h, w = img.shape
    raw = np.empty((h, w + 1), dtype=np.uint8)  # each row: filter type byte, then the filtered pixels
    raw[:, 0] = _FILTER_UP
    raw[0, 1:] = img[0]
    np.subtract(img[1:], img[:-1], out=raw[1:, 1:])  # uint8 wraps modulo 256, as the Up filter defines
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)  # 8 bit, grayscale, deflate, adaptive filters, no interlace
    idat = isal_zlib.compress(raw, PNG_ZLIB_LEVEL)
    return _SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def write_png_gray(path: Path, image: NDArray[np.uint8]) -> None:
    """Write ``image`` (H, W) uint8 to ``path`` as PNG (:func:`encode_png_gray`); one clear error if it fails."""
    data = encode_png_gray(image)
    try:
        path.write_bytes(data)
    except OSError as exc:
        raise RigInputError(f"{path}: cannot write the image ({exc.strerror or exc})") from None


def decode_png_gray(data: bytes) -> NDArray[np.uint8] | None:
    """The image (H, W) uint8 of an 8-bit grayscale, non-interlaced PNG whose rows all have filter type Up (or
    all None), as :func:`encode_png_gray` writes; None for any other PNG (other filters, colour, bit depths,
    interlacing) or bytes that are not such a PNG. Chunk CRCs are not checked (the zlib stream's Adler-32 is)."""
    from isal import isal_zlib

    if data[:8] != _SIGNATURE:
        return None
    pos, idat, w = 8, [], 0
    h = 0
    while pos + 8 <= len(data):
        (n,) = struct.unpack_from(">I", data, pos)
        tag = data[pos + 4: pos + 8]
        body = data[pos + 8: pos + 8 + n]
        pos += 12 + n
        if tag == b"IHDR":
            if n != 13:
                return None
            w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if depth != 8 or colour != 0 or interlace != 0 or w == 0 or h == 0:
                return None
        elif tag == b"IDAT":
            idat.append(body)
        elif tag == b"IEND":
            break
    if not w or not idat:
        return None
    try:
        raw = isal_zlib.decompress(idat[0] if len(idat) == 1 else b"".join(idat))
    except Exception:  # isal's IsalError (untyped for mypy): a corrupt or truncated stream
        return None
    if len(raw) != h * (w + 1):
        return None
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, w + 1)
    filters = rows[:, 0]
    if np.all(filters == _FILTER_UP):
        from services.io.png_kernel import undo_up

        out = np.empty((h, w), dtype=np.uint8)
        undo_up(rows, out)  # compiled, GIL released: 0.5 ms at 1280×1024 against 2 ms row by row in numpy
        return out
    if np.all(filters == 0):
        return rows[:, 1:].copy()
    return None


def read_png_gray(path: Path) -> NDArray[np.uint8] | None:
    """An 8-bit grayscale image (H, W) from ``path``: :func:`decode_png_gray` where it applies, else OpenCV's
    reader (``cv2.IMREAD_GRAYSCALE``); None if the file is missing or unreadable (as ``cv2.imread``)."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    img = decode_png_gray(data)
    if img is not None:
        return img
    import cv2

    out = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    return None if out is None else np.asarray(out, dtype=np.uint8)
