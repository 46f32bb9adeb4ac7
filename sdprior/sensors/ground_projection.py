"""Inverse perspective mapping, torch-free: the sample's ground plane as its cameras see it.

:func:`ground_pixel_maps` gives, per camera, the image pixel of every cell centre of an ego grid at a
height (z = 0: the ground) and whether the camera sees it; :func:`ipm` resamples the images there
(``cv2.remap``) into one (3, H, W) uint8 RGB picture in the HDMapNet patch layout. Frames and pixel
convention: :mod:`sdprior.sensors.cameras`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ConfigError, DatasetError

if TYPE_CHECKING:
    from ..grid import EgoGrid
    from .cameras import CameraFrame

#: ground points closer than this to a camera's image plane (metres, along its optical axis) are not seen
MIN_DEPTH_M = 0.1


def project_to_image(frame: CameraFrame, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N, 2) float64 pixel (u, v), (N,) bool seen) of points (N, 3) in the sample's ego frame: seen =
    at least :data:`MIN_DEPTH_M` in front of the camera and inside its image ([0, w-1] x [0, h-1])."""
    cam = np.asarray(points, dtype=np.float64) @ frame.camera_from_sample_ego[:3, :3].T
    cam += frame.camera_from_sample_ego[:3, 3]
    depth = cam[:, 2]
    front = depth > MIN_DEPTH_M
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = cam @ frame.intrinsic.T
        uv = uvw[:, :2] / np.where(front, uvw[:, 2], 1.0)[:, None]
    width, height = frame.size
    seen = front & (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
    return uv, seen


def ground_pixel_maps(
    frames: Sequence[CameraFrame], grid: EgoGrid, height_m: float = 0.0
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per camera, ((H, W, 2) float32 pixel (u, v) of every cell centre of ``grid``, (H, W) bool seen).

    Each cell centre (x, y, ``height_m``) of the sample's ego frame (the grid's layout: row i is
    y = (i + 0.5) r - Y/2, column j is x = (j + 0.5) r - X/2) goes ego(sample) -> global -> ego(camera
    time) -> camera -> pixel (:attr:`CameraFrame.camera_from_sample_ego`, then K); it is seen when it is
    at least :data:`MIN_DEPTH_M` in front of the camera and inside its image ([0, w-1] x [0, h-1]), as
    :func:`project_to_image`. Unseen cells hold (-1, -1), which ``cv2.remap`` with a constant border
    reads as 0. The learned encoder's extrinsic projection uses the same geometry.

    The plane's projection is affine in (x, y) before the perspective division, so it is computed on
    the grid's axes by broadcasting (a few (H, W) operations per camera, float64) rather than as a
    point-cloud transform.
    """
    xs = grid.column_x().astype(np.float64)[None, :]
    ys = grid.row_y().astype(np.float64)[:, None]
    out = []
    for frame in frames:
        camera = frame.camera_from_sample_ego  # sample ego -> camera
        projection = frame.intrinsic @ camera[:3, :]  # (3, 4): homogeneous pixel of an ego point
        const = projection[:, 2] * float(height_m) + projection[:, 3]
        depth = camera[2, 0] * xs + camera[2, 1] * ys + (camera[2, 2] * float(height_m) + camera[2, 3])
        front = depth > MIN_DEPTH_M
        w = projection[2, 0] * xs + projection[2, 1] * ys + const[2]
        w = np.where(front, w, 1.0)
        u = (projection[0, 0] * xs + projection[0, 1] * ys + const[0]) / w
        v = (projection[1, 0] * xs + projection[1, 1] * ys + const[1]) / w
        width, height = frame.size
        seen = front & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
        pixel_map = np.empty((*grid.shape, 2), dtype=np.float32)
        pixel_map[..., 0] = np.where(seen, u, -1.0)
        pixel_map[..., 1] = np.where(seen, v, -1.0)
        out.append((pixel_map, seen))
    return out


def ipm(
    frames: Sequence[CameraFrame],
    images: Sequence[np.ndarray],
    grid: EgoGrid,
    maps: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> np.ndarray:
    """The images projected onto the ground plane z = 0 of the sample's ego frame: (3, H, W) uint8 RGB in
    the HDMapNet patch layout (:class:`~sdprior.grid.EgoGrid`), 0 where no camera sees.

    ``images[k]`` is ``frames[k]``'s (H_k, W_k, 3) uint8 RGB at its original size (:func:`read_image`).
    Each camera is sampled bilinearly at its :func:`ground_pixel_maps` (``maps``: precomputed ones for
    ``grid``); where cameras overlap, the cell is the mean of the cameras that see it.
    :class:`DatasetError` when an image's size is not its frame's.
    """
    import cv2

    if len(images) != len(frames):
        raise ConfigError(f"ipm needs one image per camera frame: {len(frames)} frames, {len(images)} images")
    if maps is None:
        maps = ground_pixel_maps(frames, grid)
    elif len(maps) != len(frames) or any(m.shape[:2] != grid.shape for m, _ in maps):
        raise ConfigError(f"ipm: maps must be {len(frames)} pixel maps of the grid's shape {grid.shape}")
    total = np.zeros((*grid.shape, 3), dtype=np.uint16)  # <= 257 cameras of 255 each
    count = np.zeros(grid.shape, dtype=np.uint16)
    for frame, image, (pixel_map, seen) in zip(frames, images, maps, strict=True):
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ConfigError(
                f"camera {frame.name}: the image must be (H, W, 3) uint8 RGB, not {image.dtype} {image.shape}"
            )
        if (image.shape[1], image.shape[0]) != frame.size:
            raise DatasetError(
                f"camera {frame.name}: image {frame.path} is {image.shape[1]}x{image.shape[0]} pixels, its "
                f"calibration is for {frame.size[0]}x{frame.size[1]}"
            )
        if not seen.any():
            continue
        # unseen cells map to (-1, -1): the constant border, 0, so the whole warp can be added
        warped = cv2.remap(image, pixel_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        np.add(total, warped, out=total, casting="unsafe")
        count += seen
    if count.max(initial=0) <= 1:  # no overlap: the sum is the image
        return np.ascontiguousarray(total.astype(np.uint8).transpose(2, 0, 1))
    mean = (total + count[..., None] // 2) // np.maximum(count, 1)[..., None]  # rounded integer mean
    return np.ascontiguousarray(mean.astype(np.uint8).transpose(2, 0, 1))
