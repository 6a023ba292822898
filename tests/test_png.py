"""The simulator's PNG writer (services.io.png): lossless round trip through independent decoders."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion.errors import RigInputError
from services.io.png import decode_png_gray, encode_png_gray, read_png_gray, write_png_gray


@pytest.mark.parametrize("shape", [(1, 1), (3, 7), (64, 80), (513, 641)])
def test_round_trip_is_exact(shape: tuple[int, int], tmp_path: Path) -> None:
    rng = np.random.default_rng(sum(shape))
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    img[0, 0], img[-1, -1] = 0, 255  # the Up filter wraps modulo 256 between extreme neighbours
    path = tmp_path / "a.png"
    write_png_gray(path, img)
    back = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert back is not None and back.dtype == np.uint8 and back.shape == shape
    assert np.array_equal(back, img)
    # a second, independent decoder (matplotlib's, through Pillow) agrees
    from PIL import Image

    with Image.open(path) as im:
        assert im.mode == "L" and np.array_equal(np.asarray(im), img)
    # and the fast reader
    fast = decode_png_gray(path.read_bytes())
    assert fast is not None and np.array_equal(fast, img)


def test_fast_reader_leaves_other_pngs_to_opencv(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (40, 50), dtype=np.uint8)
    path = tmp_path / "cv.png"
    assert cv2.imwrite(str(path), img)  # adaptive filters: not the fast reader's
    assert decode_png_gray(path.read_bytes()) is None
    back = read_png_gray(path)
    assert back is not None and np.array_equal(back, img)
    colour = tmp_path / "rgb.png"
    assert cv2.imwrite(str(colour), np.dstack([img, img, img]))
    assert decode_png_gray(colour.read_bytes()) is None and np.array_equal(read_png_gray(colour), img)
    assert read_png_gray(tmp_path / "missing.png") is None
    assert decode_png_gray(encode_png_gray(img)[:-40]) is None  # truncated


def test_a_changed_pixel_changes_the_file() -> None:
    img = np.full((8, 8), 100, dtype=np.uint8)
    other = img.copy()
    other[5, 3] = 101
    a, b = encode_png_gray(img), encode_png_gray(other)
    assert a != b
    assert not np.array_equal(cv2.imdecode(np.frombuffer(a, np.uint8), 0), other)


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint16), np.zeros((4, 4, 3), np.uint8),
                                 np.zeros((0, 4), np.uint8)])
def test_bad_image_is_one_clear_error(bad: np.ndarray) -> None:
    with pytest.raises(RigInputError, match="PNG writer"):
        encode_png_gray(bad)


def test_unwritable_path_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RigInputError, match="cannot write"):
        write_png_gray(tmp_path / "missing" / "a.png", np.zeros((4, 4), np.uint8))
