"""pmapnet models: shapes for every range / fusion / BEV source / variant, P-MapNet's parameter count, SD
use (gradients reach the SD encoder, ``none`` ignores SD), SD dropout, bf16 autocast, config round trips
and the bench function."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from pmapnet.bench import bench, synthetic_cameras  # noqa: E402
from pmapnet.config import BEV_SOURCES, CPU_SMALL, FUSION_MODES, TINY, VARIANTS, ModelConfig, ObservedConfig  # noqa: E402
from pmapnet.errors import ConfigError, DataError  # noqa: E402
from pmapnet.models import build_model  # noqa: E402
from sdprior.grid import EgoGrid  # noqa: E402

#: P-MapNet's PMapNet_SD (C+L input, C = 192, C_sd = 1) parameter count
PMAPNET_SD_PARAMS = 11_628_505
#: 32 x 64 px test canvas
SMALL = EgoGrid.make((19.2, 9.6), 0.3)
#: the paper's ranges
RANGES = {"60x30@0.15": ((60, 30), 0.15), "120x60@0.3": ((120, 60), 0.3), "240x60@0.3": ((240, 60), 0.3)}

pytestmark = pytest.mark.usefixtures("one_thread")


def make_batch(grid: EgoGrid, cfg: ModelConfig, b: int = 2, seed: int = 0, device: str = "cpu") -> dict:
    gen = torch.Generator().manual_seed(seed)
    h, w = grid.shape
    gt = (torch.rand(b, 3, h, w, generator=gen) > 0.9).float()
    instances = (gt * torch.randint(1, 5, (b, 3, h, w), generator=gen)).long()
    return {
        "sd": (torch.rand(b, cfg.sd_channels, h, w, generator=gen) > 0.8).float(),
        "gt": gt,
        "instances": instances,
        "index": torch.arange(b, dtype=torch.int64) + 10,
        "bev": torch.randn(b, cfg.bev_channels, h, w, generator=gen),
        # 200 LiDAR points per sample over the grid, z -2..2 m (the lidar source)
        "points": (torch.rand(b, 200, 5, generator=gen) * 2 - 1) * torch.tensor([w * 0.15, h * 0.15, 2, 1, 1]),
        "points_mask": torch.ones(b, 200),
        # the camera source: model.camera's cameras and image size, a nuScenes-like rig
        **synthetic_cameras(b, cfg.camera.cameras, cfg.camera.image_size, seed),
    }


def expected_shapes(cfg: ModelConfig, b: int, grid: EgoGrid) -> dict:
    h, w = grid.shape
    return {
        "seg": (b, cfg.n_classes + 1, h, w),
        "embedding": (b, cfg.instance_dim, h, w),
        "direction": (b, cfg.n_direction, h, w),
        "bev": (b, cfg.bev_channels, h, w),
    }


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("fusion", FUSION_MODES)
@pytest.mark.parametrize("source", BEV_SOURCES)
def test_output_shapes_for_every_fusion_source_and_variant(variant, fusion, source):
    cfg = TINY.replace(variant=variant, fusion=fusion, bev_source=source)
    model = build_model(cfg, SMALL)
    out = model(make_batch(SMALL, cfg))
    shapes = expected_shapes(cfg, 2, SMALL)
    assert {k: tuple(out[k].shape) for k in shapes} == shapes
    assert out["seg"].shape[1] == 4 and out["embedding"].shape[1] == 16 and out["direction"].shape[1] == 37
    assert all(out[k].dtype == torch.float32 for k in shapes)
    assert all(out[k].is_contiguous() for k in ("seg", "embedding", "direction"))
    assert all(torch.isfinite(out[k]).all() for k in shapes)
    assert ("observation" in out) == (source == "observed")


@pytest.mark.parametrize("name", list(RANGES))
@pytest.mark.parametrize("variant", VARIANTS)
def test_output_shapes_for_every_range_at_full_size_on_meta(name, variant):
    """C = 192 cross-attention on the paper's three ranges (meta tensors: shapes without compute)."""
    range_m, res = RANGES[name]
    grid = EgoGrid.make(range_m, res)
    cfg = ModelConfig(variant=variant)
    with torch.device("meta"):
        model = build_model(cfg, grid)
        batch = {
            "gt": torch.zeros(1, 3, *grid.shape),
            "sd": torch.zeros(1, 1, *grid.shape),
            "index": torch.zeros(1, dtype=torch.int64),
        }
        out = model(batch)
    assert {k: tuple(out[k].shape) for k in ("seg", "embedding", "direction", "bev")} == expected_shapes(cfg, 1, grid)


