"""Image conversion: numpy HxWx3 uint8 arrays (raw or JPEG/PNG-encoded) or encoded bytes."""
from __future__ import annotations

import io
from typing import Optional, Union

import numpy as np

from ._gen import policy_pb2 as pb

ImageLike = Union[np.ndarray, bytes, bytearray, memoryview]


def to_proto(image: ImageLike, encoding: str = "raw", jpeg_quality: int = 90) -> pb.Image:
    """Converts `image` to a vla.v1.Image.

    - bytes-like: a complete JPEG or PNG file, sent as is (`encoding` is ignored);
    - numpy array HxWx3 uint8 (RGB; HxW greyscale is expanded): `encoding` "raw" sends the
      pixels uncompressed, "jpeg" or "png" encodes them with Pillow first.
    """
    if isinstance(image, (bytes, bytearray, memoryview)):
        return pb.Image(encoded=bytes(image))
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image: expected a numpy array or bytes, got {type(image).__name__}")
    arr = image
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"image: expected shape HxWx3, got {image.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"image: expected dtype uint8, got {arr.dtype}")
    arr = np.ascontiguousarray(arr)
    if encoding == "raw":
        return pb.Image(raw=pb.RawImage(rgb=arr.tobytes(), width=arr.shape[1], height=arr.shape[0]))
    if encoding in ("jpeg", "png"):
        return pb.Image(encoded=encode(arr, encoding, jpeg_quality))
    raise ValueError(f"encoding: expected 'raw', 'jpeg' or 'png', got {encoding!r}")


def encode(arr: np.ndarray, fmt: str = "jpeg", jpeg_quality: int = 90) -> bytes:
    """Encodes an HxWx3 uint8 array as JPEG or PNG (needs Pillow)."""
    try:
        from PIL import Image as PILImage
    except ImportError as e:  # pragma: no cover
        raise ImportError("JPEG/PNG encoding needs Pillow (pip install Pillow, or python3-pil)") from e
    buf = io.BytesIO()
    kwargs: dict = {"quality": jpeg_quality} if fmt == "jpeg" else {}
    PILImage.fromarray(arr, "RGB").save(buf, format="JPEG" if fmt == "jpeg" else "PNG", **kwargs)
    return buf.getvalue()


def decode(data: bytes) -> Optional[np.ndarray]:
    """Decodes JPEG/PNG bytes to an HxWx3 uint8 array (needs Pillow)."""
    from PIL import Image as PILImage

    return np.asarray(PILImage.open(io.BytesIO(data)).convert("RGB"))
