"""pmapnet HD prior (issue 10): masking (ratios, checkerboard, seeding, what is zeroed), the MapMAE's shapes
and P-MapNet's parameter count, the pre-training wrapper, S+H refinement (shapes, gradients, freeze_sd,
logits vs probabilities), config round trips and errors, and a short pre-training on fixture GT that
reconstructs masked GT."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from pmapnet.config import (  # noqa: E402
    MAE_CPU_SMALL,
    MAE_TINY,
    MASK_MODES,
    REFINE_INPUTS,
    TINY,
    VARIANTS,
    MAEConfig,
    MaskConfig,
)
from pmapnet.data import MapDataset  # noqa: E402
from pmapnet.engine.validate import EVAL_EPOCH  # noqa: E402
from pmapnet.errors import ConfigError  # noqa: E402
from pmapnet.losses import PMapNetLoss  # noqa: E402
from pmapnet.models import (  # noqa: E402
    MAEPretrainer,
    RefinedPMapNet,
    build_mae,
    build_model,
    mask_map,
    to_map_channels,
)
from sdprior.grid import EgoGrid  # noqa: E402

#: P-MapNet's MAE head (vit_base_patch8, 120 x 60 m @0.3 m) less its 967,912 unused parameters
PMAPNET_MAE_PARAMS = 116_707_617 - 967_912
#: 32 x 64 px (the 2:1 aspect of the 60 and 120 m ranges), 32 x 128 (240 x 60 m: 4:1), 33 x 67 (not / 8)
SMALL = EgoGrid.make((19.2, 9.6), 0.3)
WIDE = EgoGrid.make((38.4, 9.6), 0.3)
ODD = EgoGrid.make((20.1, 9.9), 0.3)

pytestmark = pytest.mark.usefixtures("one_thread")


def random_map(b: int, grid: EgoGrid = SMALL, seed: int = 0, density: float = 0.2) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return to_map_channels((torch.rand(b, 3, *grid.shape, generator=gen) < density).float())


def sd_batch(b: int = 2, grid: EgoGrid = SMALL, seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    h, w = grid.shape
    gt = (torch.rand(b, 3, h, w, generator=gen) > 0.9).float()
    line = gt.amax(dim=1)
    directions = torch.zeros(b, 37, h, w)  # background, or the forward / backward bins 1 and 19 on lines
    directions[:, 0] = 1 - line
    directions[:, 1] = directions[:, 19] = line
    return {
        "sd": (torch.rand(b, 1, h, w, generator=gen) > 0.8).float(),
        "gt": gt,
        "instances": (gt * torch.randint(1, 5, (b, 3, h, w), generator=gen)).long(),
        "directions": directions,
        "index": torch.arange(b, dtype=torch.int64) + 3,
    }


# -- masking ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ratio", [0.25, 0.5, 0.75])
def test_fixed_ratio_holds_over_a_batch(ratio):
    x = random_map(32)
    idx = torch.arange(32)
    _, masked = mask_map(x, MaskConfig(ratio=ratio), idx, 0)
    for c in (1, 2, 3):  # default grid counts: patches of unequal pixel sizes at 32 x 64
        assert abs(masked[:, c].float().mean().item() - ratio) < 0.03, c
    # 8 x 8 patches of 4 x 8 px: exactly round(ratio * 64) patches per sample and group
    _, masked = mask_map(x, MaskConfig(ratio=ratio, grid_counts=(8,)), idx, 0)
    per_sample = masked[:, [1, 3]].float().mean(dim=(2, 3))
    assert torch.allclose(per_sample, torch.full_like(per_sample, round(ratio * 64) / 64))
    assert masked[:, 1].equal(masked[:, 2])  # divider and ped_crossing share their patches
    assert not masked[:, 1].equal(masked[:, 3])  # boundary has its own
    assert masked[:, 0].equal(masked[:, 1] | masked[:, 3])


def test_drawn_ratios_follow_their_ranges():
    cfg = MaskConfig()  # divider + ped ~ U(0, 0.7), boundary ~ U(0, 0.5)
    _, masked = mask_map(random_map(128), cfg, torch.arange(128), 2)
    lines = masked[:, 1].float().mean(dim=(1, 2))
    boundary = masked[:, 3].float().mean(dim=(1, 2))
    assert lines.max() <= 0.7 + 0.03 and boundary.max() <= 0.5 + 0.03  # (patch-size unevenness)
    assert abs(lines.mean().item() - 0.35) < 0.06 and abs(boundary.mean().item() - 0.25) < 0.05
    assert lines.std() > 0.1 and boundary.std() > 0.07  # drawn per sample, not fixed
    assert abs(torch.corrcoef(torch.stack([lines, boundary]))[0, 1].item()) < 0.3  # independent draws
    narrow = MaskConfig(ratio_range=(0.6, 0.6), boundary_ratio_range=(0.1, 0.1), grid_counts=(8,))
    _, masked = mask_map(random_map(8), narrow, torch.arange(8), 0)
    assert masked[:, 1].float().mean(dim=(1, 2)).eq(38 / 64).all()
    assert masked[:, 3].float().mean(dim=(1, 2)).eq(6 / 64).all()


def test_grid_mask_is_a_checkerboard_of_patches():
    cfg = MaskConfig(mode="grid", grid_count=8)  # 4 x 8 px patches at 32 x 64
    x = random_map(16)
    _, masked = mask_map(x, cfg, torch.arange(16), 0)
    patches = masked[:, 1].view(16, 8, 4, 8, 8)
    cells = patches[:, :, 0, :, 0]  # (B, 8, 8): one pixel per patch
    assert patches.eq(cells[:, :, None, :, None]).all()  # whole patches
    assert cells.sum(dim=(1, 2)).eq(32).all()  # exactly every other patch ...
    assert (cells[:, 1:, :] != cells[:, :-1, :]).all() and (
        cells[:, :, 1:] != cells[:, :, :-1]
    ).all()  # ... alternating
    assert masked[:, 1].equal(masked[:, 3]) and masked[:, 2].equal(masked[:, 3])
    assert cells[:, 0, 0].any() and not cells[:, 0, 0].all()  # the masked colour is drawn per sample
    assert masked[:, 1].float().mean().item() == 0.5
    # a grid that does not divide the canvas: still alternating patches, half of them
    _, masked = mask_map(random_map(4, ODD), MaskConfig(mode="grid", grid_count=10), torch.arange(4), 0)
    assert abs(masked[:, 1].float().mean().item() - 0.5) < 0.03


def test_masks_are_seeded_per_sample_and_epoch():
    cfg = MaskConfig()
    x = random_map(6)
    idx = torch.arange(6) + 100
    a = mask_map(x, cfg, idx, 3)
    b = mask_map(x, cfg, idx, 3)
    assert a[0].equal(b[0]) and a[1].equal(b[1])
    alone = mask_map(x[4:5], cfg, idx[4:5], 3)[1]  # the batch composition does not matter
    assert alone[0].equal(a[1][4])
    assert not mask_map(x, cfg, idx, 4)[1].equal(a[1])  # another epoch
    assert not mask_map(x, cfg, idx + 1, 3)[1].equal(a[1])  # other samples
    assert not mask_map(x, cfg.replace(seed=1), idx, 3)[1].equal(a[1])
    assert not a[1][0].equal(a[1][1])  # samples of one batch differ
    epoch = torch.tensor(3)
    assert mask_map(x, cfg, idx, epoch)[1].equal(a[1])  # the epoch may be a tensor
    grid = MaskConfig(mode="grid")
    assert mask_map(x, grid, idx, 3)[1].equal(mask_map(x, grid, idx, 3)[1])


def test_masked_pixels_read_as_background():
    x = random_map(8, density=0.3)
    y, masked = mask_map(x, MaskConfig(ratio=0.5), torch.arange(8), 0)
    assert y.dtype == torch.float32 and masked.dtype == torch.bool and y.shape == masked.shape == x.shape
    assert y[:, 1:][masked[:, 1:]].eq(0).all()  # hidden classes are zeroed
    assert y[:, 1:][~masked[:, 1:]].equal(x[:, 1:][~masked[:, 1:]])
    assert y[:, 0][~masked[:, 0]].equal(x[:, 0][~masked[:, 0]])
    assert y[:, 0].equal(1 - y[:, 1:].amax(dim=1))  # bg re-derived: a hidden line reads as background
    assert ((x[:, 0] == 0) & (y[:, 0] == 1)).any()


def test_none_masks_nothing():
    x = random_map(4)
    y, masked = mask_map(x, MaskConfig(mode="none"), torch.arange(4), 0)
    assert y.equal(x) and not masked.any() and masked.shape == x.shape


def test_masking_input_checks():
    with pytest.raises(ValueError, match="B, 3, H, W"):
        to_map_channels(torch.zeros(1, 4, 8, 8))
    with pytest.raises(ValueError, match="B, 4, H, W"):
        mask_map(torch.zeros(1, 3, 8, 8), MaskConfig(), torch.arange(1), 0)
    with pytest.raises(ValueError, match="one entry per sample"):
        mask_map(torch.zeros(2, 4, 8, 8), MaskConfig(), torch.arange(3), 0)


# -- the MAE ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("grid", [SMALL, WIDE, ODD], ids=["2to1", "4to1", "not-divisible"])
def test_mae_output_shapes(variant, grid):
    mae = build_mae(MAE_TINY.replace(variant=variant), grid)
    out = mae(random_map(2, grid))
    h, w = grid.shape
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "seg": (2, 4, h, w),
        "embedding": (2, 16, h, w),
        "direction": (2, 37, h, w),
    }
    assert all(v.is_contiguous() and v.dtype == torch.float32 and torch.isfinite(v).all() for v in out.values())


def test_reference_size_is_pmapnets():
    grid = EgoGrid.make((120.0, 60.0), 0.3)
    with torch.device("meta"):  # no memory, no init cost
        reference = build_mae(MAEConfig(), grid)
        fast = build_mae(MAEConfig(variant="fast"), grid)
        small = build_mae(MAE_CPU_SMALL, grid)
    assert reference.tokens_shape == (25, 50)
    assert reference.parameters_count() == PMAPNET_MAE_PARAMS  # layer for layer
    assert fast.parameters_count() < reference.parameters_count()
    assert 1e5 <= small.parameters_count() <= 1e6
    assert 1e4 <= build_mae(MAE_TINY, SMALL).parameters_count() <= 1e5


def test_reference_projection_before_the_upsampling_is_the_same_function():
    """The reference variant's 1x1 conv runs before the bilinear resize: the same as after it (P-MapNet)."""
    import torch.nn.functional as F

    mae = build_mae(MAE_TINY.replace(variant="reference"), SMALL).eval()
    with torch.no_grad():
        y = mae.up(mae.encode(random_map(2)))
        ours = F.interpolate(mae.proj(y), size=SMALL.shape, mode="bilinear", align_corners=False)
        theirs = mae.proj(F.interpolate(y, size=SMALL.shape, mode="bilinear", align_corners=False))
    assert torch.allclose(ours, theirs, atol=1e-5)


