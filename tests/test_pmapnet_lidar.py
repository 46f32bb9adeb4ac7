"""pmapnet's LiDAR branch: PointPillars (``--bev lidar``), combined sources (``lidar+observed``), the point
loader (crop, seeded cap, padded batches) and train / eval / predict on a cache built with ``--lidar``
from the real Argoverse 2 sweep."""

from __future__ import annotations

import json
import pickle
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import AV2_SD, FIXTURES, run_pmapnet

from pmapnet.config import TINY, ModelConfig, RunConfig, load_config
from pmapnet.data import MapDataset, collate_batch, pad_points
from pmapnet.data.points import cap_points, crop_to_grid
from pmapnet.errors import ConfigError, DataError
from pmapnet.models import build_model
from pmapnet.models.bev import CombinedBEV, bev_source_class, make_bev_source
from pmapnet.models.bev.pointpillars import PointPillarsBEV
from sdprior.grid import EgoGrid

pytestmark = pytest.mark.usefixtures("one_thread")

AV2_ROOT = FIXTURES / "av2_sensor"
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
GRID = EgoGrid.make((24.0, 12.0), 0.3)  # 40 x 80 px
SMALL = EgoGrid.make((6.0, 3.0), 0.5)  # 6 x 12 pillars


def _cloud(n: int, seed: int, grid: EgoGrid = SMALL, spill: float = 1.0) -> torch.Tensor:
    """(n, 5) points over ``grid`` (and ``spill`` m beyond it), z in -2..3, intensity, dt in 3 sweeps."""
    g = torch.Generator().manual_seed(seed)
    half_x, half_y = grid.range_x / 2 + spill, grid.range_y / 2 + spill
    x = (torch.rand(n, generator=g) * 2 - 1) * half_x
    y = (torch.rand(n, generator=g) * 2 - 1) * half_y
    z = torch.rand(n, generator=g) * 5 - 2
    intensity = torch.rand(n, generator=g) * 255
    dt = torch.tensor([0.0, 0.05, 0.1])[torch.randint(0, 3, (n,), generator=g)]
    return torch.stack([x, y, z, intensity, dt], dim=1)


def _encoder(variant: str = "reference", channels: int = 6, grid: EgoGrid = SMALL) -> PointPillarsBEV:
    torch.manual_seed(0)
    return PointPillarsBEV(channels, grid, variant=variant, width=4, z_range=(-1.5, 2.5))


# -- pillars ----------------------------------------------------------------------------------------------


