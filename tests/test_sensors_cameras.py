"""Camera readers and the ground-plane projection, against the RENDERED fixtures' known ground texture.

fixtures/nuscenes_cameras (six cameras, each with its own ego pose) and fixtures/av2_cameras (seven ring
cameras) are ray-cast images of the texture of fixtures/nuscenes_cameras/ground_texture.py: wherever a
camera sees the ground, the projection must give back that texture.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import FIXTURES
from hypothesis import given
from hypothesis import strategies as st

from sdprior.errors import ConfigError, DatasetError, InputFileError
from sdprior.grid import EgoGrid
from sdprior.sensors.cameras import (
    AV2CameraRig,
    av2_cameras,
    camera_names,
    nuscenes_camera_frames,
    nuscenes_cameras,
    nuscenes_tables,
)
from sdprior.sensors.ground_projection import ground_pixel_maps, ipm, project_to_image
from sdprior.sensors.images import read_image, read_images, read_resized, resize_image, resize_intrinsic
from sdprior.sensors.lidar import av2_city_from_ego

NUSC = FIXTURES / "nuscenes_cameras"
AV2_LOG = FIXTURES / "av2_cameras" / "val" / "sdprior-rendered-av2-0001"
AV2_SWEEP_NS = 315970000000000000
AV2_GROUND_Z = 10.0
GRID = EgoGrid(40.0, 20.0, 0.2)


def _module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


texture = _module(NUSC / "ground_texture.py", "ground_texture_fixture")


@pytest.fixture(scope="module")
def tables():
    return nuscenes_tables(NUSC, None)


@pytest.fixture(scope="module")
def samples(tables):
    """[(sample token, frames, images)] of the nuScenes fixture."""
    out = []
    for token in tables.sample_tokens():
        frames = nuscenes_camera_frames(tables, token)
        out.append((token, frames, read_images(frames)))
    return out


def expected(global_from_sample_ego: np.ndarray, grid: EgoGrid, ground_z: float = 0.0):
    """(texture (H, W, 3) uint8 at every cell centre, edge distance (H, W) m, range (H, W) m)."""
    gx, gy = np.meshgrid(grid.column_x(), grid.row_y())
    ego = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size), np.ones(gx.size)], axis=1)
    world = ego @ global_from_sample_ego.T
    assert np.allclose(world[:, 2], ground_z, atol=1e-9)  # the sample's ego z = 0 plane is the textured plane
    rgb = texture.ground_rgb(world[:, 0], world[:, 1]).reshape(*grid.shape, 3)
    return rgb, texture.edge_distance(world[:, 0], world[:, 1]).reshape(grid.shape), np.hypot(gx, gy)


def stable_cells(seen, edge, rho, focal_px: float, height_m: float = 1.4):
    """Seen cells whose texture is constant over a few pixel footprints (a pixel covers about
    rho^2 / (f h) metres of ground at range rho): there bilinear interpolation must give it exactly."""
    return seen & (edge > 0.15 + 1.5 * rho**2 / (focal_px * height_m))


def errors(bev, want):
    return np.abs(bev.transpose(1, 2, 0).astype(int) - want.astype(int)).max(axis=-1)


def test_nuscenes_ipm_gives_back_the_ground_texture(tables, samples):
    for token, frames, images in samples:
        maps = ground_pixel_maps(frames, GRID)
        bev = ipm(frames, images, GRID, maps)
        assert bev.shape == (3, *GRID.shape) and bev.dtype == np.uint8
        seen = np.any([s for _, s in maps], axis=0)
        assert seen.mean() > 0.8  # six cameras see nearly all of the patch; the car body hides the rest
        assert not bev[:, ~seen].any()  # 0 where no camera sees
        want, edge, rho = expected(tables.key_frame(token, "LIDAR_TOP").global_from_ego, GRID)
        stable = stable_cells(seen, edge, rho, 500.0)
        assert stable.sum() > 2000
        err = errors(bev, want)
        assert err[stable].max() <= 2, np.argwhere(stable & (err > 2))[:5]
        assert np.median(err[seen]) <= 2  # and most of every seen cell, edges included


def test_av2_ipm_gives_back_the_ground_texture():
    frames = av2_cameras(AV2_LOG, AV2_SWEEP_NS)
    assert [f.name for f in frames][:3] == ["ring_front_center", "ring_front_left", "ring_front_right"]
    assert len(frames) == 7
    maps = ground_pixel_maps(frames, GRID)
    bev = ipm(frames, read_images(frames), GRID, maps)
    seen = np.any([s for _, s in maps], axis=0)
    stamps, city_from_ego = av2_city_from_ego(AV2_LOG)
    pose = city_from_ego[int(np.searchsorted(stamps, AV2_SWEEP_NS))]
    want, edge, rho = expected(pose, GRID, AV2_GROUND_Z)
    stable = stable_cells(seen, edge, rho, 330.0)
    assert stable.sum() > 2000
    assert errors(bev, want)[stable].max() <= 2


def test_av2_reader_takes_the_nearest_image_and_its_own_pose():
    frames = {f.name: f for f in av2_cameras(AV2_LOG, AV2_SWEEP_NS, "ring_front_center,ring_side_left")}
    front = frames["ring_front_center"]
    assert front.timestamp_ns == AV2_SWEEP_NS + 12_000_000  # not the image 38 ms before
    assert front.file == f"sensors/cameras/ring_front_center/{AV2_SWEEP_NS + 12_000_000}.png"
    assert frames["ring_side_left"].dt == pytest.approx(-0.024)
    # the ego moved 12 m/s x 24 ms between the sweep and ring_side_left
    assert np.linalg.norm(frames["ring_side_left"].sample_ego_from_camera_ego[:3, 3]) == pytest.approx(0.288, abs=0.01)
    assert front.size == (310, 410) and front.intrinsic[0, 0] == pytest.approx(354.6)


def test_one_camera_lights_only_its_own_wedge(samples):
    _, frames, images = samples[0]
    all_seen = np.zeros(GRID.shape, dtype=bool)
    gx, gy = np.meshgrid(GRID.column_x(), GRID.row_y())
    for frame, image in zip(frames, images):
        bev = ipm([frame], [image], GRID)
        lit = bev.any(axis=0)
        all_seen |= lit
        # the wedge from the camera's pose alone: bearing from its centre within half its horizontal field of view
        pose = frame.sample_ego_from_camera
        heading = pose[:2, 2] / np.linalg.norm(pose[:2, 2])
        dx, dy = gx - pose[0, 3], gy - pose[1, 3]
        bearing = np.degrees(np.abs(np.arctan2(heading[0] * dy - heading[1] * dx, heading[0] * dx + heading[1] * dy)))
        half_fov = np.degrees(np.arctan2(frame.width / 2, frame.intrinsic[0, 0]))
        assert lit.sum() > 500, frame.name
        assert (bearing[lit] <= half_fov + 2.0).all(), frame.name  # nothing outside its wedge
        inside = (bearing < half_fov - 3.0) & (np.hypot(dx, dy) > 8.0)
        assert lit[inside].mean() > 0.99, frame.name  # and its wedge (beyond the near blind zone) is lit
    full = ipm(frames, images, GRID).any(axis=0)
    assert np.array_equal(all_seen, full)


def test_each_camera_uses_its_own_ego_pose(tables, samples):
    token, frames, images = samples[0]
    moved = [np.linalg.norm(f.sample_ego_from_camera_ego[:3, 3]) for f in frames]
    assert max(moved) > 2.0  # the cameras fire up to 0.15 s from the sample at 15 m/s
    assert len({round(f.dt, 3) for f in frames}) == 6
    want, edge, rho = expected(tables.key_frame(token, "LIDAR_TOP").global_from_ego, GRID)
    # ignoring the ego motion (HDMapNet's calibration-only geometry) puts the texture metres off
    still = [dataclasses.replace(f, sample_ego_from_camera_ego=np.eye(4)) for f in frames]
    maps = ground_pixel_maps(still, GRID)
    seen = np.any([s for _, s in maps], axis=0)
    stable = stable_cells(seen, edge, rho, 500.0)
    wrong = errors(ipm(still, images, GRID, maps), want)[stable]
    assert (wrong > 20).mean() > 0.3
    right = errors(ipm(frames, images, GRID), want)
    good = stable_cells(np.any([s for _, s in ground_pixel_maps(frames, GRID)], axis=0), edge, rho, 500.0)
    assert right[good].max() <= 2


def test_read_image_is_rgb_and_the_tables_calibration_renders_it(tables, samples):
    token, frames, _ = samples[0]
    frame = frames[1]
    assert frame.name == "CAM_FRONT"
    rendered = texture.render(
        frame.intrinsic, tables.key_frame(token, "CAM_FRONT").global_from_ego @ frame.ego_from_camera, frame.size
    )
    assert np.array_equal(read_image(frame.path), rendered)


def test_resize_adjusts_the_intrinsic(samples):
    _, frames, images = samples[0]
    frame, image = frames[1], images[1]
    small, k = resize_image(image, frame.intrinsic, (352, 128))  # HDMapNet's size (aspect not kept)
    assert small.shape == (128, 352, 3)
    sx, sy = 352 / 640, 128 / 360
    assert k[0, 0] == pytest.approx(frame.intrinsic[0, 0] * sx) and k[1, 1] == pytest.approx(frame.intrinsic[1, 1] * sy)
    # the resized image with its intrinsic projects the ground as the original does
    resized = dataclasses.replace(frame, intrinsic=k, size=(352, 128))
    grid = EgoGrid(20.0, 10.0, 0.25)
    ((full_map, full_seen),) = ground_pixel_maps([frame], grid)
    ((small_map, small_seen),) = ground_pixel_maps([resized], grid)
    both = full_seen & small_seen
    assert both.sum() > 200
    assert np.allclose(small_map[both], (full_map[both] + 0.5) * [sx, sy] - 0.5, atol=1e-3)
    # a crop moves the principal point
    cropped, kc = resize_image(image, frame.intrinsic, (352, 198), crop=(0, 70, 352, 198))
    assert cropped.shape == (128, 352, 3) and kc[1, 2] == pytest.approx(
        resize_intrinsic(frame.intrinsic, (0.55, 0.55))[1, 2] - 70
    )
    with pytest.raises(ConfigError, match="crop"):
        resize_image(image, frame.intrinsic, (352, 128), crop=(0, 0, 400, 128))


def test_read_resized_decodes_reduced_with_the_matching_intrinsic(tmp_path, tables, samples):
    """A 1600x900 JPEG (the front view rendered at nuScenes' size) read at HDMapNet's 352x128 through a
    1/4 reduced decode: its intrinsic must still put the ground texture where the pixels show it."""
    token, frames, _ = samples[0]
    small = frames[1]
    k_full = resize_intrinsic(small.intrinsic, (2.5, 2.5))
    view = texture.render(
        k_full, tables.key_frame(token, "CAM_FRONT").global_from_ego @ small.ego_from_camera, (1600, 900)
    )
    path = tmp_path / "front.jpg"
    assert cv2.imwrite(str(path), view[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    full = dataclasses.replace(small, path=path, intrinsic=k_full, size=(1600, 900))
    image, k = read_resized(full, (352, 128))
    assert image.shape == (128, 352, 3)
    resized = dataclasses.replace(full, intrinsic=k, size=(352, 128))
    grid = EgoGrid(30.0, 10.0, 0.25)
    ((maps, seen),) = ground_pixel_maps([resized], grid)
    bev = ipm([resized], [image], grid, [(maps, seen)])
    want, edge, rho = expected(tables.key_frame(token, "LIDAR_TOP").global_from_ego, grid)
    stable = stable_cells(seen, edge, rho, k[0, 0] * 2) & (rho < 12)  # 352x128 squeezes the rows more
    assert stable.sum() > 100
    assert np.percentile(errors(bev, want)[stable], 95) <= 4  # JPEG's and the resize's blur
    with pytest.raises(ConfigError, match="reduction"):
        read_image(path, 3)


@given(
    sx=st.floats(0.1, 3.0), sy=st.floats(0.1, 3.0), u=st.floats(0, 1599), v=st.floats(0, 899),
    left=st.integers(0, 50), top=st.integers(0, 50),
)  # fmt: skip
def test_resize_intrinsic_maps_pixel_centres(sx, sy, u, v, left, top):
    k = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    ray = np.linalg.inv(k) @ [u, v, 1.0]  # the camera ray through pixel (u, v)
    projected = resize_intrinsic(k, (sx, sy), (left, top)) @ ray
    assert projected[:2] / projected[2] == pytest.approx([sx * (u + 0.5) - 0.5 - left, sy * (v + 0.5) - 0.5 - top])


@given(x=st.floats(-30, 30), y=st.floats(-15, 15), which=st.integers(0, 5))
def test_a_seen_ground_point_casts_back_onto_itself(samples, x, y, which):
    frame = samples[0][1][which]
    uv, seen = project_to_image(frame, np.array([[x, y, 0.0]]))
    if not seen[0]:
        return
    # the pixel's ray from the camera, in the sample's ego frame, meets z = 0 at the point again
    pose = frame.sample_ego_from_camera
    ray = pose[:3, :3] @ np.linalg.inv(frame.intrinsic) @ [uv[0, 0], uv[0, 1], 1.0]
    t = -pose[2, 3] / ray[2]
    assert pose[:2, 3] + t * ray[:2] == pytest.approx([x, y], abs=1e-6)


def test_camera_names():
    known = ("A", "B", "C")
    assert camera_names(None, known, known[:2]) == ("A", "B")
    assert camera_names("all", known, known) == known
    assert camera_names(" C, A ", known, known) == ("C", "A")
    with pytest.raises(ConfigError, match="unknown camera 'D'"):
        camera_names("A,D", known, known)
    with pytest.raises(ConfigError, match="twice"):
        camera_names(["A", "A"], known, known)
    with pytest.raises(ConfigError, match="at least one"):
        camera_names(" , ", known, known)
    with pytest.raises(ConfigError, match="did you mean CAM_FRONT"):
        nuscenes_cameras(NUSC, None, "x", "CAM_FRUNT")


def test_read_image_errors(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        read_image(tmp_path / "absent.jpg")
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0 not really a JPEG")
    with pytest.raises(InputFileError, match="not a readable image"):
        read_image(bad)
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(InputFileError, match="not a readable image"):
        read_image(tmp_path / "empty.jpg")


def _edit_table(root: Path, name: str, edit) -> None:
    path = next(root.glob("v1.0-*")) / f"{name}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))


def test_nuscenes_bad_calibration_and_sizes(tmp_path, tables):
    root = tmp_path / "nusc"
    shutil.copytree(NUSC, root)
    token = tables.sample_tokens()[0]

    def no_intrinsic(rows):
        next(r for r in rows if r["camera_intrinsic"] and r["translation"][1] == 0.0)["camera_intrinsic"] = []

    _edit_table(root, "calibrated_sensor", no_intrinsic)  # CAM_BACK (y = 0)
    with pytest.raises(DatasetError, match="camera_intrinsic"):
        nuscenes_cameras(root, None, token)
    # a sample_data image size that is not the image's
    root2 = tmp_path / "nusc2"
    shutil.copytree(NUSC, root2)

    def wrong_size(rows):
        for r in rows:
            if "CAM_FRONT__" in r["filename"]:
                r["width"], r["height"] = 1600, 900

    _edit_table(root2, "sample_data", wrong_size)
    frames = nuscenes_cameras(root2, None, token, "CAM_FRONT")
    with pytest.raises(DatasetError, match="640x360 pixels, its calibration is for 1600x900"):
        read_images(frames)
    with pytest.raises(DatasetError, match="unknown sample token"):
        nuscenes_cameras(NUSC, None, "0" * 32)


def test_av2_bad_inputs(tmp_path):
    import pyarrow.feather as feather

    log = tmp_path / AV2_LOG.name
    shutil.copytree(AV2_LOG, log)
    with pytest.raises(DatasetError, match="more than 50 ms"):
        av2_cameras(log, AV2_SWEEP_NS + 100_000_000)  # a pose there, but no image near it
    with pytest.raises(DatasetError, match="no ego pose at the sample's timestamp"):
        av2_cameras(log, AV2_SWEEP_NS + 1)
    table = feather.read_table(log / "calibration" / "intrinsics.feather")
    keep = [n != "ring_side_left" for n in table.column("sensor_name").to_pylist()]
    feather.write_feather(table.filter(keep), log / "calibration" / "intrinsics.feather")
    with pytest.raises(DatasetError, match="ring_side_left has no calibration"):
        av2_cameras(log, AV2_SWEEP_NS)
    assert len(av2_cameras(log, AV2_SWEEP_NS, "ring_front_center")) == 1
    shutil.rmtree(log / "sensors" / "cameras" / "ring_rear_left")
    with pytest.raises(DatasetError, match="no ring_rear_left image"):
        AV2CameraRig(log).frames(AV2_SWEEP_NS, "ring_rear_left")
    (log / "calibration" / "intrinsics.feather").write_bytes(b"not feather")
    with pytest.raises(InputFileError, match="not a readable feather"):
        av2_cameras(log, AV2_SWEEP_NS)
    with pytest.raises(ConfigError, match="unknown camera"):
        av2_cameras(AV2_LOG, AV2_SWEEP_NS, "CAM_FRONT")


def test_ipm_checks_its_inputs(samples):
    _, frames, images = samples[0]
    with pytest.raises(ConfigError, match="one image per camera"):
        ipm(frames, images[:2], GRID)
    with pytest.raises(DatasetError, match="its calibration is for 640x360"):
        ipm(frames[:1], [cv2.resize(images[0], (320, 180))], GRID)
    with pytest.raises(ConfigError, match="uint8 RGB"):
        ipm(frames[:1], [images[0].astype(np.float32)], GRID)