def test_mae_rejects_other_inputs():
    mae = build_mae(MAE_TINY, SMALL)
    with pytest.raises(ValueError, match="MapMAE input"):
        mae(random_map(1, WIDE))
    with pytest.raises(ValueError, match="MapMAE input"):
        mae(torch.zeros(1, 3, *SMALL.shape))
    with pytest.raises(TypeError):
        build_mae(TINY, SMALL)  # type: ignore[arg-type]


def test_mae_under_bf16_autocast():
    mae = build_mae(MAE_TINY, SMALL)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = mae(random_map(2))
    assert all(torch.isfinite(v.float()).all() for v in out.values())


def test_pretrainer_masks_gt_at_its_epoch_and_validation_uses_an_epoch_no_training_uses():
    model = MAEPretrainer(build_mae(MAE_TINY, SMALL), MaskConfig(ratio=0.5))
    assert model.cfg.mask == MaskConfig(ratio=0.5) and model.grid is model.mae.grid
    batch = sd_batch(3)
    out = model(batch)
    assert set(out) == {"seg", "embedding", "direction", "masked", "input"}
    expected = mask_map(to_map_channels(batch["gt"]), MaskConfig(ratio=0.5), batch["index"], 0)
    assert out["input"].equal(expected[0]) and out["masked"].equal(expected[1])
    model.set_epoch(5)
    assert not model(batch)["masked"].equal(out["masked"])  # training: the epoch reseeds
    model.eval()
    model.set_epoch(EVAL_EPOCH)  # what validation, eval and predict do
    with torch.no_grad():
        a, b = model(batch), model(batch)
    assert a["seg"].equal(b["seg"]) and a["masked"].equal(b["masked"])  # deterministic
    at_eval = mask_map(to_map_channels(batch["gt"]), MaskConfig(ratio=0.5), batch["index"], EVAL_EPOCH)[1]
    assert a["masked"].equal(at_eval)
    assert not a["masked"].equal(out["masked"])  # not the masks training epoch 0 drew for the same samples
    assert MAEPretrainer(build_mae(MAE_TINY, SMALL)).cfg.mask == MAE_TINY.mask


