"""Camera images, torch-free: decode (OpenCV, by content) and resize with the intrinsic adjusted.

:func:`read_image` decodes by content (JPEG or PNG, whatever the name) into (H, W, 3) uint8 RGB, optionally
at a reduced size; :func:`resize_image` resizes (and optionally crops) with the intrinsic adjusted to match;
:func:`read_resized` does both for a :class:`~sdprior.sensors.cameras.CameraFrame` at a network's input
size. Pixel convention: :mod:`sdprior.sensors.cameras`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ConfigError, DatasetError, InputFileError

if TYPE_CHECKING:
    from .cameras import CameraFrame


#: OpenCV's reduced decodes (JPEG: scaled in the DCT, several times faster than a full decode)
_REDUCED_FLAGS = {
    1: "IMREAD_COLOR",
    2: "IMREAD_REDUCED_COLOR_2",
    4: "IMREAD_REDUCED_COLOR_4",
    8: "IMREAD_REDUCED_COLOR_8",
}


def read_image(path: str | Path, reduction: int = 1) -> np.ndarray:
    """The image file as (H, W, 3) uint8 RGB, decoded by its content (JPEG, PNG, ...) with OpenCV.

    ``reduction`` 2, 4 or 8 decodes at 1/2, 1/4, 1/8 of the size (ceil; for JPEG in the DCT, much faster
    than decoding all and resizing); pixel k of the result is centred on original pixel (k + 0.5) r - 0.5,
    so its intrinsic is ``resize_intrinsic(K, (1/r, 1/r))`` (:func:`read_resized` does both).
    :class:`DatasetError` for a missing file, :class:`InputFileError` for one OpenCV cannot decode.
    """
    import cv2

    if reduction not in _REDUCED_FLAGS:
        raise ConfigError(f"reduction must be one of {', '.join(map(str, _REDUCED_FLAGS))}, not {reduction!r}")

    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise DatasetError(f"camera image not found: {path}") from None
    except IsADirectoryError:
        raise InputFileError(f"{path} is a directory, not an image") from None
    except OSError as exc:
        raise InputFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    image = cv2.imdecode(data, getattr(cv2, _REDUCED_FLAGS[reduction])) if data.size else None
    if image is None:
        raise InputFileError(f"{path} is not a readable image (OpenCV cannot decode its {data.size:,} bytes)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def resize_intrinsic(
    intrinsic: np.ndarray, scale_xy: tuple[float, float], crop_offset: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """K of an image resized by (sx, sy) (pixel centres aligned, as ``cv2.resize``: u' = sx (u + 0.5) - 0.5)
    and then cropped at (left, top) pixels of the resized image."""
    sx, sy = scale_xy
    left, top = crop_offset
    post = np.array([[sx, 0.0, 0.5 * sx - 0.5 - left], [0.0, sy, 0.5 * sy - 0.5 - top], [0.0, 0.0, 1.0]])
    return post @ np.asarray(intrinsic, dtype=np.float64)


def resize_image(
    image: np.ndarray,
    intrinsic: np.ndarray,
    size: tuple[int, int],
    crop: tuple[int, int, int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(image resized to ``size`` = (width, height) pixels, then cropped to ``crop`` = (left, top, right,
    bottom) of the resized image if given; its intrinsic 3x3).

    HDMapNet and P-MapNet (``sample_augmentation`` and ``image.py`` ``img_transform`` of their datasets)
    resize nuScenes' 1600x900 images straight to 352x128 (x 0.22 and x 0.142: the aspect ratio is not
    kept) and crop nothing; their ``post_rot`` is diag(sx, sy), which leaves out the half-pixel term
    this function includes (<= 0.4 px at 352 wide). Downscaling uses ``cv2.INTER_AREA`` (no aliasing),
    upscaling ``cv2.INTER_LINEAR``. The image keeps its dtype and channels.
    """
    import cv2

    width, height = (int(v) for v in size)
    if width < 1 or height < 1:
        raise ConfigError(f"size must be positive (width, height) pixels, not {size!r}")
    h0, w0 = image.shape[:2]
    sx, sy = width / w0, height / h0
    interpolation = cv2.INTER_AREA if sx < 1 and sy < 1 else cv2.INTER_LINEAR
    out = cv2.resize(image, (width, height), interpolation=interpolation) if (sx, sy) != (1, 1) else image.copy()
    left, top = 0, 0
    if crop is not None:
        left, top, right, bottom = (int(v) for v in crop)
        if not (0 <= left < right <= width and 0 <= top < bottom <= height):
            raise ConfigError(f"crop {crop!r} is not inside the resized {width}x{height} image")
        out = np.ascontiguousarray(out[top:bottom, left:right])
    return out, resize_intrinsic(intrinsic, (sx, sy), (left, top))


def read_resized(
    frame: CameraFrame, size: tuple[int, int], crop: tuple[int, int, int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(frame's image at ``size`` = (width, height), then ``crop``ped; its intrinsic): what a loader feeding
    a network wants (HDMapNet: 352x128). Decodes at the largest :func:`read_image` reduction that still
    gives at least ``size`` (nuScenes' 1600x900 for 352x128: 1/4, 400x225), then
    :func:`resize_image`; :class:`DatasetError` when the image is not the frame's size."""
    width, height = (int(v) for v in size)
    reduction = max(r for r in _REDUCED_FLAGS if r == 1 or (frame.width // r >= width and frame.height // r >= height))
    image = read_image(frame.path, reduction)
    expected = (-(-frame.width // reduction), -(-frame.height // reduction))
    if (image.shape[1], image.shape[0]) != expected:
        raise DatasetError(
            f"camera {frame.name}: image {frame.path} is not {frame.size[0]}x{frame.size[1]} pixels as its calibration"
        )
    k = resize_intrinsic(frame.intrinsic, (1 / reduction, 1 / reduction))
    return resize_image(image, k, (width, height), crop)


def read_images(frames: Sequence[CameraFrame]) -> list[np.ndarray]:
    """Each frame's image (:func:`read_image`), checked against the frame's size."""
    images = []
    for frame in frames:
        image = read_image(frame.path)
        if (image.shape[1], image.shape[0]) != frame.size:
            raise DatasetError(
                f"camera {frame.name}: image {frame.path} is {image.shape[1]}x{image.shape[0]} pixels, its "
                f"calibration is for {frame.size[0]}x{frame.size[1]}"
            )
        images.append(image)
    return images
