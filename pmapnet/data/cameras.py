"""Camera images for the model: one sample's images resized as the reference, with their calibrations.

A sample's cameras come from :meth:`sdprior.cache.CacheDataset.read_cameras` (``sdprior cache
--cameras``): per camera its name, the decoded image (H, W, 3) uint8 RGB, its intrinsic K (3x3, pixels
of that image) and ``sample_ego_from_camera`` (4x4: camera frame x right, y down, z forward → the
sample's ego frame x forward, y left, z up, metres; each camera through its own ego pose).

:func:`camera_tensors` orders them as ``model.camera.cameras`` (the model has one view MLP per slot,
so the order matters; a camera the model expects but the sample lacks is a one-line DataError), resizes
each image to ``model.camera.image_size`` (P-MapNet: 128 x 352 from nuScenes' 900 x 1600, the aspect ratio
not kept, as the reference) with :func:`sdprior.sensors.images.resize_image` (``cv2.INTER_AREA`` when
shrinking) and adjusts K to the resized pixels; :class:`~pmapnet.data.MapDataset` has the cache resize them
while decoding (``read_cameras(i, size=...)``: a reduced JPEG decode, ~5x faster), so this step then only
orders them. The item keys:

- ``"images"`` (N, 3, h, w) uint8 RGB — uint8, not normalised floats, so a DataLoader worker hands a
  quarter of the bytes to the main process; the camera source normalises them (ImageNet mean/std);
- ``"intrinsics"`` (N, 3, 3) float32, of the resized images;
- ``"cam_to_ego"`` (N, 4, 4) float32, camera → the sample's ego frame.

These stack with torch's default collation to (B, N, ...) (:func:`pmapnet.data.collate_batch`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..errors import DataError

#: the batch keys of the cameras
CAMERA_KEYS = ("images", "intrinsics", "cam_to_ego")


def camera_tensors(
    names: Sequence[str],
    images: Sequence[np.ndarray],
    intrinsics: np.ndarray | Sequence[np.ndarray],
    cam_to_ego: np.ndarray | Sequence[np.ndarray],
    cameras: Sequence[str],
    image_size: tuple[int, int],
    what: str = "sample",
) -> dict[str, torch.Tensor]:
    """The item tensors (see the module docstring) of one sample's cameras ``names`` with their decoded
    ``images``, ``intrinsics`` (N, 3, 3) and ``cam_to_ego`` (N, 4, 4), in the order of ``cameras``, the
    images resized to ``image_size`` = (height, width) pixels. ``what`` names the sample in messages."""
    from sdprior.sensors.images import resize_image

    index = {str(n): i for i, n in enumerate(names)}
    missing = [c for c in cameras if c not in index]
    if missing:
        have = ", ".join(str(n) for n in names) or "none"
        raise DataError(
            f"{what}: no image of camera {missing[0]} (model.camera.cameras); the cache has {have}: rebuild it "
            "with 'sdprior cache ... --cameras' naming those cameras, or set model.camera.cameras"
        )
    if not (len(images) == len(names) == len(intrinsics) == len(cam_to_ego)):
        raise DataError(
            f"{what}: {len(names)} camera names, {len(images)} images, {len(intrinsics)} intrinsics and "
            f"{len(cam_to_ego)} transforms; they must match"
        )
    h, w = image_size
    out_images = np.empty((len(cameras), 3, h, w), dtype=np.uint8)
    out_k = np.empty((len(cameras), 3, 3), dtype=np.float32)
    out_t = np.empty((len(cameras), 4, 4), dtype=np.float32)
    for slot, name in enumerate(cameras):
        i = index[name]
        image = np.asarray(images[i])
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise DataError(
                f"{what}: camera {name}'s image must be (H, W, 3) uint8 RGB; got {image.shape} {image.dtype}"
            )
        k = np.asarray(intrinsics[i], dtype=np.float64)
        t = np.asarray(cam_to_ego[i], dtype=np.float64)
        if k.shape != (3, 3) or t.shape != (4, 4) or not (np.isfinite(k).all() and np.isfinite(t).all()):
            raise DataError(f"{what}: camera {name} needs a finite 3x3 intrinsic and 4x4 camera-to-ego transform")
        resized, k_resized = resize_image(image, k, (w, h))
        out_images[slot] = resized.transpose(2, 0, 1)
        out_k[slot] = k_resized
        out_t[slot] = t
    return {
        "images": torch.from_numpy(out_images),
        "intrinsics": torch.from_numpy(out_k),
        "cam_to_ego": torch.from_numpy(out_t),
    }