# -- S+H refinement --------------------------------------------------------------------------------------


def refined(**kwargs) -> RefinedPMapNet:
    torch.manual_seed(0)
    return RefinedPMapNet(build_model(TINY, SMALL), build_mae(MAE_TINY, SMALL), **kwargs)


def test_refinement_keeps_shapes_and_trains_both_parts():
    model = refined()
    out = model(sd_batch())
    h, w = SMALL.shape
    for prefix in ("", "sd_"):
        assert out[prefix + "seg"].shape == (2, 4, h, w)
        assert out[prefix + "embedding"].shape == (2, 16, h, w)
        assert out[prefix + "direction"].shape == (2, 37, h, w)
    assert "bev" in out and "observation" in out  # passed through from the SD model
    assert not out["seg"].equal(out["sd_seg"])
    loss, _ = PMapNetLoss()(out, sd_batch())
    loss.backward()
    assert all(p.grad is not None for p in model.mae.parameters())
    sd_heads = {id(p) for head in model.sd_model.post_bev.decoder.heads[1:] for p in head.parameters()}
    sd_grads = {id(p): p.grad for p in model.sd_model.parameters()}
    # the SD model's embedding and direction outputs are not used (P-MapNet): all else gets gradients
    assert all((g is None) == (i in sd_heads) for i, g in sd_grads.items())
    assert model.sd_model.post_bev.decoder.stem[0].weight.grad.abs().sum() > 0  # reaches the first layers
    assert set(model.forward_sd(sd_batch())) >= {"seg", "embedding", "direction", "bev"}
    model.set_epoch(7)
    assert int(model.sd_model.epoch) == 7
    keys = model.state_dict().keys()
    assert any(k.startswith("sd_model.") for k in keys) and any(k.startswith("mae.") for k in keys)


