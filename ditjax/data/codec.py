"""Image encode / decode / resize for the data pipeline.

OpenCV (a declared dependency) does the work. Where it is not installed (some GPU images ship Pillow, via
torchvision, but no OpenCV), Pillow is used instead so that data generation and training still run.
Both paths take and return RGB uint8 [H, W, 3].
"""

from __future__ import annotations

import io

import numpy as np

from ditjax.errors import InputError

try:
    import cv2
except ImportError:  # pragma: no cover - exercised only where OpenCV is missing
    cv2 = None


class CodecError(InputError, ValueError):
    """An image could not be encoded or decoded."""


def _pil():
    try:
        from PIL import Image
    except ImportError as err:
        raise ImportError("image coding needs opencv-python-headless (pip install opencv-python-headless) or "
                          "Pillow") from err
    return Image


def encode(rgb_HW3: np.ndarray, codec: str = "jpeg", jpeg_quality: int = 95) -> bytes:
    """RGB uint8 -> JPEG or PNG bytes."""
    if codec not in ("jpeg", "png"):
        raise CodecError(f"unknown image codec {codec!r}; expected 'jpeg' or 'png'")
    if cv2 is not None:
        bgr = np.ascontiguousarray(rgb_HW3[..., ::-1])  # OpenCV works in BGR
        if codec == "jpeg":
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        else:
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            raise CodecError(f"OpenCV failed to encode a {rgb_HW3.shape} image as {codec}")
        return buf.tobytes()
    out = io.BytesIO()
    img = _pil().fromarray(np.ascontiguousarray(rgb_HW3))
    if codec == "jpeg":
        img.save(out, format="JPEG", quality=int(jpeg_quality))
    else:
        img.save(out, format="PNG", compress_level=3)
    return out.getvalue()


def decode(data: bytes) -> np.ndarray | None:
    """JPEG/PNG bytes -> RGB uint8 [H, W, 3], or None when the bytes do not decode."""
    if not data:
        return None
    if cv2 is not None:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        return None if bgr is None else bgr[..., ::-1]
    try:
        return np.asarray(_pil().open(io.BytesIO(data)).convert("RGB"))
    except Exception:  # Pillow raises several error types for corrupt data
        return None


def resize(rgb_HW3: np.ndarray, hw) -> np.ndarray:
    """Resize to (H, W): area averaging when shrinking (as the reference), bilinear when enlarging."""
    h, w = hw
    shrink = h <= rgb_HW3.shape[0] and w <= rgb_HW3.shape[1]
    if cv2 is not None:
        return cv2.resize(rgb_HW3, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    image = _pil()
    method = image.Resampling.BOX if shrink else image.Resampling.BILINEAR
    return np.asarray(image.fromarray(rgb_HW3).resize((w, h), method))
