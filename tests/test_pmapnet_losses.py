"""pmapnet losses: finite, ~0 for perfect predictions where defined, the discriminative loss equals a
per-instance loop and prefers separated embeddings, the direction loss is masked to line pixels, the
options (focal, weighted CE), config round trips, and a tiny model's loss falls on fixed samples."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")
import torch.nn.functional as F  # noqa: E402

from pmapnet.config import TINY, LossConfig  # noqa: E402
from pmapnet.errors import ConfigError  # noqa: E402
from pmapnet.losses import (  # noqa: E402
    PMapNetLoss,
    direction_loss,
    discriminative_loss,
    instance_keys,
    seg_loss,
    seg_target,
)
from pmapnet.models import build_model  # noqa: E402
from sdprior.grid import EgoGrid  # noqa: E402

H, W = 32, 64

pytestmark = pytest.mark.usefixtures("one_thread")


def line_batch(b: int = 2) -> dict:
    """Three horizontal lines per sample (divider, ped_crossing, boundary), each one instance."""
    gt = torch.zeros(b, 3, H, W)
    instances = torch.zeros(b, 3, H, W, dtype=torch.int64)
    directions = torch.zeros(b, 37, H, W)
    for c, row in enumerate((5, 15, 25)):
        gt[:, c, row : row + 3] = 1
        instances[:, c, row : row + 3] = 1
        directions[:, 1 + c, row : row + 3] = 1  # heading bin c and the opposite one
        directions[:, 1 + c + 18, row : row + 3] = 1
    directions[:, 0] = 1 - gt.amax(1)
    return {"gt": gt, "instances": instances, "directions": directions}


def perfect_outputs(batch: dict, scale: float = 30.0) -> dict:
    target = seg_target(batch["gt"])
    seg = (2 * target - 1) * scale
    keys = instance_keys(batch["instances"])  # (B, H, W)
    emb = torch.zeros(keys.shape[0], 16, H, W)
    for k in keys.unique().tolist():
        if k:
            emb[:, k % 16] += (keys == k).float() * 10.0  # one far-apart point per instance
    d = batch["directions"]
    norm = d / d.sum(1, keepdim=True).clamp_min(1)
    direction = torch.log(norm.clamp_min(1e-12))
    return {"seg": seg, "embedding": emb, "direction": direction}


def loop_discriminative(emb, instances, delta_v, delta_d):
    """HDMapNet's per-sample, per-instance loop, for reference."""
    keys = instance_keys(instances)
    var = dist = 0.0
    b = emb.shape[0]
    for i in range(b):
        labels = [k for k in keys[i].unique().tolist() if k]
        n = len(labels)
        means = []
        for k in labels:
            e = emb[i][:, keys[i] == k]
            mu = e.mean(1)
            means.append(mu)
            var = var + torch.mean(F.relu(torch.norm(e - mu[:, None], dim=0) - delta_v) ** 2) / n
        if n > 1:
            m = torch.stack(means)
            d = torch.norm(m[:, None] - m[None], dim=2) + torch.eye(n) * delta_d
            dist = dist + torch.sum(F.relu(-d + delta_d) ** 2) / (n * (n - 1)) / 2
    return var / b, dist / b


def test_losses_are_finite_on_random_outputs():
    batch = line_batch()
    gen = torch.Generator().manual_seed(0)
    outputs = {
        "seg": torch.randn(2, 4, H, W, generator=gen),
        "embedding": torch.randn(2, 16, H, W, generator=gen),
        "direction": torch.randn(2, 37, H, W, generator=gen),
    }
    for kind in ("bce", "focal", "weighted-ce"):
        total, terms = PMapNetLoss(LossConfig(seg=kind))(outputs, batch)
        assert math.isfinite(float(total)) and set(terms) == {"loss", "seg", "var", "dist", "direction"}
        assert all(math.isfinite(v) for v in terms.values())
        assert terms["loss"] == pytest.approx(
            terms["seg"] + 0.1 * terms["var"] + 0.1 * terms["dist"] + 0.1 * terms["direction"], rel=1e-5
        )


def test_perfect_predictions_give_near_zero_seg_and_embedding_loss():
    batch = line_batch()
    out = perfect_outputs(batch)
    cfg = LossConfig()
    assert float(seg_loss(out["seg"], batch["gt"], cfg)) < 1e-6
    assert float(seg_loss(out["seg"], batch["gt"], LossConfig(seg="focal"))) < 1e-6
    assert float(seg_loss(out["seg"], batch["gt"], LossConfig(seg="weighted-ce"))) < 1e-6
    var, dist = discriminative_loss(out["embedding"], batch["instances"], 0.5, 3.0)
    assert float(var) == 0 and float(dist) == 0
    assert float(seg_loss(torch.zeros(2, 4, H, W), batch["gt"], cfg)) > 0.5