def test_freeze_sd_trains_the_mae_only():
    model = refined(freeze_sd=True)
    model.train()
    assert not model.sd_model.training and model.mae.training
    assert not any(p.requires_grad for p in model.sd_model.parameters())
    sd_before = {k: v.clone() for k, v in model.sd_model.state_dict().items()}
    mae_before = {k: v.clone() for k, v in model.mae.state_dict().items()}
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    for step in range(2):
        out = model(sd_batch(seed=step))
        loss, _ = PMapNetLoss()(out, sd_batch(seed=step))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(p.grad is None for p in model.sd_model.parameters())
    assert all(v.equal(sd_before[k]) for k, v in model.sd_model.state_dict().items())  # BN stats too
    assert any(not v.equal(mae_before[k]) for k, v in model.mae.state_dict().items())


def test_refine_input_logits_or_probabilities():
    seen = []
    for mode in REFINE_INPUTS:
        model = refined(refine_input=mode).eval()
        handle = model.mae.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
        with torch.no_grad():
            out = model(sd_batch())
        handle.remove()
        if mode == "logits":  # the reference code: raw logits
            assert seen[-1].equal(out["sd_seg"])
        else:  # the paper: probabilities over the 4 channels
            assert torch.allclose(seen[-1], torch.softmax(out["sd_seg"], dim=1))
            assert torch.allclose(seen[-1].sum(dim=1), torch.ones(1)) and seen[-1].min() >= 0
    assert not seen[0].equal(seen[1])
    with pytest.raises(ValueError, match="refine_input"):
        refined(refine_input="argmax")
    with pytest.raises(ValueError, match="grid"):
        RefinedPMapNet(build_model(TINY, SMALL), build_mae(MAE_TINY, WIDE))