@pytest.mark.parametrize("name", list(RANGES))
def test_tiny_model_runs_on_every_range(name):
    range_m, res = RANGES[name]
    grid = EgoGrid.make(range_m, res)
    cfg = TINY.replace(fusion="cross-attn")
    model = build_model(cfg, grid).eval()
    with torch.no_grad():
        out = model(make_batch(grid, cfg, b=1))
    assert tuple(out["seg"].shape) == (1, 4, *grid.shape)


def test_parameter_count_matches_pmapnet_sd():
    model = build_model(ModelConfig(bev_channels=192, sd_channels=1, fusion="cross-attn"), EgoGrid())
    count = model.post_bev_parameters()
    assert count == PMAPNET_SD_PARAMS  # the structure is P-MapNet's, block by block
    post = model.post_bev
    assert sum(p.numel() for p in post.sd_encoder.parameters()) == 99_040  # conv_osm
    assert sum(p.numel() for p in post.bev_encoder.parameters()) == 1_770_240  # conv_bev
    assert sum(p.numel() for p in post.attention.parameters()) == 117_120
    assert sum(p.numel() for p in post.up.parameters()) == 1_377_024  # conv_up
    assert sum(p.numel() for p in post.decoder.parameters()) == 8_252_729  # BevEncode
    # range-independent, and the BEV source is not counted
    assert build_model(ModelConfig(), EgoGrid.make((240, 60), 0.3)).post_bev_parameters() == count


def test_fast_variant_keeps_inputs_and_outputs_and_is_smaller():
    """Per fusion mode, the full-size fast variant reads the same batch as the reference and returns the
    same outputs (keys, shapes, dtypes; SD read or ignored alike), with fewer post-BEV parameters."""
    for fusion in FUSION_MODES:
        cfg = ModelConfig(fusion=fusion, bev_source="cached")
        ref = build_model(cfg, SMALL).eval()
        fast = build_model(cfg.replace(variant="fast"), SMALL).eval()
        assert fast.post_bev_parameters() < ref.post_bev_parameters(), fusion
        batch = make_batch(SMALL, cfg, b=1)
        with torch.no_grad():
            a, b = ref(batch), fast(batch)
        assert set(a) == set(b), fusion
        assert {k: (tuple(v.shape), v.dtype) for k, v in a.items()} == {
            k: (tuple(v.shape), v.dtype) for k, v in b.items()
        }, fusion
        assert tuple(a["seg"].shape) == (1, 4, *SMALL.shape)
        assert ref.uses_sd == fast.uses_sd == (fusion != "none"), fusion


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("fusion", ["cross-attn", "cnn-concat"])
def test_gradients_reach_the_sd_encoder(variant, fusion):
    cfg = TINY.replace(variant=variant, fusion=fusion, bev_source="cached", dropout=0.0)
    model = build_model(cfg, SMALL)
    out = model(make_batch(SMALL, cfg))
    (out["seg"].square().mean() + out["embedding"].mean() + out["direction"].mean()).backward()
    grads = [p.grad for p in model.post_bev.sd_encoder.parameters()]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


@pytest.mark.parametrize("fusion,sd_input", [("cross-attn", "raster"), ("cross-attn", "tokens"), ("cross-attn", "both"),
                                             ("concat", "raster"), ("cnn-concat", "raster")])  # fmt: skip
def test_with_one_seed_every_fusion_decoder_starts_from_nones_weights(fusion, sd_input):
    """A comparison of fusions trained with one seed differs by the SD path, not by the decoder's start."""
    cfg = TINY.replace(variant="fast", bev_source="cached")

    def decoder_weights(**change: str) -> dict:
        torch.manual_seed(7)
        state = build_model(cfg.replace(**change), SMALL).post_bev.decoder.state_dict()
        return {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}

    none, other = decoder_weights(fusion="none"), decoder_weights(fusion=fusion, sd_input=sd_input)
    assert none.keys() == other.keys() and all(torch.equal(none[k], other[k]) for k in none)


@pytest.mark.parametrize("variant", VARIANTS)
def test_fusion_none_ignores_the_sd_raster(variant):
    cfg = TINY.replace(variant=variant, fusion="none", bev_source="cached")
    model = build_model(cfg, SMALL).eval()
    batch = make_batch(SMALL, cfg)
    with torch.no_grad():
        a = model(batch)["seg"]
        b = model({**batch, "sd": 1 - batch["sd"]})["seg"]
        c = model({k: v for k, v in batch.items() if k != "sd"})["seg"]
    assert torch.equal(a, b) and torch.equal(a, c)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("fusion", ["concat", "cnn-concat", "cross-attn"])
