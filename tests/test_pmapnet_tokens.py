"""SD polyline tokens in pmapnet (model.sd_input tokens / both): the token encoder, the padding mask, SD
dropout, batching, the dataset's SD input modes, training and evaluation on a cache built with
``sdprior cache --sd-vectors``, the one-line refusals, and the far-seeing benchmark's paired interval."""

from __future__ import annotations

import importlib.util
import math
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import REPO, assert_one_line_error, quiet_train, run_pmapnet, tiny  # noqa: E402

from pmapnet.bench import bench, synthetic_tokens  # noqa: E402
from pmapnet.config import TINY, ModelConfig  # noqa: E402
from pmapnet.data import MapDataset, SDInput, collate_batch  # noqa: E402
from pmapnet.data.tokens import pad_tokens, token_item  # noqa: E402
from pmapnet.errors import ConfigError, DataError  # noqa: E402
from pmapnet.models import build_model  # noqa: E402
from pmapnet.models.sd_tokens import TokenEncoder, token_vocab_sizes  # noqa: E402
from sdprior.grid import EgoGrid, PoseNoise  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

GRID = EgoGrid(24.0, 12.0, 0.3)  # the tiny caches' grid: 40 x 80 px
VOCAB = token_vocab_sizes()


def _model(sd_input: str, seed: int = 0, **changes):
    torch.manual_seed(seed)
    cfg = replace(TINY, fusion="cross-attn", sd_input=sd_input, token_layers=1, **changes)
    return build_model(cfg, GRID)