# -- configs ---------------------------------------------------------------------------------------------


def test_config_round_trips():
    masks = (MaskConfig(ratio=0.25, seed=3), MaskConfig(mode="grid", grid_count=6, seed=3), MaskConfig(mode="none"))
    for cfg in (MAEConfig(), MAE_TINY, MAE_CPU_SMALL, *(MAEConfig(mask=m) for m in masks)):
        assert MAEConfig.from_dict(cfg.to_dict()) == cfg
    toml_like = {"patch": 16, "mask": {"ratio_range": [0.1, 0.2], "grid_counts": [5, 4], "mode": "random"}}
    cfg = MAEConfig.from_dict(toml_like)
    assert cfg.mask.ratio_range == (0.1, 0.2) and cfg.mask.grid_counts == (5, 4) and cfg.patch == 16
    assert cfg.replace(mask={"ratio": 0.75}).mask.ratio == 0.75
    assert set(MASK_MODES) == {"random", "grid", "none"}
    # the names before 0.3 are read: embed_dim (the ViT width) and embed_out (the instance embedding)
    assert MAEConfig.from_dict({"embed_dim": 48, "embed_out": 8}) == MAEConfig(vit_dim=48, instance_dim=8)
    with pytest.raises(ConfigError, match=r"^unknown config key mae\.bogus \(known in \[mae\]: "):
        MAEConfig.from_dict({"bogus": 1})
    with pytest.raises(ConfigError, match=r"^unknown config key mae\.mask\.nope \(known in \[mae\.mask\]: "):
        MAEConfig.from_dict({"mask": {"nope": 1}})