def test_sd_fusion_modes_use_the_sd_raster_of_any_channel_count(variant, fusion):
    for sd_channels in (1, 4):
        cfg = TINY.replace(variant=variant, fusion=fusion, bev_source="cached", sd_channels=sd_channels)
        model = build_model(cfg, SMALL).eval()
        batch = make_batch(SMALL, cfg)
        with torch.no_grad():
            a = model(batch)["seg"]
            b = model({**batch, "sd": 1 - batch["sd"]})["seg"]
        assert not torch.allclose(a, b)
        with pytest.raises(DataError, match=rf"fusion '{fusion}' needs batch\['sd'\]"):
            model({k: v for k, v in batch.items() if k != "sd"})


def test_sd_dropout_zeroes_a_seeded_fraction_of_samples_in_training_only():
    cfg = TINY.replace(bev_source="cached", sd_dropout=0.5, seed=3)
    model = build_model(cfg, SMALL)
    batch = {"index": torch.arange(400)}
    keep = model.sd_keep(batch).flatten()
    assert 0.35 < float(keep.mean()) < 0.65
    assert torch.equal(keep, model.sd_keep(batch).flatten())  # seeded
    assert torch.equal(keep[100:110], model.sd_keep({"index": torch.arange(100, 110)}).flatten())  # per sample
    model.set_epoch(1)
    assert not torch.equal(keep, model.sd_keep(batch).flatten())  # fresh draws each epoch

    cfg = TINY.replace(bev_source="cached", sd_dropout=1.0, dropout=0.0)
    model = build_model(cfg, SMALL)
    b = make_batch(SMALL, cfg)
    model.train()
    torch.manual_seed(0)
    a = model(b)["seg"]
    torch.manual_seed(0)
    z = model({**b, "sd": 1 - b["sd"]})["seg"]
    assert torch.allclose(a, z)  # all SD zeroed: the SD raster does not matter
    model.eval()
    with torch.no_grad():
        assert not torch.allclose(model(b)["seg"], model({**b, "sd": 1 - b["sd"]})["seg"])


@pytest.mark.parametrize("variant", VARIANTS)
def test_bfloat16_autocast_forward_and_backward_run_on_cpu(variant):
    cfg = TINY.replace(variant=variant)
    model = build_model(cfg, SMALL)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(make_batch(SMALL, cfg))
    assert out["seg"].shape == (2, 4, *SMALL.shape)
    assert torch.isfinite(out["seg"].float()).all()
    out["seg"].float().mean().backward()
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in model.parameters())


def test_parameters_are_float32_and_set_epoch_reaches_the_source():
    model = build_model(TINY, SMALL)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    model.set_epoch(5)
    assert int(model.epoch) == 5 and int(model.bev_source.epoch) == 5


def test_state_dict_round_trip_reproduces_outputs():
    cfg = TINY.replace(fusion="cross-attn")
    a, b = build_model(cfg, SMALL).eval(), build_model(cfg.replace(seed=0), SMALL).eval()
    b.load_state_dict(a.state_dict())
    batch = make_batch(SMALL, cfg)
    with torch.no_grad():
        assert torch.equal(a(batch)["seg"], b(batch)["seg"])


def test_model_config_round_trip_and_errors():
    cfg = CPU_SMALL.replace(fusion="cnn-concat", observed={"range_ahead_m": 20.0})
    data = cfg.to_dict()
    assert data["observed"]["range_ahead_m"] == 20.0
    assert ModelConfig.from_dict(data) == cfg
    assert ModelConfig.from_dict({}) == ModelConfig()
    assert ModelConfig.from_dict({"embed_dim": 8}) == ModelConfig(instance_dim=8)  # the name before 0.3 is read
    with pytest.raises(ConfigError, match=r"unknown config key model\.bogus \(known in \[model\]: attn_dropout, "):
        ModelConfig.from_dict({"bogus": 1})
    with pytest.raises(ConfigError, match=r"unknown config key model\.observed\.nope \(known in \[model\.observed\]"):
        ModelConfig.from_dict({"observed": {"nope": 1}})
    for field, value, message in [
        ("fusion", "sum", r"model\.fusion: unknown value 'sum'; use one of: none, concat, cnn-concat, cross-attn, or"),
        ("variant", "slow", r"model\.variant: unknown value 'slow'; use one of: reference, fast"),
        ("bev_source", "radar", r"model\.bev_source: unknown value 'radar'; use one of: cached, sd-only, observed"),
        ("sd_channels", 0, r"model\.sd_channels must be an integer >= 1; got 0"),
        ("downsample", 6, r"model\.downsample must be a power of two \(2, 4, 8, 16\.\.\.\); got 6"),
        ("sd_dropout", 1.5, r"model\.sd_dropout must be a number in \[0, 1\]; got 1\.5"),
        ("heads", 3, r"model\.d_model \(64\) must be a multiple of model\.heads \(3\)"),
    ]:
        with pytest.raises(ConfigError, match=f"^{message}") as info:
            ModelConfig(**{field: value})
        assert info.value.key == ("model.d_model" if field == "heads" else f"model.{field}")
    with pytest.raises(ConfigError, match=r"^model\.observed\.range_ahead_m must be a number >= 0; got -1\.0"):
        ObservedConfig(range_ahead_m=-1.0)
    assert ModelConfig().uses_sd and not TINY.replace(fusion="none").uses_sd


