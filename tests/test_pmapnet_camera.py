"""pmapnet's camera branch (``--bev camera``, ``camera+lidar``): the ground projection lands on the model's
grid, P-MapNet's parameter count, gradients to the image trunk, trunk weights from a file, the camera
items of the data loader and the bench figures. No camera images exist here: inputs are synthetic."""

from __future__ import annotations

import functools
import json
import math
import pickle
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import BOSTON_MAP, FIXTURES, run_pmapnet
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pmapnet.bench import synthetic_cameras
from pmapnet.config import ModelConfig, RunConfig, load_config
from pmapnet.config.model import NUSCENES_CAMERAS
from pmapnet.data import MapDataset, collate_batch
from pmapnet.data.cameras import camera_tensors
from pmapnet.errors import ConfigError, DataError
from pmapnet.models.bev import CombinedBEV, make_bev_source
from pmapnet.models.bev.camera import IMAGENET_MEAN, IMAGENET_STD, CamEncode, CameraBEV
from sdprior.grid import EgoGrid

pytestmark = pytest.mark.usefixtures("one_thread")

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

#: 24 x 12 m @ 0.3 m: 40 x 80 cells; the view MLP's top-down maps are 8 x 16 cells of 1 m
GRID = EgoGrid.make((24.0, 12.0), 0.3)
TINY_GRID = EgoGrid.make((12.0, 6.0), 0.6)  # 10 x 20
TWO = ("left", "right")
#: camera axes (x right, y down, z forward) in a forward-looking ego frame (x forward, y left, z up)
BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _level_camera(yaw_deg: float, x: float, y: float, height: float) -> np.ndarray:
    """camera -> ego (4, 4) of a level camera looking along ``yaw_deg`` (CCW from ego x) at (x, y, height)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    pose = np.eye(4)
    pose[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ BASE
    pose[:3, 3] = (x, y, height)
    return pose


@functools.cache
def _identity_source() -> CameraBEV:
    """The reference source on GRID with 128 x 256 images: the image feature maps (8 x 16) are as large
    as the top-down maps, so the view MLPs can be made the identity."""
    torch.manual_seed(0)
    source = CameraBEV(2, GRID, "reference", TWO, (128, 256))
    with torch.no_grad():
        for mlp in source.view_fusion.hw_mat:
            for layer in (mlp[0], mlp[2]):
                layer.weight.copy_(torch.eye(layer.weight.shape[0]))
                layer.bias.zero_()
    return source.eval()


# -- geometry ---------------------------------------------------------------------------------------------


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    camera=st.integers(0, 1),
    row=st.integers(1, 6),
    col=st.integers(1, 14),
    yaw=st.floats(-180, 180),
    tx=st.floats(-3, 3),
    ty=st.floats(-2, 2),
    height=st.floats(1.0, 2.0),
)
def test_a_point_feature_lands_in_the_bev_cell_its_camera_puts_it(camera, row, col, yaw, tx, ty, height):
    source = _identity_source()
    hb, wb = source.view_fusion.bv_size
    s = source.ipm.cell_m
    assert (hb, wb) == (8, 16) and s == pytest.approx(1.0)  # the reference's 1 m cells at X = 1.5 Wb m
    # where top-down cell (row, col) of that camera is: lateral x_c = s (row - Hb/2), depth z_c = s (col + Wb/8)
    poses = np.stack([_level_camera(yaw, tx, ty, height), _level_camera(yaw + 90, -tx, -ty, height)])
    point = poses[camera] @ np.array([s * (row - hb / 2), height, s * (col + wb / 8), 1.0])
    assert abs(point[2]) < 1e-9  # on the ground
    inside = abs(point[0]) < GRID.range_x / 2 - 1.5 and abs(point[1]) < GRID.range_y / 2 - 1.5
    features = torch.zeros(1, 2, 2, hb, wb)
    features[0, camera, 0, row, col] = 1.0  # channel 0 of one camera; channel 1 stays empty
    with torch.no_grad():
        bev = source.ipm(source.view_fusion(features), torch.from_numpy(poses[None]).float())[0]
    assert bev.shape == (2, *GRID.shape) and float(bev[1].abs().max()) == 0.0
    if not inside:  # the feature's 1 m footprint leaves the patch: only check nothing lands elsewhere
        return
    rows, cols = np.indices(GRID.shape)
    x = -GRID.range_x / 2 + (cols + 0.5) * GRID.resolution
    y = -GRID.range_y / 2 + (rows + 0.5) * GRID.resolution
    w = bev[0].numpy().astype(np.float64)
    # the bilinear footprint is symmetric about the point: its centroid is the point
    centroid = np.array([(w * x).sum(), (w * y).sum()]) / w.sum()
    assert np.hypot(*(centroid - point[:2])) < 0.1
    peak_row, peak_col = np.unravel_index(int(np.argmax(w)), w.shape)
    assert np.hypot(x[peak_row, peak_col] - point[0], y[peak_row, peak_col] - point[1]) <= 0.3
    # nothing beyond the 1 m bilinear footprint, widened by one step of the half-resolution lookup (0.62 m)
    spacing = GRID.resolution * (GRID.shape[1] - 1) / (source.ipm.coarse[1] - 1)
    reach = math.sqrt(2) * (s + spacing)
    assert float(np.sqrt((x - point[0]) ** 2 + (y - point[1]) ** 2)[w > 0].max()) <= reach


def test_nothing_lands_behind_a_camera_and_each_camera_uses_its_own_calibration():
    source = _identity_source()
    hb, wb = source.view_fusion.bv_size
    features = torch.ones(1, 2, 2, hb, wb)
    front, back = _level_camera(0, 0, 0, 1.5), _level_camera(180, 0, 0, 1.5)
    with torch.no_grad():
        both_front = source.ipm(source.view_fusion(features), torch.from_numpy(np.stack([front, front])[None]).float())
        split = source.ipm(source.view_fusion(features), torch.from_numpy(np.stack([front, back])[None]).float())
    half = GRID.shape[1] // 2
    reach = slice(8, 32)  # rows within 3.5 m of the axis: inside the top-down maps' +-4 m
    assert float(both_front[0, :, :, : half - 1].max()) == 0.0  # behind a forward camera: nothing
    assert float(both_front[0, :, reach, half + 5 :].min()) > 0.0  # ahead, inside its lateral reach
    assert float(both_front[0, :, :2].max()) == 0.0  # beyond its lateral reach (|y| > 5.4 m)
    # the second camera turned round lights the rear half, and only it changed
    assert float(split[0, :, reach, : half - 5].min()) > 0.0
    assert torch.equal(split[..., half:], both_front[..., half:])


def test_uint8_images_are_normalised_as_imagenet():
    source = CameraBEV(4, TINY_GRID, "fast", TWO, (64, 64))
    images = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    assert torch.allclose(source.normalise(images), (images.float() / 255 - mean) / std, atol=1e-6)
    floats = torch.randn(3, 3, 64, 64)
    assert torch.equal(source.normalise(floats), floats)  # already normalised


# -- structure, size, gradients -------------------------------------------------------------------------


def test_reference_has_p_mapnets_camera_branch_size():
    grid = EgoGrid.make((120.0, 60.0), 0.3)
    source = CameraBEV(64, grid)  # 6 nuScenes cameras, 128 x 352 images
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert source.view_fusion.bv_size == (40, 80) and source.view_fusion.fv_size == (8, 22)
    # 6 x (Linear(176, 3200) + Linear(3200, 3200)): P-MapNet's 10,809,600 per camera
    assert count(source.view_fusion) == 64_857_600 == 6 * 10_809_600
    # EfficientNet-B0 without its classifier head (P-MapNet builds 1,693,160 more, never run) + Up(432 -> 64)
    assert count(source.camencode.trunk) == 3_595_388 and count(source.camencode.up1) == 285_952
    assert count(source) == 68_738_940
    # the names and shapes of P-MapNet's own camera branch (its classes built at 120 x 60 m,
    # fixtures/pmapnet), but for EfficientNet's classifier head, which it never runs
    doc = json.loads((FIXTURES / "pmapnet" / "pmapnet_sd_cam_keys.json").read_text())
    head = ("camencode.trunk._conv_head.", "camencode.trunk._bn1.", "camencode.trunk._fc.")
    theirs = {k: tuple(shape) for k, shape, _ in doc["keys"] if k.startswith(("camencode.", "view_fusion."))}
    ours = {k: tuple(v.shape) for k, v in source.state_dict().items()}
    assert ours == {k: v for k, v in theirs.items() if not k.startswith(head)}
    assert len(theirs) - len(ours) == 8  # the head: its conv (1), batch norm (5 tensors), linear layer (2)
    fast = CameraBEV(64, grid, "fast")
    assert len(fast.view_fusion.hw_mat) == 1 and count(fast) < count(source) / 25


@pytest.mark.parametrize("variant", ["reference", "fast"])
def test_gradients_reach_the_image_trunk(variant):
    torch.manual_seed(0)
    source = CameraBEV(4, TINY_GRID, variant, TWO, (64, 64), view_downsample=2).train()
    batch = synthetic_cameras(2, TWO, (64, 64), seed=1)
    bev = source(batch)
    assert bev.shape == (2, 4, *TINY_GRID.shape) and torch.isfinite(bev).all()
    bev.square().mean().backward()
    for module in (source.camencode.trunk._conv_stem, source.camencode.up1.conv[0], source.view_fusion.hw_mat[0][0]):
        grad = module.weight.grad
        assert grad is not None and torch.isfinite(grad).all() and float(grad.abs().sum()) > 0


def test_camera_plus_lidar_is_p_mapnets_c_plus_l_layout():
    cfg = ModelConfig(bev_source="camera+lidar", bev_channels=192)
    assert cfg.bev_parts() == (("camera", 64), ("lidar", 128))
    small = ModelConfig(bev_source="camera+lidar", bev_channels=12, variant="fast",
                        camera={"cameras": TWO, "image_size": (64, 64), "channels": 4, "view_downsample": 2},
                        lidar={"width": 4, "channels": 8})  # fmt: skip
    source = make_bev_source(small, TINY_GRID)
    assert isinstance(source, CombinedBEV) and [p.channels for p in source.parts] == [4, 8]
    assert set(type(source).requires) == {"images", "intrinsics", "cam_to_ego", "points"}
    batch = synthetic_cameras(1, TWO, (64, 64))
    batch["points"] = torch.tensor([[[1.0, 0.5, -1.0, 10.0, 0.0], [2.0, -1.0, 0.2, 5.0, 0.05]]])
    batch["points_mask"] = torch.ones(1, 2)
    batch["index"] = torch.zeros(1, dtype=torch.int64)
    with torch.no_grad():
        assert source.eval()(batch).shape == (1, 12, *TINY_GRID.shape)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"bev_source": "camera+lidar", "bev_channels": 100}, r"model\.bev_channels \(100\) must equal model\.camera"),
        (
            {"camera": {"image_size": (100, 352)}},
            r"model\.camera\.image_size must be \[height, width\].*multiples of 32",
        ),
        ({"camera": {"cameras": ["CAM_FRONT", "CAM_FRONT"]}}, r"model\.camera\.cameras must be a list of distinct"),
        ({"camera": {"variant": "slow"}}, r"model\.camera\.variant: unknown value 'slow'"),
    ],
)
def test_bad_camera_settings_are_one_line_config_errors(changes, message):
    with pytest.raises(ConfigError, match=message) as info:
        ModelConfig(**{"bev_source": "camera", "bev_channels": 64, **changes})
    assert "\n" not in str(info.value)


def test_missing_or_misshapen_inputs_are_one_line_data_errors():
    source = CameraBEV(4, TINY_GRID, "fast", TWO, (64, 64))
    batch = synthetic_cameras(1, TWO, (64, 64))
    for key, bad, message in [
        ("images", None, r"needs batch\['images'\].*sdprior cache \.\.\. --cameras"),
        ("images", torch.zeros(1, 3, 3, 64, 64, dtype=torch.uint8), r"must be \(B, 2, 3, 64, 64\)"),
        ("cam_to_ego", torch.zeros(1, 2, 3, 4), r"batch\['cam_to_ego'\] must be \(1, 2, 4, 4\)"),
    ]:
        broken = dict(batch)
        if bad is None:
            del broken[key]
        else:
            broken[key] = bad
        with pytest.raises(DataError, match=message) as info:
            source(broken)
        assert "\n" not in str(info.value)


# -- pretrained weights -----------------------------------------------------------------------------------


def test_trunk_weights_load_from_a_file_and_bad_files_are_one_line_errors(tmp_path):
    torch.manual_seed(1)
    donor = CamEncode(8)
    state = {f"camencode.trunk.{k}": v for k, v in donor.trunk.state_dict().items()}
    state["camencode.trunk._fc.weight"] = torch.zeros(1000, 1280)  # a classifier head is ignored
    good = tmp_path / "b0.pth"
    torch.save({"model": state}, good)
    torch.manual_seed(2)
    source = CameraBEV(8, TINY_GRID, "reference", TWO, (64, 64), weights=str(good))
    assert not torch.equal(source.camencode.trunk._conv_stem.weight, donor.trunk._conv_stem.weight)
    source.init_pretrained()
    for name, value in donor.trunk.state_dict().items():
        assert torch.equal(source.camencode.trunk.state_dict()[name], value), name

    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a torch file")
    fast = CameraBEV(8, TINY_GRID, "fast", TWO, (64, 64))
    cases = [
        (source, tmp_path / "missing.pth", r"EfficientNet weights file not found"),
        (source, garbage, r"is not a readable torch weights file"),
        (fast, good, r"the fast variant's half-width trunk cannot take EfficientNet-B0 weights"),
    ]
    for target, path, message in cases:
        target.weights = str(path)
        with pytest.raises(ConfigError, match=message) as info:
            target.init_pretrained()
        assert "\n" not in str(info.value) and info.value.key == "model.camera.weights"


def test_without_weights_the_trunk_starts_random_with_one_warning():
    source = CameraBEV(4, TINY_GRID, "fast", TWO, (64, 64))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        source.init_pretrained()
    assert len(caught) == 1 and "random weights" in str(caught[0].message)


# -- data -------------------------------------------------------------------------------------------------


def test_camera_items_are_ordered_resized_with_their_intrinsics_and_stack():
    rng = np.random.default_rng(0)
    names = ["right", "left"]  # not in the model's order
    images = [rng.integers(0, 256, (90, 160, 3), dtype=np.uint8) for _ in names]
    k_right = np.array([[100.0, 0.0, 79.5], [0.0, 100.0, 44.5], [0.0, 0.0, 1.0]])
    k_left = np.array([[200.0, 0.0, 70.0], [0.0, 200.0, 40.0], [0.0, 0.0, 1.0]])
    poses = [_level_camera(-30, 1, -0.5, 1.5), _level_camera(30, 1, 0.5, 1.5)]
    item = camera_tensors(names, images, [k_right, k_left], poses, TWO, (64, 96))
    assert item["images"].shape == (2, 3, 64, 96) and item["images"].dtype == torch.uint8
    assert torch.equal(item["cam_to_ego"][0], torch.from_numpy(poses[1]).float())  # "left" first
    # 160 x 90 -> 96 x 64: focal lengths scale, pixel centres stay aligned (u' = sx (u + 0.5) - 0.5)
    sx, sy = 96 / 160, 64 / 90
    kl = item["intrinsics"][0].double()
    assert float(kl[0, 0]) == pytest.approx(200 * sx) and float(kl[1, 1]) == pytest.approx(200 * sy)
    assert float(kl[0, 2]) == pytest.approx((70 + 0.5) * sx - 0.5, abs=1e-4)
    assert float(kl[1, 2]) == pytest.approx((40 + 0.5) * sy - 0.5, abs=1e-4)
    assert float(item["intrinsics"][1, 0, 2]) == pytest.approx(79.5 * sx + 0.5 * sx - 0.5, abs=1e-4)
    # the image content: the mean colour survives the area resize
    assert float(item["images"][1].float().mean()) == pytest.approx(float(images[0].mean()), abs=1.0)
    batch = collate_batch([{**item, "index": torch.tensor(0)}, {**item, "index": torch.tensor(1)}])
    assert batch["images"].shape == (2, 2, 3, 64, 96) and batch["cam_to_ego"].shape == (2, 2, 4, 4)


def test_cameras_of_different_sizes_become_one_stack():
    # Argoverse 2: the portrait ring_front_center (1550 x 2048) beside landscape cameras (2048 x 1550)
    portrait, landscape = np.full((64, 48, 3), 10, np.uint8), np.full((48, 64, 3), 200, np.uint8)
    k_p = np.array([[50.0, 0.0, 23.5], [0.0, 50.0, 31.5], [0.0, 0.0, 1.0]])
    k_l = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
    item = camera_tensors(TWO, [portrait, landscape], [k_p, k_l], [np.eye(4), np.eye(4)], TWO, (32, 64))
    assert item["images"].shape == (2, 3, 32, 64)
    assert int(item["images"][0].max()) == 10 and int(item["images"][1].min()) == 200
    # the portrait image is squeezed (aspect not kept, as the reference): its focal lengths scale unequally
    assert float(item["intrinsics"][0, 0, 0]) == pytest.approx(50 * 64 / 48)
    assert float(item["intrinsics"][0, 1, 1]) == pytest.approx(50 * 32 / 64)


def test_a_camera_the_model_expects_but_the_sample_lacks_is_one_line():
    image = np.zeros((32, 32, 3), dtype=np.uint8)
    with pytest.raises(DataError, match=r"sample 7: no image of camera right .*the cache has left") as info:
        camera_tensors(["left"], [image], [np.eye(3)], [np.eye(4)], TWO, (32, 32), what="sample 7")
    assert "\n" not in str(info.value)


# -- bench ------------------------------------------------------------------------------------------------


def test_bench_reports_the_camera_source_alone(tmp_path, capsys):
    config = tmp_path / "bench.toml"
    config.write_text('[model.camera]\ncameras = ["left", "right"]\nimage_size = [64, 64]\nview_downsample = 2\n')
    code, out, err = run_pmapnet(capsys, "bench", "--config", config, "--bev", "camera", "--range", "12x6",
                                 "--res", "0.6", "--bev-channels", "4", "--variant", "fast", "--fusion", "none",
                                 "--repeats", "1", "--threads", "1", "--json")  # fmt: skip
    assert code == 0, err
    result = json.loads(out)
    assert result["bev_source"] == "camera" and result["cameras"] == 2 and result["image_size"] == [64, 64]
    assert result["bev_ms_per_forward"] > 0
    cfg = RunConfig.from_dict({"model": {"camera": {"cameras": list(TWO), "image_size": [64, 64]}}})
    expected = CameraBEV(4, TINY_GRID, "fast", cfg.model.camera.cameras, (64, 64), view_downsample=2)
    assert result["bev_params"] == sum(p.numel() for p in expected.parameters())


# -- end to end on the rendered nuScenes-format camera dataroot --------------------------------------------

#: the rendered six-camera dataroot (fixtures/nuscenes_cameras, sdprior's ray-cast fixture)
NUSC_CAMERAS = FIXTURES / "nuscenes_cameras"
#: the run settings of the end-to-end tests: configs/camera-cpu.toml on a 24 x 12 m @ 0.6 m grid, 32 x 64 images
E2E = ("--config", CONFIGS / "camera-cpu.toml", "--max-steps", "2", "--batch-size", "1", "--threads", "1",
       "--set", "train.val_batch_size=1", "--set", "data.range_m=[24.0, 12.0]", "--set", "data.resolution=0.6",
       "--set", "model.camera.image_size=[32, 64]", "--quiet")  # fmt: skip


@pytest.fixture(scope="module")
def camera_cache(tmp_path_factory, boston_store) -> Path:
    """A 2-sample cache with cameras AND LiDAR of the rendered camera dataroot (``sdprior cache --cameras
    --lidar --hdmap``). The camera fixture has LIDAR_TOP key-frame rows but no sweep files: a copy of it
    gets seeded synthetic clouds (2,000 points over the patch, ground to 2 m up) under those names."""
    from cli.sdprior import main

    base = tmp_path_factory.mktemp("camera-cache")
    root = base / "dataroot"
    shutil.copytree(NUSC_CAMERAS, root)
    rng = np.random.default_rng(0)
    for row in json.loads((root / "v1.0-cameras-fixture" / "sample_data.json").read_text()):
        if "LIDAR_TOP" in row["filename"]:
            n = 2000
            cloud = np.stack([rng.uniform(-15, 15, n), rng.uniform(-8, 8, n), rng.uniform(-1.8, 0.2, n),
                              rng.uniform(0, 255, n), rng.uniform(0, 255, n)], axis=1)  # fmt: skip
            path = root / row["filename"]
            path.parent.mkdir(parents=True, exist_ok=True)
            cloud.astype(np.float32).tofile(path)  # nuScenes .pcd.bin: float32 x, y, z, intensity, ring
    out = base / "cache"
    argv = ["cache", "--sdmap", boston_store, "--dataroot", root, "--hdmap", BOSTON_MAP, "--cameras", "--lidar",
            "--instances", "--range", "24x12", "--res", "0.6", "--out", out]  # fmt: skip
    assert main([str(a) for a in argv]) == 0
    return out


def test_dataset_gives_the_cameras_of_the_cache(camera_cache):
    ds = MapDataset(camera_cache, cameras=NUSCENES_CAMERAS, image_size=(32, 64))
    item = ds[1]
    assert item["images"].shape == (6, 3, 32, 64) and item["images"].dtype == torch.uint8
    frames = ds.cache.camera_frames(1)
    by_name = {f.name: f for f in frames}
    for slot, name in enumerate(NUSCENES_CAMERAS):  # P-MapNet's order, whatever the cache's
        expected = torch.from_numpy(by_name[name].sample_ego_from_camera).float()
        assert torch.equal(item["cam_to_ego"][slot], expected), name
        assert float(item["intrinsics"][slot, 0, 0]) == pytest.approx(by_name[name].intrinsic[0, 0] * 64 / 640)
    assert "images" not in MapDataset(camera_cache)[0]  # read only when asked for
    assert pickle.loads(pickle.dumps(ds))[1]["images"].equal(item["images"])  # as a DataLoader worker reads it
    with pytest.raises(DataError, match=r"has no camera CAM_TOP \(model.camera.cameras\); it records CAM_") as info:
        MapDataset(camera_cache, cameras=("CAM_FRONT", "CAM_TOP"), image_size=(32, 64))  # before any worker starts
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("source", ["camera", "camera+lidar"])
def test_two_training_steps_on_the_rendered_cameras(source, camera_cache, tmp_path, capsys):
    run = tmp_path / "run"
    extra = ("--set", "model.bev_channels=24") if source == "camera+lidar" else ()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random trunk weights
        code, _, err = run_pmapnet(capsys, "train", "--train-cache", camera_cache, "--val-cache", camera_cache,
                                   "--bev", source, *E2E, *extra, "--out", run)  # fmt: skip
    assert code == 0, err
    assert (run / "checkpoint.pt").is_file()
    assert load_config(run / "config.toml").model.bev_source == source
    if source == "camera":  # evaluation reads the images too
        code, out, err = run_pmapnet(capsys, "eval", "--run", run, "--cache", camera_cache, "--no-ap",
                                     "--fps-runs", "1", "--json")  # fmt: skip
        assert code == 0, err
        assert 0.0 <= json.loads(out)["miou"] <= 1.0


def test_a_camera_run_refuses_a_cache_without_cameras(caches, tmp_path, capsys):
    code, _, err = run_pmapnet(capsys, "train", "--train-cache", caches.val, "--val-cache", caches.val, "--bev",
                               "camera", "--max-steps", "1", "--out", tmp_path / "r", "--quiet")  # fmt: skip
    assert code == 2 and "has no camera images" in err and "--cameras" in err and "\n" not in err.strip()
    assert not (tmp_path / "r").exists()