def test_unset_values_round_trip_through_toml(tmp_path):
    """``to_dict()`` keeps a None value (``ratio``: drawn per sample); TOML, which has no null, writes it as
    a comment and reads it back as None."""
    from pmapnet.config import ModelConfig, RunConfig, load_config, to_toml

    assert MaskConfig().to_dict()["ratio"] is None and ModelConfig().to_dict()["attn_dropout"] is None
    cfg = RunConfig(mae=MAEConfig(mask=MaskConfig(ratio=None)))
    text = to_toml(cfg, sections=("model", "mae"))
    assert "# ratio: not set" in text and "# attn_dropout: not set" in text
    path = tmp_path / "cfg.toml"
    path.write_text(text)
    assert load_config(path) == cfg


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"patch": 0}, "mae.patch"),
        ({"vit_dim": 30, "heads": 4}, "mae.vit_dim (30) must be a multiple of mae.heads (4)"),
        ({"embed_dim": 30, "heads": 4}, "mae.vit_dim (30) must be a multiple of mae.heads (4)"),  # the old name
        ({"variant": "slow"}, "mae.variant"),
        ({"dropout": 1.0}, "mae.dropout"),
        ({"qkv_bias": 1}, "mae.qkv_bias"),
        ({"mlp_ratio": 0}, "mae.mlp_ratio"),
        ({"mask": {"mode": "blocks"}}, "mae.mask.mode"),
        ({"mask": {"ratio": 1.5}}, "mae.mask.ratio"),
        ({"mask": {"mode": "grid", "ratio": 0.5}}, "mae.mask.ratio = 0.5 is set but mae.mask.mode is 'grid'"),
        ({"mask": {"ratio_range": [0.8, 0.2]}}, "mae.mask.ratio_range"),
        ({"mask": {"boundary_ratio_range": [0.1]}}, "mae.mask.boundary_ratio_range"),
        ({"mask": {"grid_counts": []}}, "mae.mask.grid_counts"),
        ({"mask": {"grid_counts": [8, 0]}}, "mae.mask.grid_counts"),
        ({"mask": {"grid_count": 1}}, "mae.mask.grid_count"),
        ({"mask": {"seed": -1}}, "mae.mask.seed"),
    ],
)
def test_bad_config_values_name_the_field(changes, field):
    """Every message starts with the full dotted key."""
    with pytest.raises(ConfigError) as info:
        MAEConfig.from_dict(changes)
    assert str(info.value).startswith(field), info.value


def test_mask_config_refuses_a_ratio_with_another_mode():
    for mode in ("grid", "none"):
        with pytest.raises(ConfigError, match=rf"^mae\.mask\.ratio = 0\.25 is set but mae\.mask\.mode is '{mode}'"):
            MaskConfig(mode=mode, ratio=0.25)
    assert MaskConfig(mode="random", ratio=0.25).ratio == 0.25


# -- pre-training on fixture GT --------------------------------------------------------------------------


def _stack(path) -> tuple[dict, EgoGrid]:
    ds = MapDataset(path)
    return torch.utils.data.default_collate([ds[i] for i in range(len(ds))]), ds.cache.grid


def masked_iou(masked: torch.Tensor, gt: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """Per-class IoU of ``pred`` (B, 3, H, W) bool against ``gt`` on the masked area (``masked`` (B, 4, H, W))."""
    area, truth = masked[:, 1:], gt > 0.5
    inter = (pred & truth & area).sum(dim=(0, 2, 3)).float()
    union = ((pred | truth) & area).sum(dim=(0, 2, 3)).float()
    return inter / union.clamp_min(1)


def test_short_pretraining_reconstructs_masked_gt(caches):
    train, grid = _stack(caches.train)  # 16 samples of 40 x 80 px, with instances and directions
    val, _ = _stack(caches.val)  # 8 other poses of the same log
    torch.manual_seed(0)
    model = MAEPretrainer(build_mae(MAE_TINY, grid), MaskConfig(ratio=0.5, grid_counts=(10, 8)))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    loss_fn = PMapNetLoss()
    gen = torch.Generator().manual_seed(0)
    for step in range(200):
        model.set_epoch(step)
        batch = {k: v[torch.randperm(16, generator=gen)[:8]] for k, v in train.items()}
        loss, _ = loss_fn(model(batch), batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(val)
    assert out["masked"][:, 1:].float().mean() > 0.4
    assert (val["gt"].bool() & out["masked"][:, 1:]).sum(dim=(0, 2, 3)).min() > 100  # GT hidden in every class
    given = masked_iou(out["masked"], val["gt"], out["input"][:, 1:] > 0.5)  # the masked input: nothing there
    reconstructed = masked_iou(out["masked"], val["gt"], out["seg"][:, 1:] > 0)
    assert given.max() == 0
    assert (reconstructed > given + 0.25).all(), reconstructed