def test_pillar_pooling_equals_a_per_pillar_loop_padding_excluded():
    enc = _encoder().eval()
    cloud = _cloud(300, 1)
    points = torch.cat([cloud, torch.full((20, 5), 7.0)])[None]  # 20 padded rows, inside the grid
    mask = torch.cat([torch.ones(300), torch.zeros(20)])[None]
    with torch.no_grad():
        pooled = enc.pool(points, mask)[0]
    res, h, w = SMALL.resolution, *SMALL.shape
    members: dict[tuple[int, int], list[int]] = defaultdict(list)
    for i, (x, y, z, _, _) in enumerate(cloud.tolist()):
        col, row = int(np.floor((x + 3.0) / res)), int(np.floor((y + 1.5) / res))
        if 0 <= col < w and 0 <= row < h and -1.5 <= z < 2.5:
            members[(row, col)].append(i)
    expected = torch.zeros(4, h, w)
    for (row, col), idx in members.items():
        pts = cloud[idx]
        centroid = pts[:, :3].mean(0)
        centre = torch.tensor([-3.0 + (col + 0.5) * res, -1.5 + (row + 0.5) * res, 0.5])
        feats = [torch.cat([p, torch.tensor([len(idx)]), p[:3] - centroid, centroid, p[:3] - centre]) for p in pts]
        with torch.no_grad():
            encoded = enc.pn(torch.stack(feats))  # (k, 4)
        expected[:, row, col] = encoded.mean(0)
    assert len(members) > 30  # most pillars hold points; the others must stay empty
    torch.testing.assert_close(pooled, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("variant", ["reference", "fast"])
def test_padding_changes_nothing_even_in_training(variant):
    clouds = [_cloud(200, 2), _cloud(120, 3)]
    a_points, a_mask = pad_points(clouds)
    b_points, b_mask = pad_points(clouds, pad_to=400)
    b_points[b_mask == 0] = torch.randn(int((b_mask == 0).sum()), 5) * 3  # garbage in the padding
    outs, stats = [], []
    for points, mask in ((a_points, a_mask), (b_points, b_mask)):
        enc = _encoder(variant).train()
        outs.append(enc({"points": points, "points_mask": mask}))
        stats.append(enc.pn.pointnet[1].running_mean.clone())
    torch.testing.assert_close(outs[0], outs[1])
    torch.testing.assert_close(stats[0], stats[1])  # the PointNet's batch norm never saw a padded point


def test_points_just_outside_the_grid_or_z_range_count_nowhere():
    enc = _encoder().eval()
    inside = torch.tensor([[0.1, 0.1, 0.0, 10.0, 0.0]])
    outside = torch.tensor([[-3.2, 0.1, 0.0, 1.0, 0.0], [0.1, -1.6, 0.0, 1.0, 0.0], [0.1, 0.1, 2.6, 1.0, 0.0],
                            [float("nan"), 0.0, 0.0, 1.0, 0.0]])  # fmt: skip
    with torch.no_grad():
        alone = enc.pool(inside[None])
        with_outside = enc.pool(torch.cat([inside, outside])[None])
    torch.testing.assert_close(alone, with_outside)
    _, valid = enc.pillars.assign(torch.cat([inside, outside])[None], None)
    assert valid.tolist() == [[True, False, False, False, False]]


@pytest.mark.parametrize("variant", ["reference", "fast"])
def test_gradients_reach_the_pointnet(variant):
    enc = _encoder(variant).train()
    points, mask = pad_points([_cloud(150, 4), _cloud(90, 5)])
    out = enc({"points": points, "points_mask": mask})
    assert out.shape == (2, 6, *SMALL.shape)
    out.square().mean().backward()
    grad = enc.pn.pointnet[0].weight.grad
    assert grad is not None and bool(torch.isfinite(grad).all()) and float(grad.abs().sum()) > 0


def test_reference_has_p_mapnets_4040000_parameters_and_fast_the_same_outputs():
    grid = EgoGrid.make((120.0, 60.0), 0.3)  # 200 x 400 pillars, as P-MapNet at 120 m (no forward at this size)
    reference = PointPillarsBEV(128, grid)
    assert sum(p.numel() for p in reference.parameters()) == 4_040_000
    fast = PointPillarsBEV(128, grid, variant="fast")
    assert sum(p.numel() for p in fast.parameters()) < 4_040_000
    assert set(reference.pn.state_dict()) == set(fast.pn.state_dict())
    odd = EgoGrid.make((5.0, 3.5), 0.5)  # 7 x 10: not a multiple of 4
    points, mask = pad_points([_cloud(80, 6, odd)])
    for variant in ("reference", "fast"):
        with torch.no_grad():
            out = _encoder(variant, 6, odd).eval()({"points": points, "points_mask": mask})
        assert out.shape == (1, 6, 7, 10) and bool(torch.isfinite(out).all())


def test_encoder_errors_are_one_line():
    enc = _encoder()
    with pytest.raises(DataError, match=r"needs batch\['points'\].*sdprior cache \.\.\. --lidar"):
        enc({"index": torch.arange(1)})
    with pytest.raises(DataError, match=r"must be \(B, N, 5\)"):
        enc({"points": torch.zeros(1, 10, 4)})
    with pytest.raises(DataError, match=r"points_mask'\] must be \(B, N\)"):
        enc({"points": torch.zeros(1, 10, 5), "points_mask": torch.ones(1, 9)})


# -- the loader's part: crop, cap, pad --------------------------------------------------------------------


def test_cap_is_a_seeded_uniform_subsample_across_sweeps():
    sweeps = [np.column_stack([np.full((3000, 4), k, np.float32), np.full(3000, 0.05 * k, np.float32)])
              for k in range(3)]  # fmt: skip
    cloud = np.concatenate(sweeps)  # current sweep first, as the readers store them
    kept = cap_points(cloud, 3000, seed=0, epoch=0, index=7)
    assert kept.shape == (3000, 5)
    counts = np.bincount(kept[:, 0].astype(int), minlength=3)
    assert all(abs(c - 1000) < 100 for c in counts), counts  # each sweep keeps its third (first-N: 3000/0/0)
    most = cap_points(cloud, 6000, seed=0, epoch=0, index=7)  # most points kept: the dropped ones are drawn
    assert most.shape == (6000, 5) and all(abs(c - 2000) < 100 for c in np.bincount(most[:, 0].astype(int)))
    np.testing.assert_array_equal(kept, cap_points(cloud, 3000, 0, 0, 7))  # deterministic
    assert not np.array_equal(kept, cap_points(cloud, 3000, 0, 1, 7))  # fresh each epoch
    assert not np.array_equal(kept, cap_points(cloud, 3000, 0, 0, 8))  # and per sample
    assert np.all(np.diff(kept[:, 0]) >= 0) and np.all(np.diff(most[:, 0]) >= 0)  # original order kept
    assert cap_points(cloud, 0, 0, 0, 0) is cloud and cap_points(cloud, 10_000, 0, 0, 0) is cloud


def test_crop_keeps_the_points_on_the_grid():
    cloud = _cloud(500, 7, spill=2.0).numpy()
    kept = crop_to_grid(cloud, SMALL)
    on = (np.abs(cloud[:, 0]) < 3) & (np.abs(cloud[:, 1]) < 1.5)
    assert len(kept) == int(on.sum()) and np.all(np.abs(kept[:, 0]) <= 3) and np.all(np.abs(kept[:, 1]) <= 1.5)


def test_collate_pads_to_the_largest_cloud_with_a_mask():
    items = [
        {"gt": torch.zeros(3, 2, 2), "index": torch.tensor(i), "points": _cloud(n, i)} for i, n in enumerate((5, 9, 0))
    ]
    batch = collate_batch(items)
    assert batch["points"].shape == (3, 9, 5) and batch["gt"].shape == (3, 3, 2, 2)
    assert batch["points_mask"].sum(1).tolist() == [5.0, 9.0, 0.0]
    torch.testing.assert_close(batch["points"][0, :5], items[0]["points"])
    assert float(batch["points"][0, 5:].abs().sum()) == 0.0


# -- combined sources -------------------------------------------------------------------------------------


def _lidar_cfg(**changes) -> ModelConfig:
    base = {"bev_source": "lidar+observed", "bev_channels": 12, "lidar": {"channels": 8, "width": 4}}
    return TINY.replace(**{**base, **changes})


def test_lidar_plus_observed_concatenates_the_channels():
    cfg = _lidar_cfg()
    assert cfg.bev_parts() == (("lidar", 8), ("observed", 4))
    assert ModelConfig(bev_source="lidar+observed").bev_parts() == (("lidar", 128), ("observed", 64))  # P-MapNet C+L
    assert bev_source_class("lidar+observed").requires == ("points", "gt")
    model = build_model(cfg, GRID).train()
    points, mask = pad_points([_cloud(300, 8, GRID), _cloud(200, 9, GRID)])
    batch = {"sd": torch.rand(2, 1, *GRID.shape), "gt": (torch.rand(2, 3, *GRID.shape) > 0.9).float(),
             "index": torch.arange(2), "points": points, "points_mask": mask}  # fmt: skip
    out = model(batch)
    assert isinstance(model.bev_source, CombinedBEV)
    assert out["bev"].shape == (2, 12, *GRID.shape) and out["seg"].shape == (2, 4, *GRID.shape)
    assert out["observation"].shape[1] == 4  # the simulated camera's extra is passed on
    lidar_part = model.bev_source.parts[0]
    with torch.no_grad():
        torch.testing.assert_close(out["bev"][:, :8], lidar_part(batch))


def test_a_plugin_combines_the_same_way(tmp_path, monkeypatch):
    (tmp_path / "my_radar.py").write_text(
        "import torch\nimport pmapnet\n\n"
        "class RadarBEV(pmapnet.BEVSource):\n"
        "    requires = ('gt',)\n"
        "    def forward(self, batch):\n"
        "        return batch['gt'][:, :1].expand(-1, self.channels, -1, -1) * 2.0\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = _lidar_cfg(bev_source="lidar+my_radar:RadarBEV", bev_channels=10)
    source = make_bev_source(cfg, GRID)
    assert [p.channels for p in source.parts] == [8, 2] and source.requires == ("points", "gt")
    points, mask = pad_points([_cloud(100, 10, GRID)])
    gt = torch.ones(1, 3, *GRID.shape)
    bev = source({"points": points, "points_mask": mask, "gt": gt, "index": torch.arange(1)})
    assert bev.shape == (1, 10, *GRID.shape) and float(bev[:, 8:].detach().min()) == 2.0


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"bev_channels": 8}, r"model\.bev_channels \(8\) minus model\.lidar\.channels \(8\) leaves 0 channels"),
        ({"bev_split": (8, 5)}, r"model\.bev_split \[8, 5\] must give one positive channel count per part"),
        ({"bev_split": (12,)}, r"model\.bev_split \[12\] must give one positive channel count per part"),
        ({"bev_source": "lidar+lidar"}, r"model\.bev_source names a source twice"),
        ({"bev_source": "lidar+radar"}, r"model\.bev_source: unknown value 'radar'; .* or several joined by '\+'"),
        ({"lidar": {"z_range_m": (3, 1)}}, r"model\.lidar\.z_range_m must be two finite numbers low < high"),
        ({"lidar": {"variant": "slow"}}, r"model\.lidar\.variant: unknown value 'slow'"),
    ],
)
def test_bad_combinations_are_one_line_config_errors(changes, message):
    with pytest.raises(ConfigError, match=message) as info:
        _lidar_cfg(**changes)
    assert "\n" not in str(info.value)


