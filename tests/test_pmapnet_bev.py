"""pmapnet BEV sources: the observed-perception SIMULATION (sensor range, determinism per (seed, index,
epoch), instance dropout, occluders, false positives), the learned constant map, cached features, and
the counter-based hash behind the random draws."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from pmapnet.config import ObservedConfig  # noqa: E402
from pmapnet.errors import DataError  # noqa: E402
from pmapnet.models import CachedBEV, SDOnlyBEV, SimulatedObservation  # noqa: E402
from pmapnet.models.hashing import hash_keys, uniform  # noqa: E402
from sdprior.grid import EgoGrid  # noqa: E402

#: 120 x 60 m at 0.6 m (100 x 200 px): the paper's range, coarser for speed
GRID = EgoGrid.make((120, 60), 0.6)
CLEAN = dict(instance_dropout=0.0, occluders=0, blur_px=0.0, false_positive_rate=0.0)

pytestmark = pytest.mark.usefixtures("one_thread")


def lines_batch(b: int = 3, index=None) -> dict:
    """Horizontal GT lines across the whole patch: 3 per class, each its own instance."""
    h, w = GRID.shape
    gt = torch.zeros(b, 3, h, w)
    instances = torch.zeros(b, 3, h, w, dtype=torch.int64)
    for c in range(3):
        for k in range(3):
            row = 8 + (c * 3 + k) * 10
            gt[:, c, row : row + 3] = 1
            instances[:, c, row : row + 3] = k + 1
    index = torch.arange(b) if index is None else torch.as_tensor(index)
    return {"gt": gt, "instances": instances, "index": index}


def simulate(batch, seed=0, epoch=0, **observed) -> torch.Tensor:
    sim = SimulatedObservation(ObservedConfig(**observed), GRID, channels=8, seed=seed)
    sim.set_epoch(epoch)
    return sim.simulate(batch)


def test_nothing_is_visible_beyond_the_sensor_range():
    col_x = torch.as_tensor(GRID.column_x())
    for ahead, behind in [(30.0, 30.0), (20.0, 5.0)]:
        batch = lines_batch(4)
        obs = simulate(batch, range_ahead_m=ahead, range_behind_m=behind, false_positive_rate=0.05, blur_px=2.0)
        outside = (col_x > ahead) | (col_x < -behind)
        assert obs.shape == (4, 4, *GRID.shape)
        assert obs[..., outside].abs().max() == 0  # no class, no visibility, no blur bleed, no false positive
        inside = ~outside
        assert obs[:, :3][..., inside].sum() > 0
        assert obs[:, 3][..., inside].mean() > 0.5  # mostly seen (occluders hide some)


def test_lateral_range_limits_the_view_too():
    row_y = torch.as_tensor(GRID.row_y())
    obs = simulate(lines_batch(2), range_lateral_m=10.0, **CLEAN)
    assert obs[:, :, row_y.abs() > 10.0].abs().max() == 0
    assert obs[:, :, row_y.abs() <= 10.0].sum() > 0


def test_clean_simulation_is_the_ground_truth_within_range():
    batch = lines_batch(2)
    obs = simulate(batch, visibility_channel=False, **CLEAN)
    col_x = torch.as_tensor(GRID.column_x())
    inside = (col_x >= -30) & (col_x <= 30)
    assert obs.shape == (2, 3, *GRID.shape)
    assert torch.equal(obs[..., inside], batch["gt"][..., inside])


def test_observation_is_deterministic_per_sample_whatever_the_batch():
    batch = lines_batch(4, index=[5, 6, 7, 8])
    a = simulate(batch, seed=1, epoch=2)
    assert torch.equal(a, simulate(batch, seed=1, epoch=2))
    alone = simulate({k: v[2:3] for k, v in batch.items()}, seed=1, epoch=2)  # sample 7 in another batch
    assert torch.equal(alone[0], a[2])
    shuffled = {k: v[[3, 1, 2, 0]] for k, v in batch.items()}
    assert torch.equal(simulate(shuffled, seed=1, epoch=2)[0], a[3])


def test_observation_changes_with_epoch_index_and_seed():
    batch = lines_batch(4)
    a = simulate(batch, seed=1, epoch=0)
    assert not torch.equal(a, simulate(batch, seed=1, epoch=1))
    assert not torch.equal(a, simulate(batch, seed=2, epoch=0))
    assert not torch.equal(a, simulate({**batch, "index": batch["index"] + 100}, seed=1, epoch=0))
    assert not torch.equal(a[0], a[1])  # same GT, different samples


def test_instance_dropout_drops_whole_instances():
    batch = lines_batch(16)
    obs = simulate(batch, visibility_channel=False, **{**CLEAN, "instance_dropout": 0.5})
    col_x = torch.as_tensor(GRID.column_x())
    inside = (col_x >= -30) & (col_x <= 30)
    kept = dropped = 0
    for c in range(3):
        for k in range(1, 4):
            mask = (batch["instances"][:, c] == k)[..., inside]  # (B, H, W_in)
            values = obs[:, c][..., inside][mask].reshape(16, -1)  # per sample, the instance's pixels
            whole = (values == 1).all(dim=1) | (values == 0).all(dim=1)
            assert whole.all()
            kept += int((values[:, 0] == 1).sum())
            dropped += int((values[:, 0] == 0).sum())
    assert 0.3 < dropped / (kept + dropped) < 0.7


def test_without_instances_cells_are_dropped_instead():
    batch = lines_batch(8)
    del batch["instances"]
    obs = simulate(batch, visibility_channel=False, **{**CLEAN, "instance_dropout": 0.5})
    seen = obs.sum() / (batch["gt"][..., (torch.as_tensor(GRID.column_x()).abs() <= 30)].sum())
    assert 0.3 < float(seen) < 0.7
    assert obs.max() == 1 and set(obs.unique().tolist()) <= {0.0, 1.0}


def test_occluders_hide_ground_and_are_marked_not_visible():
    batch = lines_batch(8)
    obs = simulate(batch, **{**CLEAN, "occluders": 4, "occluder_min_m": 6.0, "occluder_max_m": 10.0})
    visible = obs[:, 3]
    col_x = torch.as_tensor(GRID.column_x())
    inside = (col_x >= -30) & (col_x <= 30)
    hidden = visible[..., inside] == 0
    assert hidden.any()
    assert (obs[:, :3][..., inside].permute(1, 0, 2, 3)[:, hidden] == 0).all()
    # each occluder is at most 10 x 10 m: 4 of them cover at most 400 m² of the 60 x 60 m view
    area = hidden.flatten(1).sum(1).float() * GRID.resolution**2
    assert (area <= 4 * 100 + 1e-6).all() and (area > 0).any()


def test_false_positives_appear_only_within_range_at_about_the_rate():
    h, w = GRID.shape
    batch = {"gt": torch.zeros(8, 3, h, w), "index": torch.arange(8)}
    obs = simulate(batch, **{**CLEAN, "false_positive_rate": 0.05})
    col_x = torch.as_tensor(GRID.column_x())
    inside = (col_x >= -30) & (col_x <= 30)
    lit = obs[:, :3][..., inside]
    assert 0.02 < float(lit.mean()) < 0.09
    assert obs[:, :3][..., ~inside].max() == 0


def test_blur_softens_but_stays_in_unit_range():
    obs = simulate(lines_batch(2), **{**CLEAN, "blur_px": 1.5})
    values = obs[:, :3]
    assert values.min() >= 0 and values.max() <= 1
    assert ((values > 0.01) & (values < 0.99)).any()


def test_observed_source_lifts_to_c_channels_and_needs_gt_and_index():
    sim = SimulatedObservation(ObservedConfig(), GRID, channels=12, seed=0)
    batch = lines_batch(2)
    assert sim(batch).shape == (2, 12, *GRID.shape)
    with pytest.raises(DataError, match=r"needs batch\['gt'\]"):
        sim({"index": batch["index"]})
    with pytest.raises(KeyError, match=r"batch\['index'\]"):
        sim({"gt": batch["gt"]})
    with pytest.raises(DataError, match=r"batch\['gt'\] must be \(B, 3, 100, 200\)"):
        sim({"gt": batch["gt"][..., :50], "index": batch["index"]})


def test_sd_only_source_is_one_learned_map_for_every_sample():
    source = SDOnlyBEV(6, GRID)
    out = source({"sd": torch.zeros(3, 1, *GRID.shape)})
    assert out.shape == (3, 6, *GRID.shape) and torch.equal(out[0], out[2])
    out.sum().backward()
    assert source.map.grad is not None and float(source.map.grad.abs().sum()) > 0


def test_cached_source_returns_the_batch_features():
    source = CachedBEV(5)
    bev = torch.randn(2, 5, 4, 8)
    assert torch.equal(source({"bev": bev}), bev)
    with pytest.raises(DataError, match=r"needs batch\['bev'\]"):
        source({})
    with pytest.raises(DataError, match=r"must be \(B, 5, H, W\); got \(2, 4, 4, 8\)"):
        source({"bev": torch.randn(2, 4, 4, 8)})


def test_counter_hash_is_uniform_deterministic_and_broadcasts():
    u = uniform(7, 1, torch.arange(100_000))
    assert u.dtype == torch.float32 and float(u.min()) >= 0 and float(u.max()) < 1
    assert abs(float(u.mean()) - 0.5) < 0.01 and abs(float((u < 0.1).float().mean()) - 0.1) < 0.01
    assert torch.equal(u, uniform(7, 1, torch.arange(100_000)))
    assert not torch.equal(u, uniform(8, 1, torch.arange(100_000)))
    grid = uniform(0, torch.arange(3)[:, None], torch.arange(4)[None, :])
    assert grid.shape == (3, 4) and grid.unique().numel() == 12
    assert int(hash_keys(1, 2).max()) < 2**31
    big = uniform(torch.tensor([2**40, 2**40 + 1]))
    assert torch.isfinite(big).all() and big[0] != big[1]