def _batch(n_tokens: int = 5, batch: int = 2, seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    tokens = synthetic_tokens(batch, n_tokens, GRID, VOCAB, torch.device("cpu"))
    sd = (torch.rand(batch, 1, *GRID.shape, generator=gen) > 0.9).float()
    return {"gt": torch.zeros(batch, 3, *GRID.shape), "index": torch.arange(batch), "sd": sd, **tokens}


def _pad(batch: dict, extra: int, seed: int = 1) -> dict:
    """``batch`` with ``extra`` padded tokens appended: garbage points and attributes, mask False."""
    gen = torch.Generator().manual_seed(seed)
    b, _, k, _ = batch["sd_points"].shape
    junk_points = torch.randn(b, extra, k, 2, generator=gen) * 20
    junk_attr = torch.stack([torch.randint(0, v, (b, extra), generator=gen) for v in VOCAB], dim=-1)
    return {
        **batch,
        "sd_points": torch.cat([batch["sd_points"], junk_points], dim=1),
        "sd_attributes": torch.cat([batch["sd_attributes"], junk_attr], dim=1),
        "sd_mask": torch.cat([batch["sd_mask"], torch.zeros(b, extra, dtype=torch.bool)], dim=1),
    }


# -- the encoder and the fusion -------------------------------------------------------------------------


def test_token_encoder_shapes_and_zero_at_masked_tokens():
    enc = TokenEncoder(16, VOCAB, layers=2, heads=2, ffn=32)
    batch = _pad(_batch(6), 2)
    batch["sd_mask"][1, :] = False  # a sample without any token
    feats, pos = enc(batch["sd_points"], batch["sd_attributes"], batch["sd_mask"], GRID.range_m)
    assert feats.shape == (2, 8, 16) and pos.shape == (2, 8, 16)
    assert torch.isfinite(feats).all() and torch.isfinite(pos).all()
    assert feats[0, :6].abs().sum(dim=-1).gt(0).all()
    assert feats[0, 6:].abs().max() == 0 and feats[1].abs().max() == 0 and pos[0, 6:].abs().max() == 0


def test_token_key_position_is_the_grid_encoding_at_the_token_centre():
    """A token centred on a grid cell's centre gets that cell's query encoding (same frame as the BEV)."""
    from pmapnet.models.fusion.blocks import SineEmbedding
    from pmapnet.models.sd_tokens import key_positions

    h, w, d = 5, 10, 16
    grid = EgoGrid(20.0, 10.0, 2.0)  # 5 x 10 cells of 2 m
    row, col = 2, 7
    # DETR's grid encoding puts cell (row, col) at ((row + 1) / h, (col + 1) / w) of the patch
    x = (col + 1) / w * grid.range_x - grid.range_x / 2
    y = (row + 1) / h * grid.range_y - grid.range_y / 2
    points = torch.tensor([[[[x - 1.0, y], [x + 1.0, y]]]])
    pos = key_positions(points, torch.ones(1, 1, dtype=torch.bool), grid.range_m, d)
    grid_pos = SineEmbedding(d // 2)(h, w)[0, :, row, col]
    torch.testing.assert_close(pos[0, 0], grid_pos, atol=1e-4, rtol=0)


@pytest.mark.parametrize("sd_input", ["tokens", "both"])
def test_a_padded_token_changes_nothing(sd_input):
    model = _model(sd_input).eval()
    batch = _batch(5)
    with torch.no_grad():
        plain = model(batch)["seg"]
        padded = model(_pad(batch, 7))["seg"]
        empty = _pad({**batch, "sd_mask": torch.zeros_like(batch["sd_mask"])}, 3)
        none_a, none_b = model(empty)["seg"], model({**empty, **_pad(empty, 4)})["seg"]
    torch.testing.assert_close(padded, plain, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(none_b, none_a, atol=1e-5, rtol=1e-5)
    assert torch.isfinite(none_a).all()
    assert (plain - none_a).abs().max() > 1e-4  # the tokens do reach the output


def test_gradients_reach_the_attribute_embeddings_and_the_point_mlp():
    from pmapnet.losses import PMapNetLoss

    model = _model("tokens").train()
    batch = _batch(5)
    batch["gt"][:, 0, 10:14] = 1.0
    batch["instances"] = batch["gt"].to(torch.int64)
    batch["directions"] = torch.zeros(2, TINY.n_direction, *GRID.shape)
    batch["directions"][:, 0] = 1.0
    total, _ = PMapNetLoss()(model(batch), batch)
    total.backward()
    enc = model.post_bev.token_encoder
    for emb in enc.embeddings:
        assert emb.weight.grad is not None and emb.weight.grad.abs().sum() > 0
    assert enc.point_mlp[0].weight.grad.abs().sum() > 0
    assert model.post_bev.null_token.grad is not None


def test_geometry_only_has_no_attribute_embeddings_and_ignores_attributes():
    model = _model("tokens", token_attributes=False).eval()
    assert model.post_bev.token_encoder.embeddings is None
    batch = _batch(5)
    other = {**batch, "sd_attributes": torch.zeros_like(batch["sd_attributes"])}
    with torch.no_grad():
        torch.testing.assert_close(model(other)["seg"], model(batch)["seg"])


def test_sd_dropout_masks_every_token_of_a_dropped_sample():
    model = _model("tokens", sd_dropout=1.0).train()
    model.post_bev.attention.eval()  # no dropout noise in the comparison
    batch = _batch(5)
    torch.manual_seed(0)
    dropped = model(batch)["seg"]
    model.cfg = replace(model.cfg, sd_dropout=0.0)
    torch.manual_seed(0)
    masked = model({**batch, "sd_mask": torch.zeros_like(batch["sd_mask"])})["seg"]
    torch.testing.assert_close(dropped, masked)


def test_the_raster_default_has_no_token_modules():
    model = build_model(replace(TINY, fusion="cross-attn"), GRID)
    names = {n.split(".")[1] for n, _ in model.post_bev.named_parameters(prefix="post_bev")}
    assert "token_encoder" not in names and "null_token" not in names and "sd_encoder" in names
    assert "sd_encoder" not in {n.split(".")[0] for n, _ in _model("tokens").post_bev.named_parameters()}


# -- refusals -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fusion", ["concat", "cnn-concat", "none"])
def test_tokens_with_a_raster_only_fusion_is_a_one_line_config_error(fusion):
    with pytest.raises(ConfigError) as info:
        ModelConfig(fusion=fusion, sd_input="tokens")
    assert "\n" not in str(info.value) and "cross-attn" in str(info.value) and "model.sd_input" in str(info.value)
    with pytest.raises(ConfigError):
        ModelConfig(sd_input="vectors")


def test_train_cli_tokens_with_concat_and_cache_without_vectors_refused(caches, capsys, tmp_path):
    common = ["train", "--train-cache", caches.train, "--val-cache", caches.val, "--max-steps", 1]
    status, _, err = run_pmapnet(capsys, *common, "--fusion", "concat", "--sd-input", "tokens", "--out", tmp_path / "a")
    assert_one_line_error(status, err, "--sd-input", "cross-attn", prog="pmapnet")
    status, _, err = run_pmapnet(capsys, *common, "--sd-input", "tokens", "--out", tmp_path / "b")
    assert_one_line_error(status, err, "no SD vectors", "--sd-vectors", prog="pmapnet")
    assert not (tmp_path / "b" / "checkpoint.pt").exists()


def test_dataset_refuses_a_cache_without_vectors(caches):
    with pytest.raises(DataError, match="--sd-vectors"):
        MapDataset(caches.val, role="validation", tokens=True)


def test_bad_token_arrays_are_one_line_errors():
    from pmapnet.data.tokens import check_tokens

    good = {"sd_points": np.zeros((3, 11, 2), np.float32), "sd_attributes": np.zeros((3, 7), np.int64),
            "sd_mask": np.ones(3, bool)}  # fmt: skip
    with pytest.raises(DataError, match="outside the vocabularies"):
        check_tokens({**good, "sd_attributes": np.full((3, 7), 99)}, "x", VOCAB)
    with pytest.raises(DataError, match=r"\(P, K, 2\)"):
        check_tokens({**good, "sd_points": np.zeros((3, 11, 3), np.float32)}, "x", VOCAB)
    with pytest.raises(DataError, match="not all finite"):
        check_tokens({**good, "sd_points": np.full((3, 11, 2), np.nan, np.float32)}, "x", VOCAB)


# -- data: SD input modes and batching ----------------------------------------------------------------


def _arrays(p: int = 4, cap: int = 6) -> dict:
    rng = np.random.default_rng(0)
    mask = np.zeros(cap, bool)
    mask[:p] = True
    points = np.zeros((cap, 11, 2), np.float32)
    points[:p] = rng.normal(0, 5, (p, 11, 2))
    attributes = np.zeros((cap, len(VOCAB)), np.int64)
    attributes[:p] = 1
    return {"sd_points": points, "sd_attributes": attributes, "sd_mask": mask}


@pytest.fixture(scope="module")
def vector_caches(caches, tmp_path_factory):
    """Copies of the tiny train / val caches (same poses, store and grid) built with ``--sd-vectors``."""
    from conftest import AV2_LOG, TINY_RANGE, TINY_RES, _sdprior

    root = tmp_path_factory.mktemp("vector-caches")
    common = ["--sdmap", caches.store, "--hdmap", AV2_LOG, "--range", TINY_RANGE, "--res", TINY_RES, "--instances",
              "--directions", "--sd-vectors", "--sd-tokens-cap", 32]  # fmt: skip
    for name in ("train", "val"):
        _sdprior("cache", "--poses", caches.root / f"{name}.csv", *common, "--out", root / name)
    return root


def test_dataset_tokens_follow_the_sd_input_mode(vector_caches):
    from sdprior.cache import CacheDataset

    cache = CacheDataset(vector_caches / "val")
    i = 3
    cached = MapDataset(vector_caches / "val", role="validation", tokens=True, token_vocab=VOCAB)[i]
    stored = cache.read_sd_tokens(i)
    assert cached["sd_mask"].any() and torch.equal(cached["sd_mask"], torch.from_numpy(stored.mask))
    torch.testing.assert_close(cached["sd_points"], torch.from_numpy(stored.points))
    assert torch.equal(cached["sd_attributes"], torch.from_numpy(stored.attributes))
    none = MapDataset(vector_caches / "val", SDInput("none"), role="validation", tokens=True)[i]
    assert not none["sd_mask"].any() and none["sd_points"].abs().max() == 0 and none["sd"].abs().max() == 0
    shift = (1.5, -1.0, 2.0)
    shifted = MapDataset(vector_caches / "val", SDInput("shifted", shift=shift), role="validation", tokens=True)[i]
    expected = cache.read_sd_tokens(i, shift)
    torch.testing.assert_close(shifted["sd_points"], torch.from_numpy(expected.points))
    noisy_ds = MapDataset(vector_caches / "val", SDInput("noise", 2.0, 3.0, seed=4), role="validation", tokens=True)
    offset = PoseNoise(2.0, 3.0, 4 + 1).offsets([int(cache[i]["index"])])[0]
    torch.testing.assert_close(noisy_ds[(1, i)]["sd_points"], torch.from_numpy(cache.read_sd_tokens(i, offset).points))


@pytest.mark.parametrize("sd_input", ["tokens", "both"])
def test_train_two_steps_then_eval_sd_none_and_shifted(vector_caches, capsys, tmp_path, sd_input):
    import json

    out = tmp_path / "run"
    cfg = tiny(**{"model.sd_input": sd_input, "model.token_layers": 1, "train.max_steps": 2, "train.batch_size": 2})
    quiet_train(vector_caches / "train", vector_caches / "val", out, config=cfg)
    from pmapnet.config import load_config

    recorded = load_config(out / "config.toml").model
    assert recorded.sd_input == sd_input
    assert recorded.token_vocab == VOCAB  # sdprior's vocabulary sizes, recorded when the run starts
    results = {}
    for mode, extra in (("cached", []), ("none", []), ("shifted", ["--shift-m", "2,0"])):
        status, text, err = run_pmapnet(capsys, "eval", "--run", out, "--cache", vector_caches / "val", "--sd", mode,
                                        *extra, "--json", "--fps-runs", 0, "--no-ap")  # fmt: skip
        assert status == 0, err
        results[mode] = json.loads(text)
    assert results["none"]["sd_mode"] == "none" and results["shifted"]["sd_mode"] == "shifted"
    assert all(0.0 <= r["miou"] <= 1.0 for r in results.values())
    status, _, err = run_pmapnet(capsys, "export", "--run", out, "--out", tmp_path / "model.pt2")
    assert_one_line_error(status, err, "polyline tokens", "raster", prog="pmapnet")
    assert not (tmp_path / "model.pt2").exists()


def test_collate_pads_tokens_to_the_batch_largest_real_count():
    a, b = token_item(_arrays(4), "cached"), token_item(_arrays(2), "cached")
    b["sd_mask"] = torch.tensor([False, True, False, True, False, False])  # real tokens not first
    batch = collate_batch([{"index": torch.tensor(0), **a}, {"index": torch.tensor(1), **b}])
    assert batch["sd_points"].shape == (2, 4, 11, 2) and batch["sd_attributes"].shape == (2, 4, len(VOCAB))
    assert batch["sd_mask"].tolist() == [[True] * 4, [True, True, False, False]]
    assert torch.equal(batch["sd_points"][1, :2], b["sd_points"][[1, 3]])
    assert batch["sd_points"][1, 2:].abs().max() == 0
    assert pad_tokens([token_item(_arrays(0), "cached")])["sd_points"].shape == (1, 0, 11, 2)


# -- bench ----------------------------------------------------------------------------------------------


def test_bench_times_the_token_path():
    cfg = replace(TINY, fusion="cross-attn", sd_input="both", token_vocab=VOCAB)
    result = bench(cfg, GRID, repeats=1, warmup=0, train_repeats=1, tokens=20)
    assert result["sd_input"] == "both" and result["tokens"] == 20 and result["ms_per_forward"] > 0


# -- the far-seeing benchmark's paired interval ---------------------------------------------------------


def _far_seeing():
    spec = importlib.util.spec_from_file_location("far_seeing", REPO / "benchmarks" / "far_seeing.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_paired_interval_on_known_numbers():
    fs = _far_seeing()
    mean, lo, hi = fs.paired_interval([0.01, 0.03, 0.02])
    half = 4.302652729911275 * 0.01 / math.sqrt(3)  # t(0.975, 2 df) x sd / sqrt(n)
    assert mean == pytest.approx(0.02) and lo == pytest.approx(0.02 - half) and hi == pytest.approx(0.02 + half)
    assert fs.verdict(lo, hi) == "no difference shown"
    mean, lo, hi = fs.paired_interval([0.05, 0.06, 0.04, 0.05])
    assert lo > 0 and fs.verdict(lo, hi) == "better"
    assert fs.verdict(*fs.paired_interval([-0.05, -0.06, -0.04])[1:]) == "worse"
    assert fs.paired_interval([0.3])[1:] == (-math.inf, math.inf)
    with pytest.raises(ValueError):
        fs.paired_interval([])