def test_bev_split_sets_the_shares():
    assert _lidar_cfg(bev_split=(3, 9)).bev_parts() == (("lidar", 3), ("observed", 9))
    cfg = RunConfig.from_dict(
        {"model": {"bev_source": "lidar + observed", "bev_channels": 20, "lidar": {"channels": 16}}}
    )
    assert cfg.model.bev_parts() == (("lidar", 16), ("observed", 4))


# -- bench ------------------------------------------------------------------------------------------------


def test_bench_reports_the_bev_source_alone(tmp_path, capsys):
    config = tmp_path / "bench.toml"
    config.write_text("[model.lidar]\nwidth = 4\n")
    code, out, err = run_pmapnet(capsys, "bench", "--config", config, "--bev", "lidar", "--points", "3000",
                                 "--range", "12x6", "--bev-channels", "8", "--variant", "fast", "--fusion", "none", "--repeats", "1",
                                 "--threads", "1", "--json")  # fmt: skip
    assert code == 0, err
    result = json.loads(out)
    assert result["bev_source"] == "lidar" and result["points"] == 3000
    assert result["bev_ms_per_forward"] > 0 and result["ms_per_forward"] > 0
    assert result["bev_params"] == sum(
        p.numel() for p in PointPillarsBEV(8, EgoGrid.make((12.0, 6.0), 0.3), "fast", 4).parameters()
    )


