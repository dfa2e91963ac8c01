"""Decoding of the image payloads stored in frames (decode late: shards keep the source bytes)."""

from __future__ import annotations

import numpy as np
from isal import isal_zlib  # ISA-L inflate: byte-identical output, about twice zlib's speed on depth streams

from g3dlf_data.errors import DatasetError


def decode_depth(data: bytes, encoding: str, width: int, height: int) -> np.ndarray:
    """(H, W) uint16 depth in stored units (divide by the frame's depth_scale for metres)."""
    if encoding == "zlib_u16le":
        try:
            raw = isal_zlib.decompress(data)
        except isal_zlib.error as err:
            raise DatasetError(f"depth payload is not a valid zlib stream ({err})") from None
        if len(raw) != width * height * 2:
            raise DatasetError(f"depth stream holds {len(raw)} bytes, expected {width}x{height}x2")
        return np.frombuffer(raw, dtype="<u2").reshape(height, width)
    if encoding == "png_u16":
        return decode_png_u16(data)
    raise DatasetError(f"unknown depth encoding {encoding!r}")


def decode_png_u16(data: bytes) -> np.ndarray:
    """A 16-bit (or 8-bit) single-channel PNG as a 2-D array, values untouched."""
    import cv2

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2:
        raise DatasetError("payload is not a single-channel PNG")
    return image


def encode_png_u16(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image, dtype=np.uint16))
    if not ok:
        raise DatasetError("could not encode a 16-bit PNG")
    return buf.tobytes()


JPEG_MAGIC = b"\xff\xd8"
COLOR_REDUCTIONS = (1, 2, 4, 8)  # the scales libjpeg decodes in the DCT domain
REFERENCE_FRAME_MIN_SIDE = 240  # the reference trainer's ScanNet frames are 320x240


def reduction_for(width: int, height: int, min_side: int | None) -> int:
    """The largest of 8, 4, 2 that keeps both sides of a ``width`` x ``height`` image at least ``min_side``
    pixels, else 1 (also when ``min_side`` is None: full resolution)."""
    return next((r for r in COLOR_REDUCTIONS[:0:-1] if min_side and min(width, height) // r >= min_side), 1)


def encode_depth_zlib(units: np.ndarray) -> bytes:
    """(H, W) uint16 depth as a ``zlib_u16le`` stream (ISA-L level 1: fast; `decode_depth` reads it back)."""
    return isal_zlib.compress(np.ascontiguousarray(units, dtype="<u2").tobytes(), level=1)


def decode_color(data: bytes, reduction: int = 1, out: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB from the stored JPEG/PNG bytes, ``reduction`` times smaller on each side
    (rounded up), written into ``out`` when given (its shape must match).

    JPEG is decoded by libjpeg-turbo through simplejpeg straight into RGB at the reduced size (the DCT
    skips the detail it drops) and into ``out`` without a copy; measured against OpenCV's decode +
    BGR->RGB pass, Pillow's ``draft`` and OpenCV's ``IMREAD_COLOR_RGB`` in ``benchmarks/bench_episodes.py``,
    with the same pixels. Other formats (PNG) go through OpenCV, reduced by area averaging."""
    import simplejpeg

    if reduction not in COLOR_REDUCTIONS:
        raise ValueError(f"reduction must be one of {COLOR_REDUCTIONS}, got {reduction}")
    if data[:2] == JPEG_MAGIC:
        try:
            height, width, _, _ = simplejpeg.decode_jpeg_header(data)
            size = (-(-height // reduction), -(-width // reduction))
            if out is not None and out.shape != (*size, 3):
                raise DatasetError(
                    f"colour payload decodes to {size[1]}x{size[0]}, expected {out.shape[1]}x{out.shape[0]}"
                )
            image = simplejpeg.decode_jpeg(data, colorspace="RGB", min_height=size[0], min_width=size[1], buffer=out)
        except ValueError as err:
            raise DatasetError(f"colour payload does not decode as JPEG ({err})") from None
        if image.shape[:2] != size:  # libjpeg scales in eighths; these sizes are exact 1/r scales
            raise DatasetError(
                f"colour payload decodes to {image.shape[1]}x{image.shape[0]}, expected {size[1]}x{size[0]}"
            )
        return image
    import cv2

    flags = {
        1: cv2.IMREAD_COLOR_RGB,
        2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
        4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
        8: cv2.IMREAD_REDUCED_GRAYSCALE_8,
    }
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags[reduction] | cv2.IMREAD_COLOR_RGB)
    if image is None:
        raise DatasetError("colour payload does not decode as JPEG/PNG")
    if out is None:
        return image
    if out.shape != image.shape:
        raise DatasetError(
            f"colour payload decodes to {image.shape[1]}x{image.shape[0]}, expected {out.shape[1]}x{out.shape[0]}"
        )
    out[...] = image
    return out
