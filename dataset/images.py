"""Images of the final manifest: stored once by content, and one route to the model.

A model is trained on JPEGs that the export stored (``store_jpeg``: RGB at the dataset's
image size, JPEG at its quality) and flies on renders. ``observation`` puts a render
through the same encode/decode, so a policy sees exactly what training saw; a picture
of another size is an error, not a squash (``ImageSizeError``). ``fit`` is the one resize
(``cv2.INTER_AREA``) a stage may apply before storing, e.g. a video frame.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from dataset.schema import IMAGE_SIZE
from manifests.hashing import sha256_bytes
from manifests.store import atomic_write_bytes

JPEG_QUALITY = 95
"""Default JPEG quality of stored images (normalize's ``jpeg_quality``)."""


class ImageSizeError(ValueError):
    """A picture whose size is not the model's input."""


def fit(image: np.ndarray, size: tuple[int, int] = IMAGE_SIZE) -> np.ndarray:
    """(H, W, 3) uint8 at ``size`` = (height, width): area-averaged when it is not already."""
    import cv2

    if tuple(image.shape[:2]) == tuple(size):
        return image
    return cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA)


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cannot encode a {rgb.shape} image as JPEG")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes → (H, W, 3) uint8 RGB."""
    import cv2

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("not a decodable JPEG")
    return image[:, :, ::-1]


def read_jpeg(path: str | Path) -> np.ndarray:
    """A stored JPEG → (H, W, 3) uint8 RGB (``OSError`` naming the file when unreadable)."""
    try:
        return decode_jpeg(Path(path).read_bytes())
    except ValueError:
        raise OSError(f"cannot read image {path}") from None


def _store(data: bytes, media: Path, folder: str, suffix: str) -> tuple[str, str]:
    """Bytes stored once by content: (sha256, ``FOLDER/ab/<sha256>.SUFFIX``) under ``media``."""
    digest = sha256_bytes(data)
    rel = f"{folder}/{digest[:2]}/{digest}.{suffix}"
    path = Path(media) / rel
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data, durable=False)  # the name says what a whole file holds
    return digest, rel


def store_jpeg(rgb: np.ndarray, media: Path, quality: int = JPEG_QUALITY) -> tuple[str, str]:
    """An RGB image stored as ``images/ab/<sha256>.jpg``: (sha256, relative path)."""
    return _store(encode_jpeg(rgb, quality), media, "images", "jpg")


DEPTH_SIZE = (42, 49)
"""(height, width) of a stored rendered depth map: the 168×294 image in 4×6 blocks."""


def depth_map(depth_m: np.ndarray, size: tuple[int, int] = DEPTH_SIZE) -> np.ndarray:
    """A rendered depth (metres along the axis; inf or 0 where nothing is hit) as what the
    depth stand-in stores and a policy sees: inverse depth (1/m, 0 for the sky, larger is
    nearer, as Depth-Anything's relative output), block-averaged to ``size``, rounded to
    float16 (returned as float32)."""
    import cv2

    d = np.asarray(depth_m, np.float32)
    inverse = np.where(np.isfinite(d) & (d > 0), 1.0 / np.maximum(d, 0.05), 0.0).astype(np.float32)
    if tuple(inverse.shape) != tuple(size):
        inverse = cv2.resize(inverse, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return inverse.astype(np.float16).astype(np.float32)


def store_depth(depth_m: np.ndarray, media: Path) -> tuple[str, str]:
    """A rendered depth stored as ``depth/ab/<sha256>.npy`` (``depth_map``, float16)."""
    buffer = io.BytesIO()
    np.save(buffer, depth_map(depth_m).astype(np.float16), allow_pickle=False)
    return _store(buffer.getvalue(), media, "depth", "npy")


def read_depth(path: str | Path) -> np.ndarray:
    """A stored depth map → (h, w) float32 inverse depth."""
    try:
        return np.load(Path(path), allow_pickle=False).astype(np.float32)
    except (OSError, ValueError) as exc:
        raise OSError(f"cannot read depth map {path} ({exc})") from None


def observation(rgb: np.ndarray, size: tuple[int, int] = IMAGE_SIZE, quality: int = JPEG_QUALITY) -> np.ndarray:
    """A render as training saw its images: the same JPEG encode and decode. ``size`` is
    the dataset's image size; a render of another size raises ``ImageSizeError``."""
    rgb = np.asarray(rgb)
    if tuple(rgb.shape[:2]) != tuple(size):
        raise ImageSizeError(f"the observation is {rgb.shape[0]}x{rgb.shape[1]}, the model was trained on "
                             f"{size[0]}x{size[1]} images: render at {size[0]}x{size[1]} (--resolution)")
    return decode_jpeg(encode_jpeg(rgb, quality))