# -- end to end on the real Argoverse 2 sweep ---------------------------------------------------------


@pytest.fixture(scope="module")
def lidar_cache(tmp_path_factory) -> Path:
    """A 1-sample cache of the real AV2 sweep (``sdprior cache --av2-root ... --lidar``), 30 x 15 m @ 0.3 m
    (50 x 100 px, the grid of configs/lidar-cpu.toml)."""
    from cli.sdprior import main

    root = tmp_path_factory.mktemp("lidar-cache")
    store = root / "PIT.parquet"
    assert main(["extract", "--city", "PIT", "--osm", str(AV2_SD / "PIT.geojson"), "--out", str(store)]) == 0
    out = root / "cache"
    argv = ["cache", "--sdmap", store, "--av2-root", AV2_ROOT, "--hdmap", "auto", "--lidar", "--instances",
            "--directions", "--range", "30x15", "--res", "0.3", "--out", out]  # fmt: skip
    assert main([str(a) for a in argv]) == 0
    return out


def test_dataset_reads_the_real_sweep_cropped_and_capped(lidar_cache):
    full = MapDataset(lidar_cache, points=True)
    points = full[0]["points"]
    assert points.dtype == torch.float32 and points.shape[1] == 5
    assert 1000 < points.shape[0] < 99_229 and float(points[:, 0].abs().max()) <= 15.0
    assert float(points[:, 1].abs().max()) <= 7.5 and float(points[:, 4].min()) >= 0.0
    capped = MapDataset(lidar_cache, points=True, max_points=500, points_seed=3)
    first, later = capped[(0, 0)]["points"], capped[(1, 0)]["points"]
    assert first.shape == later.shape == (500, 5) and not torch.equal(first, later)  # a fresh draw each epoch
    # DataLoader workers get a pickled dataset: it reads the same points
    torch.testing.assert_close(pickle.loads(pickle.dumps(capped))[(0, 0)]["points"], first)
    assert "points" not in MapDataset(lidar_cache)[0]  # read only when asked for


