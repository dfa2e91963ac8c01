"""Colour decoding: RGB straight from the JPEG/PNG bytes, full size or reduced, into a caller's buffer,
the same pixels as OpenCV's decode + BGR->RGB reference; bad payloads are named DatasetErrors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from g3dlf_data.errors import DatasetError
from g3dlf_data.scan.imaging import decode_color


def photo(height: int, width: int) -> np.ndarray:
    """A smooth gradient with grain, RGB: something JPEG keeps detail of at every scale."""
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:height, 0:width]
    base = np.stack([xx * 255 / width, yy * 255 / height, (xx + yy) % 256], -1)
    return np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)


REDUCED = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}


def reference(data: bytes, reduction: int) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), REDUCED[reduction]), cv2.COLOR_BGR2RGB)


@pytest.mark.parametrize("size", [(968, 1296), (101, 203)])  # the sensor's size, and odd sides (sizes round up)
def test_jpeg_decodes_to_the_reference_pixels_at_every_reduction(size):
    rgb = photo(*size)
    jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
    for reduction in (1, 2, 4, 8):
        expected = reference(jpeg, reduction)
        assert expected.shape[:2] == (-(-size[0] // reduction), -(-size[1] // reduction))
        assert np.array_equal(decode_color(jpeg, reduction), expected)
        stack = np.zeros((2, *expected.shape), np.uint8)
        out = decode_color(jpeg, reduction, out=stack[1])
        assert np.shares_memory(out, stack) and np.array_equal(stack[1], expected) and not stack[0].any()
    decoded = decode_color(jpeg).astype(int)
    error, swapped = np.abs(decoded - rgb).mean(), np.abs(decoded[..., ::-1] - rgb).mean()
    assert error < 8 and error < swapped / 4  # the picture, in RGB order (JPEG loses the grain, not the colours)


def test_png_decodes_to_rgb_and_reduces_like_opencv():
    rgb = photo(48, 64)
    data = cv2.imencode(".png", rgb[:, :, ::-1])[1].tobytes()
    assert np.array_equal(decode_color(data), rgb)
    assert np.array_equal(decode_color(data, 2), reference(data, 2))
    out = np.empty((24, 32, 3), np.uint8)
    assert decode_color(data, 2, out=out) is out and np.array_equal(out, reference(data, 2))


def test_bad_payloads_and_wrong_buffers_are_named():
    jpeg = cv2.imencode(".jpg", photo(24, 32))[1].tobytes()
    with pytest.raises(DatasetError, match="does not decode as JPEG"):
        decode_color(jpeg[:40])
    with pytest.raises(DatasetError, match="does not decode as JPEG/PNG"):
        decode_color(b"not an image")
    with pytest.raises(DatasetError, match="decodes to 16x12, expected 32x24"):
        decode_color(jpeg, 2, out=np.empty((24, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="reduction must be one of"):
        decode_color(jpeg, 3)