def test_direction_loss_is_lowest_at_the_target_and_ignores_background_pixels():
    batch = line_batch()
    best = perfect_outputs(batch)["direction"]
    floor = float(direction_loss(best, batch["directions"]))
    # the soft 0.5/0.5 target has an entropy floor: 2·(-ln 0.5) over 37 channels
    assert floor == pytest.approx(2 * math.log(2) / 37, rel=1e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(3):
        noisy = best + 0.5 * torch.randn(best.shape, generator=gen)
        assert float(direction_loss(noisy, batch["directions"])) > floor
    background = batch["directions"][:, :1].bool().expand_as(best)
    changed = torch.where(background, torch.randn(best.shape, generator=gen) * 5, best)
    assert float(direction_loss(changed, batch["directions"])) == pytest.approx(floor, rel=1e-6)


def test_discriminative_loss_equals_the_per_instance_loop():
    gen = torch.Generator().manual_seed(3)
    instances = torch.randint(0, 4, (3, 3, H, W), generator=gen) * (torch.rand(3, 3, H, W, generator=gen) > 0.7)
    instances[2] = 0  # a sample without instances counts as zero
    instances[1, :, :, :] = torch.where(instances[1] > 0, 1, 0)  # few instances in sample 1
    emb = torch.randn(3, 16, H, W, generator=gen)
    var, dist = discriminative_loss(emb, instances, 0.5, 3.0)
    ref_var, ref_dist = loop_discriminative(emb, instances, 0.5, 3.0)
    assert float(var) == pytest.approx(float(ref_var), rel=1e-5)
    assert float(dist) == pytest.approx(float(ref_dist), rel=1e-5)


def test_discriminative_loss_prefers_separated_embeddings_and_handles_empty_batches():
    batch = line_batch()
    keys = instance_keys(batch["instances"])
    separated = torch.zeros(2, 16, H, W)
    mixed = torch.zeros(2, 16, H, W)
    for i, k in enumerate(k for k in keys.unique().tolist() if k):
        separated[:, i] += (keys == k).float() * 4.0
        mixed[:, 0] += (keys == k).float() * 0.3 * i
    gen = torch.Generator().manual_seed(0)
    noise = 0.2 * torch.randn(2, 16, H, W, generator=gen)
    good = sum(discriminative_loss(separated + noise, batch["instances"], 0.5, 3.0))
    bad = sum(discriminative_loss(mixed + noise, batch["instances"], 0.5, 3.0))
    assert float(good) < float(bad)
    emb = torch.randn(2, 16, H, W, requires_grad=True)
    var, dist = discriminative_loss(emb, torch.zeros(2, 3, H, W, dtype=torch.int64), 0.5, 3.0)
    (var + dist).backward()
    assert float(var.detach()) == 0 and float(dist.detach()) == 0 and emb.grad is not None


def test_terms_are_skipped_without_instances_or_directions_and_weights_apply():
    batch = line_batch()
    out = perfect_outputs(batch, scale=1.0)
    _, terms = PMapNetLoss()(out, {"gt": batch["gt"]})
    assert set(terms) == {"loss", "seg"}
    a, _ = PMapNetLoss(LossConfig(seg_weight=2.0, embed_weight=0.0, direction_weight=0.0))(out, batch)
    b, _ = PMapNetLoss(LossConfig(embed_weight=0.0, direction_weight=0.0))(out, batch)
    assert float(a) == pytest.approx(2 * float(b))


def test_focal_loss_downweights_easy_pixels():
    batch = line_batch()
    logits = perfect_outputs(batch, scale=2.0)["seg"]
    bce = float(seg_loss(logits, batch["gt"], LossConfig()))
    focal = float(seg_loss(logits, batch["gt"], LossConfig(seg="focal")))
    assert 0 < focal < bce


def test_losses_run_under_bfloat16_autocast():
    batch = line_batch()
    out = {k: v.to(torch.bfloat16).requires_grad_() for k, v in perfect_outputs(batch, 1.0).items()}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, _ = PMapNetLoss()(out, batch)
    assert total.dtype == torch.float32 and math.isfinite(float(total.detach()))
    total.backward()


def test_loss_config_round_trip_and_errors():
    cfg = LossConfig(seg="focal", class_weights=(1, 2, 3, 4))
    assert LossConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match=r"^unknown config key loss\.oops \(known in \[loss\]: "):
        LossConfig.from_dict({"oops": 1})
    with pytest.raises(ConfigError, match=r"^loss\.seg: unknown value 'dice'; use one of: bce, focal, weighted-ce"):
        LossConfig(seg="dice")
    with pytest.raises(ConfigError, match=r"^loss\.pos_weight must be a number >= 0; got -1"):
        LossConfig(pos_weight=-1)
    with pytest.raises(ConfigError, match=r"^loss\.class_weights needs 4 values \(bg \+ classes\); got 2"):
        seg_loss(torch.zeros(1, 4, H, W), torch.zeros(1, 3, H, W), LossConfig(seg="weighted-ce", class_weights=(1, 2)))


@pytest.mark.parametrize("variant", ["reference", "fast"])
def test_tiny_model_loss_falls_on_fixed_samples(variant):
    torch.manual_seed(0)
    grid = EgoGrid.make((19.2, 9.6), 0.3)
    batch = {**line_batch(2), "sd": torch.zeros(2, 1, H, W), "index": torch.arange(2)}
    batch["sd"][:, 0, 14:19] = 1
    model = build_model(TINY.replace(fusion="cross-attn", variant=variant), grid)
    criterion = PMapNetLoss()
    optimizer = torch.optim.Adam(model.parameters(), lr=5e-3)
    losses = []
    for _ in range(30):
        optimizer.zero_grad()
        out = model(batch)
        total, _ = criterion(out, batch)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimizer.step()
        losses.append(float(total.detach()))
    assert losses[-1] < 0.6 * losses[0]
    if variant == "reference":  # the tiny fast decoder (8 channels shared by 3 heads) needs more steps
        pred = out["seg"].argmax(1)
        gt = batch["gt"] > 0
        ious = [((pred == c + 1) & gt[:, c]).sum() / ((pred == c + 1) | gt[:, c]).sum() for c in range(3)]
        assert float(sum(ious)) / 3 > 0.5  # a blank prediction scores 0