def test_train_eval_predict_with_lidar_on_the_real_sweep(lidar_cache, tmp_path, capsys):
    config = CONFIGS / "lidar-cpu.toml"
    run = tmp_path / "run"
    code, _, err = run_pmapnet(capsys, "train", "--train-cache", lidar_cache, "--val-cache", lidar_cache,
                               "--config", config, "--bev", "lidar", "--max-steps", "2", "--batch-size", "1",
                               "--set", "train.val_batch_size=1", "--threads", "1", "--out", run, "--quiet")  # fmt: skip
    assert code == 0, err
    assert (run / "checkpoint.pt").is_file()
    saved = load_config(run / "config.toml")
    assert saved.model.bev_source == "lidar" and saved.data.max_points == 81920
    code, out, err = run_pmapnet(capsys, "eval", "--run", run, "--cache", lidar_cache, "--no-ap", "--fps-runs", "1",
                                 "--json")  # fmt: skip
    assert code == 0, err
    metrics = json.loads(out)
    assert 0.0 <= metrics["miou"] <= 1.0 and metrics["fps"] > 0  # fps: batch-1 forwards of points through the model
    pred = tmp_path / "pred"
    code, out, err = run_pmapnet(capsys, "predict", "--run", run, "--cache", lidar_cache, "--out", pred)
    assert code == 0, err
    assert np.load(pred / "pred.npy").shape[0] == 1


def test_a_lidar_run_refuses_a_cache_without_points(caches, tmp_path, capsys):
    code, _, err = run_pmapnet(capsys, "train", "--train-cache", caches.val, "--val-cache", caches.val, "--bev", "lidar",
                               "--max-steps", "1", "--out", tmp_path / "r", "--quiet")  # fmt: skip
    assert code == 2 and "has no LiDAR points" in err and "--lidar" in err and "\n" not in err.strip()
    assert not (tmp_path / "r").exists()


def test_lidar_plus_a_plugin_trains_and_evaluates_from_another_directory(lidar_cache, tmp_path, capsys, monkeypatch):
    plugins = tmp_path / "project"
    plugins.mkdir()
    (plugins / "my_camera.py").write_text(
        "import pmapnet\nfrom torch import nn\n\n"
        "class CameraBEV(pmapnet.BEVSource):\n"
        "    requires = ('gt',)\n"
        "    def __init__(self, channels, grid):\n"
        "        super().__init__(channels=channels, grid=grid)\n"
        "        self.net = nn.Conv2d(3, channels, 1)\n"
        "    def forward(self, batch):\n"
        "        return self.net(batch['gt'])\n"
    )
    monkeypatch.setattr(sys, "path", list(sys.path))  # the plug-in's directory is appended while importing
    monkeypatch.chdir(plugins)  # a user training in their own project directory
    run = tmp_path / "run"
    code, _, err = run_pmapnet(capsys, "train", "--train-cache", lidar_cache, "--val-cache", lidar_cache,
                               "--config", CONFIGS / "lidar-cpu.toml", "--bev", "lidar+my_camera:CameraBEV",
                               "--max-steps", "1", "--batch-size", "1", "--set", "train.val_batch_size=1",
                               "--threads", "1", "--out", run, "--quiet")  # fmt: skip
    assert code == 0, err
    recorded = json.loads((run / "run.json").read_text())["inputs"]["bev_source"]
    assert recorded["class"] == "lidar+my_camera:CameraBEV"
    assert recorded["files"] == [str(plugins / "my_camera.py")]
    monkeypatch.chdir(tmp_path)
    sys.path[:] = [p for p in sys.path if p != str(plugins)]
    monkeypatch.delitem(sys.modules, "my_camera")
    code, out, err = run_pmapnet(capsys, "eval", "--run", run, "--cache", lidar_cache, "--no-ap", "--fps-runs", "0",
                                 "--json")  # fmt: skip
    assert code == 0, err
    assert 0.0 <= json.loads(out)["miou"] <= 1.0
