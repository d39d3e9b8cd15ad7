"""Image codec: OpenCV path, and the Pillow fallback used where OpenCV is missing, agree."""

import numpy as np
import pytest

from ditjax.data import codec


@pytest.fixture
def image():
    y, x = np.mgrid[0:24, 0:32]
    return np.stack([x * 8, y * 10, (x + y) * 4], -1).astype(np.uint8)


def _roundtrip(image):
    png = codec.decode(codec.encode(image, "png"))
    jpg = codec.decode(codec.encode(image, "jpeg", 95))
    return png, jpg, codec.resize(image, (12, 16)), codec.resize(image, (48, 64))


def test_opencv_roundtrip(image):
    png, jpg, small, big = _roundtrip(image)
    np.testing.assert_array_equal(png, image)
    assert np.abs(jpg.astype(int) - image).mean() < 2
    assert small.shape == (12, 16, 3) and big.shape == (48, 64, 3)
    assert codec.decode(b"not an image") is None and codec.decode(b"") is None
    with pytest.raises(codec.CodecError, match="unknown image codec"):
        codec.encode(image, "gif")


def test_pillow_fallback_matches_opencv(image, monkeypatch):
    pytest.importorskip("PIL", reason="Pillow is not installed; the fallback is only used where it is")
    ref = _roundtrip(image)
    monkeypatch.setattr(codec, "cv2", None)
    png, jpg, small, big = _roundtrip(image)
    np.testing.assert_array_equal(png, image)
    assert np.abs(jpg.astype(int) - image).mean() < 2
    # area averaging by 2x is an exact 2x2 mean in both libraries (up to rounding)
    assert np.abs(small.astype(int) - ref[2]).max() <= 1
    assert big.shape == ref[3].shape
    assert codec.decode(b"not an image") is None