def test_other_downsample_factors_work():
    for downsample in (2, 4, 16):
        for variant in VARIANTS:
            cfg = TINY.replace(downsample=downsample, variant=variant, bev_source="cached")
            out = build_model(cfg, SMALL)(make_batch(SMALL, cfg))
            assert out["seg"].shape == (2, 4, *SMALL.shape)


def test_bench_returns_the_contract_keys():
    torch.set_num_threads(3)  # (the one_thread fixture restores the suite's count after the test)
    result = bench(TINY.replace(fusion="cross-attn"), SMALL, batch_size=1, threads=1, repeats=2, warmup=1)
    for key in ("ms_per_forward", "params", "train_step_ms", "peak_mem_mb", "fusion", "variant", "device"):
        assert key in result
    assert result["ms_per_forward"] > 0 and result["train_step_ms"] > 0
    assert result["params"] == build_model(TINY, SMALL).post_bev_parameters()
    assert result["range_m"] == [19.2, 9.6] and result["resolution"] == 0.3 and result["batch_size"] == 1
    assert result["threads"] == 1  # bench ran on the threads it was given ...
    assert torch.get_num_threads() == 3  # ... and restored the caller's count


def test_forward_compiles_as_one_graph():
    """torch.compile-friendly: dynamo traces the whole forward (no .item(), no data-dependent branches)."""
    import torch._dynamo

    cfg = TINY.replace(variant="fast", fusion="cross-attn", bev_source="observed", sd_dropout=0.3)
    model = build_model(cfg, SMALL).train()
    batch = make_batch(SMALL, cfg)
    torch._dynamo.reset()
    compiled = torch.compile(model, fullgraph=True, backend="eager")
    out = compiled(batch)
    model.set_epoch(2)  # the epoch is a buffer: no recompilation, new draws
    again = compiled(batch)
    assert out["seg"].shape == again["seg"].shape == (2, 4, *SMALL.shape)
    assert not torch.equal(out["observation"], again["observation"])


def test_fast_concat_stem_equals_one_conv_over_the_concatenation():
    """The fast variant's split stem is the same function as a stem conv over [BEV, SD]."""
    import torch.nn.functional as F

    cfg = TINY.replace(fusion="concat", bev_source="cached", sd_channels=2)
    post = build_model(cfg, SMALL).post_bev
    batch = make_batch(SMALL, cfg)
    conv = post.decoder.stem[0]
    with torch.no_grad():
        split = conv(batch["bev"]) + post.sd_stem(batch["sd"])
        weight = torch.cat([conv.weight, post.sd_stem.weight], dim=1)
        joint = F.conv2d(torch.cat([batch["bev"], batch["sd"]], dim=1), weight, None, 2, 1)
    assert torch.allclose(split, joint, atol=1e-5)


def test_strided_pointwise_conv_equals_a_strided_1x1_conv():
    from pmapnet.models.decoder import StridedPointwiseConv

    torch.manual_seed(0)
    ours = StridedPointwiseConv(8, 16, 2)
    plain = torch.nn.Conv2d(8, 16, 1, 2, bias=False)
    plain.load_state_dict(ours.state_dict())
    assert set(ours.state_dict()) == set(plain.state_dict())
    for shape in ((2, 8, 33, 64), (1, 8, 32, 65)):
        x = torch.randn(shape)
        torch.testing.assert_close(ours(x), plain(x), rtol=0, atol=1e-6)


def test_narrow_fast_decoder_trains_channels_last_at_full_size():
    """torch 2.13 CPU: a channels-last 1×1 stride-2 conv backward with 2 <= c_in < 16 corrupts the heap at
    100 × 200 px; the fast variant's ResNet projections (decoder_width 8) must not hit it. In a subprocess,
    so that a regression fails this test instead of killing the suite."""
    import subprocess
    import sys

    code = (
        "import torch\n"
        "from pmapnet.models.decoder import FastDecoder\n"
        "torch.manual_seed(0)\n"
        "d = FastDecoder(8, 8, 1, (4, 16, 37)).to(memory_format=torch.channels_last)\n"
        "x = torch.randn(2, 8, 200, 400).contiguous(memory_format=torch.channels_last)\n"
        "for _ in range(2):\n"
        "    sum(o.mean() for o in d(x)).backward()\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-500:]
