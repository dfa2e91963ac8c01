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


def decode_color(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB from the stored JPEG/PNG bytes."""
    import cv2

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError("colour payload does not decode as JPEG/PNG")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
