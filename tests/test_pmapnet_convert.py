"""``pmapnet import-checkpoint``: checkpoints of the original P-MapNet (jike5/P-MapNet) as pmapnet runs.

No network and no P-MapNet code here: the checkpoints are built from P-MapNet's OWN state-dict key lists
(``fixtures/pmapnet/*.json``: names, shapes, dtypes, written by ``fixtures/pmapnet/make_pmapnet_keys.py``
from its model classes at commit b8b4cf2), filled with seeded random values and saved with
``torch.save`` as P-MapNet's train.py saves them (from ``nn.DataParallel``: ``module.`` names, or without).

Which sizes: ``pmapnet_sd_keys.json`` is ``PMapNet_SD`` at P-MapNet's real sizes (C+L, 192 channels, 120 m
config). Its post-BEV part does not depend on the grid (convolutions, attention), so it is imported as it
is onto the tiny caches' 40 x 80 px grid with OUR DEFAULT [model] (P-MapNet's sizes): the smallest
configuration consistent with P-MapNet's shapes is P-MapNet's own, and at 40 x 80 px its 11.6 M-parameter
model evaluates in a few seconds. Only the camera view transformer depends on the grid (65 M values at
120 m): it is reported, never imported, so its tensors are stored as one value expanded to the shape
(``torch.save`` keeps the 1-element storage). The MAE head's ``pos_embed`` does depend on the grid and
``vit_base_patch8`` is 116 M parameters, so the refinement's end-to-end test uses
``pmapnet_hd_small_keys.json``: ``PMapNet_HD`` on the 40 x 80 px canvas with P-MapNet's own
``MapVisionTransformer`` at a small ViT size (same class, same names). The real-size HD list is checked
on shapes alone (models on the meta device: no memory, no time).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from conftest import TINY_RANGE, TINY_RES, assert_no_leftovers, assert_one_line_error, run_pmapnet  # noqa: E402

from pmapnet import convert  # noqa: E402
from pmapnet.config import RunConfig, read_toml  # noqa: E402
from pmapnet.errors import ConfigError, RunError  # noqa: E402
from pmapnet.runs.kinds import KINDS, open_run, sd_weights  # noqa: E402
from sdprior.grid import EgoGrid  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "pmapnet"
COMMIT = "b8b4cf2295ee75826046eef9cfa12b107fb43619"
#: P-MapNet's parts that pmapnet does not have (reported, not imported)
REPORTED = ("camencode.", "view_fusion.", "pp.")
#: what P-MapNet's forward never reads (timm's own patch embedding and classifier, the class token)
UNUSED = ("mae_head.patch_embed.", "mae_head.head.", "mae_head.cls_token")
TINY_GRID = EgoGrid.make((24.0, 12.0), 0.3)

#: one hand-written example per row of the mapping table (P-MapNet's name -> ours), SD model
SD_SPOTS = {
    "conv_osm.0.weight": "post_bev.sd_encoder.0.weight",
    "conv_osm.2.bias": "post_bev.sd_encoder.2.bias",
    "conv_osm.5.running_var": "post_bev.sd_encoder.5.running_var",
    "conv_bev.4.weight": "post_bev.bev_encoder.4.weight",
    "conv_bev.5.num_batches_tracked": "post_bev.bev_encoder.5.num_batches_tracked",
    "input_proj.bias": "post_bev.input_proj.bias",
    "sdmap_crossattn.layers.0.self_attn.in_proj_weight": "post_bev.attention.layers.0.self_attn.in_proj_weight",
    "sdmap_crossattn.layers.1.multihead_attn.in_proj_bias": "post_bev.attention.layers.1.cross_attn.in_proj_bias",
    "sdmap_crossattn.layers.1.multihead_attn.out_proj.weight": "post_bev.attention.layers.1.cross_attn.out_proj.weight",
    "sdmap_crossattn.layers.1.linear1.weight": "post_bev.attention.layers.1.linear1.weight",
    "sdmap_crossattn.layers.0.linear2.bias": "post_bev.attention.layers.0.linear2.bias",
    "sdmap_crossattn.layers.0.norm1.weight": "post_bev.attention.layers.0.norm1.weight",
    "sdmap_crossattn.layers.1.norm2.bias": "post_bev.attention.layers.1.norm2.bias",
    "sdmap_crossattn.layers.1.norm3.weight": "post_bev.attention.layers.1.norm3.weight",
    "sdmap_crossattn.norm.bias": "post_bev.attention.norm.bias",
    "conv_up.0.weight": "post_bev.up.0.weight",
    "conv_up.4.weight": "post_bev.up.4.weight",
    "conv_up.5.running_mean": "post_bev.up.5.running_mean",
    "bevencode.conv1.weight": "post_bev.decoder.stem.0.weight",
    "bevencode.bn1.running_mean": "post_bev.decoder.stem.1.running_mean",
    "bevencode.layer1.1.conv2.weight": "post_bev.decoder.trunk.layer1.1.conv2.weight",
    "bevencode.layer2.0.downsample.0.weight": "post_bev.decoder.trunk.layer2.0.downsample.0.weight",
    "bevencode.layer3.1.bn2.weight": "post_bev.decoder.trunk.layer3.1.bn2.weight",
    "bevencode.up1.conv.0.weight": "post_bev.decoder.heads.0.up1.conv.0.0.weight",
    "bevencode.up1.conv.1.bias": "post_bev.decoder.heads.0.up1.conv.0.1.bias",
    "bevencode.up1.conv.3.weight": "post_bev.decoder.heads.0.up1.conv.1.0.weight",
    "bevencode.up1.conv.4.running_var": "post_bev.decoder.heads.0.up1.conv.1.1.running_var",
    "bevencode.up2.1.weight": "post_bev.decoder.heads.0.conv.0.weight",
    "bevencode.up2.2.weight": "post_bev.decoder.heads.0.conv.1.weight",
    "bevencode.up2.4.bias": "post_bev.decoder.heads.0.out.bias",
    "bevencode.up1_embedded.conv.0.weight": "post_bev.decoder.heads.1.up1.conv.0.0.weight",
    "bevencode.up1_embedded.conv.4.running_var": "post_bev.decoder.heads.1.up1.conv.1.1.running_var",
    "bevencode.up2_embedded.2.bias": "post_bev.decoder.heads.1.conv.1.bias",
    "bevencode.up2_embedded.4.weight": "post_bev.decoder.heads.1.out.weight",
    "bevencode.up1_direction.conv.0.weight": "post_bev.decoder.heads.2.up1.conv.0.0.weight",
    "bevencode.up1_direction.conv.3.weight": "post_bev.decoder.heads.2.up1.conv.1.0.weight",
    "bevencode.up2_direction.1.weight": "post_bev.decoder.heads.2.conv.0.weight",
    "bevencode.up2_direction.4.weight": "post_bev.decoder.heads.2.out.weight",
}
#: the MAE head's rows (PMapNet_HD's mae_head -> a refine run's mae); pos_embed is checked on its own
MAE_SPOTS = {
    "mae_head.map_patch_embed.proj.weight": "mae.patch_embed.weight",
    "mae_head.map_patch_embed.proj.bias": "mae.patch_embed.bias",
    "mae_head.blocks.0.norm1.weight": "mae.blocks.0.norm1.weight",
    "mae_head.blocks.1.attn.qkv.weight": "mae.blocks.1.attn.qkv.weight",
    "mae_head.blocks.1.attn.qkv.bias": "mae.blocks.1.attn.qkv.bias",
    "mae_head.blocks.0.attn.proj.weight": "mae.blocks.0.attn.proj.weight",
    "mae_head.blocks.1.norm2.bias": "mae.blocks.1.norm2.bias",
    "mae_head.blocks.1.mlp.fc1.weight": "mae.blocks.1.mlp.0.weight",
    "mae_head.blocks.0.mlp.fc2.bias": "mae.blocks.0.mlp.3.bias",
    "mae_head.norm.weight": "mae.norm.weight",
    "mae_head.conv_up.0.weight": "mae.up.0.weight",
    "mae_head.conv_up.1.bias": "mae.up.1.bias",
    "mae_head.conv_up.3.conv.weight": "mae.proj.weight",
    "mae_head.conv_up.3.bn.running_mean": "mae.proj_bn.running_mean",
    "mae_head.bev_head.conv1.weight": "mae.decoder.stem.0.weight",
    "mae_head.bev_head.layer3.0.downsample.1.weight": "mae.decoder.trunk.layer3.0.downsample.1.weight",
    "mae_head.bev_head.up1_embedded.conv.3.weight": "mae.decoder.heads.1.up1.conv.1.0.weight",
    "mae_head.bev_head.up2_direction.4.bias": "mae.decoder.heads.2.out.bias",
}

SMALL_MAE = {"vit_dim": 48, "depth": 2, "heads": 12, "mlp_ratio": 2.0}


def key_list(name: str) -> dict:
    return json.loads((FIXTURES / name).read_text())


def fake_state(doc: dict, seed: int = 0, parallel: bool = False) -> dict[str, torch.Tensor]:
    """A P-MapNet state dict: seeded random tensors at the key list's shapes, scaled as trained weights are
    (weights ~ N(0, 1/fan_in), BN variances in [0.5, 1.5], so that a forward stays finite); the reported
    parts: one random value expanded to the shape; counters: distinct random int64."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name, shape, dtype in doc["keys"]:
        if dtype == "int64":
            t = torch.randint(0, 2**40, shape, generator=g, dtype=torch.int64)
        elif name.startswith(REPORTED):
            t = torch.randn(1, generator=g).expand(shape)
        elif name.endswith("running_var"):
            t = torch.rand(shape, generator=g) + 0.5
        elif len(shape) >= 2:
            fan_in = max(1, torch.Size(shape).numel() // shape[0])
            t = torch.randn(shape, generator=g) / fan_in**0.5
        else:
            t = 0.1 * torch.randn(shape, generator=g)
        out[("module." if parallel else "") + name] = t
    return out


def save(state: dict, path: Path) -> Path:
    torch.save(state, path)
    return path


def write_config(path: Path, model: str = 'bev_source = "observed"', extra: str = "", grid: bool = True) -> Path:
    data = f"[data]\nrange_m = [{TINY_RANGE.replace('x', '.0, ')}.0]\nresolution = {TINY_RES}\n" if grid else ""
    path.write_text(f"[model]\n{model}\n\n{data}\n[train]\nbatch_size = 4\n{extra}")
    return path


def fingerprint(t: torch.Tensor) -> tuple:
    return tuple(t.reshape(-1)[:4].tolist())


def check_values(run_dir: Path, source: dict[str, torch.Tensor], spots: dict[str, str], prefix: str = "") -> set[str]:
    """The run's weights: each spot check carries its P-MapNet tensor, and every key of ours (but the
    fresh BEV source's) carries exactly one distinct source tensor of the same shape and leaf name.
    Returns the source keys that were found."""
    model = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True)["model"]
    for theirs, ours in spots.items():
        assert torch.equal(model[prefix + ours], source[theirs]), (theirs, ours)
    index = {fingerprint(t): k for k, t in source.items() if not k.startswith(REPORTED)}
    assert len(index) == len([k for k in source if not k.startswith(REPORTED)])  # seeded values are distinct
    found: dict[str, str] = {}
    for ours, t in model.items():
        if ".bev_source." in f".{ours}":
            continue
        theirs = index.get(fingerprint(t))
        assert theirs is not None, ours
        assert theirs not in found.values(), (theirs, ours)
        assert ours.rsplit(".", 1)[-1] == theirs.rsplit(".", 1)[-1], (theirs, ours)
        expected = source[theirs][:, :-1] if theirs.endswith("pos_embed") else source[theirs]
        assert torch.equal(t, expected), (theirs, ours)
        found[ours] = theirs
    return set(found.values())


@pytest.fixture(scope="module")
def sd_doc():
    return key_list("pmapnet_sd_keys.json")


@pytest.fixture(scope="module")
def hd_small_doc():
    return key_list("pmapnet_hd_small_keys.json")


@pytest.fixture(scope="module")
def sd_state(sd_doc):
    return fake_state(sd_doc, seed=1)


@pytest.fixture(scope="module")
def sd_pth(sd_state, tmp_path_factory):
    """A PMapNet_SD checkpoint as P-MapNet's train.py saves it (from nn.DataParallel)."""
    return save({f"module.{k}": v for k, v in sd_state.items()}, tmp_path_factory.mktemp("pmapnet") / "sd_120m.pth")


# -- the fixtures are P-MapNet's -----------------------------------------------------------------------


def test_the_key_lists_are_p_mapnets_at_the_commit_read():
    for name, model, n in (
        ("pmapnet_sd_keys.json", "PMapNet_SD", 702),
        ("pmapnet_sd_cam_keys.json", "PMapNet_SD", 616),
        ("pmapnet_hd_keys.json", "PMapNet_HD", 1016),
        ("pmapnet_hd_small_keys.json", "PMapNet_HD", 896),
    ):
        doc = key_list(name)
        assert (doc["commit"], doc["model"], len(doc["keys"])) == (COMMIT, model, n)
        assert "timm 0.9.12" in doc["built_with"]
    names = {k: s for k, s, _ in key_list("pmapnet_hd_keys.json")["keys"]}
    assert names["sdmap_crossattn.layers.1.multihead_attn.in_proj_weight"] == [192, 64]
    assert names["conv_bev.0.weight"] == [192, 192, 4, 4]
    assert names["mae_head.pos_embed"] == [1, 1251, 768]  # timm's 1,250 patch positions + the class token's


# -- the mapping at P-MapNet's real sizes (shapes only) -------------------------------------------------


@pytest.mark.parametrize(
    ("fixture", "kind", "mapped", "parameters"),
    [
        ("pmapnet_sd_keys.json", "sd", 220, 11_628_505),  # P-MapNet's post-BEV SD model (MODEL_REFERENCE.md)
        ("pmapnet_sd_cam_keys.json", "sd", 220, 8_465_369),  # its camera-only model (64 BEV channels)
        ("pmapnet_hd_keys.json", "refine", 529, 11_628_505 + 115_739_705),
        ("pmapnet_hd_keys.json", "sd", 220, 11_628_505),
        ("pmapnet_hd_keys.json", "mae-pretrain", 309, 115_739_705),  # vit_base_patch8 less its unused 967,912
    ],
)
def test_every_key_of_the_reference_model_has_one_p_mapnet_key_at_its_real_sizes(fixture, kind, mapped, parameters):
    doc = key_list(fixture)
    source = {k: tuple(s) for k, s, _ in doc["keys"]}
    layout = convert.detect(source)
    rules, parts = convert.tables(kind, layout)
    channels = 64 if "cam" in fixture else 192
    cfg = RunConfig().override(
        {
            "model.bev_source": "cached",
            "model.bev_channels": channels,
            "refine.mae_run": "x" if kind == "refine" else "",
        }
    )
    with torch.device("meta"):
        model = KINDS[kind].build(cfg, EgoGrid.make((120.0, 60.0), 0.3))
    target = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    plan = convert.plan(source, target, rules, parts)
    assert plan.mapped_keys == len(target) == mapped and plan.source_keys == len(source)
    params = {n for n, _ in model.named_parameters()}
    assert sum(convert._numel(target[k]) for k in plan.pairs if k in params) == parameters
    reported = {c.name: c for c in plan.not_imported}
    camera = reported["camera encoder"]
    assert (camera.keys, camera.prefixes) == (396, ["camencode.", "view_fusion."])
    if "cam" in fixture:
        assert "LiDAR encoder" not in reported  # pmapnet_sd_cam has no PointPillars
    else:
        lidar = reported["LiDAR encoder"]
        assert (lidar.keys, lidar.values) == (86, 4_044_366)  # MODEL_REFERENCE.md: PointPillarEncoder 4.04 M
    if kind != "sd" and layout.mae_prefix is not None:
        assert (reported["unused"].keys, reported["unused"].values) == (5, 967_912)  # and the last pos_embed row
    if fixture == "pmapnet_hd_keys.json" and kind == "sd":
        assert reported["HD prior"].keys == 314  # the whole mae_head, its unused parts included
    if kind == "mae-pretrain":
        assert reported["SD-prior model"].keys == 220
    assert plan.mapped_keys + sum(c.keys for c in plan.not_imported) == len(source)  # nothing dropped silently


@pytest.mark.parametrize(
    ("fixture", "bev", "channels", "mapped"),
    [
        ("pmapnet_sd_cam_keys.json", "camera", 64, 220 + 388),  # camera only
        ("pmapnet_sd_keys.json", "camera+lidar", 192, 220 + 388 + 86),  # C+L
    ],
)
def test_p_mapnets_sensor_encoders_map_onto_ours_at_their_real_sizes(fixture, bev, channels, mapped):
    """With a camera (and LiDAR) BEV source every key of P-MapNet's checkpoint is imported but for the
    EfficientNet classifier head it never runs (8 keys); on the meta device (no memory, no time)."""
    doc = key_list(fixture)
    source = {k: tuple(s) for k, s, _ in doc["keys"]}
    rules, parts = convert.tables(
        "sd", convert.detect(source), "x", convert.lidar_prefix(bev), convert.camera_prefix(bev)
    )
    cfg = RunConfig().override({"model.bev_source": bev, "model.bev_channels": channels})
    with torch.device("meta"):
        model = KINDS["sd"].build(cfg, EgoGrid.make((120.0, 60.0), 0.3))
    target = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    plan = convert.plan(source, target, rules, parts)
    assert plan.mapped_keys == len(target) == mapped
    assert [(c.name, c.keys) for c in plan.not_imported] == [("unused camera head", 8)]
    assert plan.mapped_keys + 8 == len(source) and not plan.fresh
    pairs = plan.pairs
    first = "bev_source." if bev == "camera" else "bev_source.parts.0."
    assert pairs[f"{first}view_fusion.hw_mat.5.2.weight"] == ("view_fusion.hw_mat.5.2.weight", "")
    assert pairs[f"{first}camencode.trunk._conv_stem.weight"][0] == "camencode.trunk._conv_stem.weight"
    with pytest.raises(ConfigError, match="'camera' part must come first"):
        convert.camera_prefix("lidar+camera")


def test_the_checkpoints_sizes_are_p_mapnets_configuration():
    state = {k: torch.empty(s, device="meta") for k, s, _ in key_list("pmapnet_hd_keys.json")["keys"]}
    sizes = convert.checkpoint_sizes(state, convert.detect(state))
    defaults = RunConfig().leaves()
    assert sizes == {k: defaults[k] for k in sizes}  # our defaults are P-MapNet's sizes
    assert {"model.bev_channels", "model.layers", "model.downsample", "mae.vit_dim", "mae.depth"} <= set(sizes)


# -- end to end: import, check the values, evaluate -----------------------------------------------------


def test_an_sd_checkpoint_becomes_an_sd_run_that_evaluates(sd_pth, sd_state, caches, tmp_path, capsys):
    config = write_config(tmp_path / "pmapnet.toml")
    out = tmp_path / "imported"
    status, stdout, err = run_pmapnet(capsys, "import-checkpoint", sd_pth, "--config", config, "--out", out)
    assert status == 0, err
    lines = stdout.splitlines()
    assert lines[0].startswith("not imported: camera encoder (camencode.*, view_fusion.*): 396 keys, ")
    assert lines[1].startswith("not imported: LiDAR encoder (pp.*): 86 keys, 4,044,366 values")
    assert lines[2].startswith("initialised fresh: BEV source (bev_source.*): ")
    assert len(lines) == 4 and "'sd' run imported from P-MapNet's PMapNet_SD: 220 of 702 keys mapped" in lines[3]
    assert "model.bev_source = 'observed'" in lines[3]

    found = check_values(out, sd_state, SD_SPOTS)
    assert len(found) == 220 and all(k.startswith(convert.SD_PREFIXES) for k in found)
    assert {k for k in sd_state if k not in found} == {k for k in sd_state if k.startswith(REPORTED)}

    info = json.loads((out / "run.json").read_text())
    assert info["kind"] == "sd"
    imported = info["inputs"]["imported"]
    assert (imported["model"], imported["data_parallel"], imported["keys"], imported["mapped_keys"]) == (
        "PMapNet_SD",
        True,
        702,
        220,
    )
    assert [(p["part"], p["prefixes"], p["keys"]) for p in imported["not_imported"]] == [
        ("camera encoder", ["camencode.", "view_fusion."], 396),
        ("LiDAR encoder", ["pp."], 86),
    ]
    assert imported["fresh"][0]["prefixes"] == ["bev_source."] and len(imported["sha256"]) == 64
    assert_no_leftovers(tmp_path)

    status, stdout, err = run_pmapnet(
        capsys, "eval", "--run", out, "--cache", caches.val, "--device", "cpu", "--no-ap", "--fps-runs", 0, "--json"
    )
    assert status == 0, err
    result = json.loads(stdout)
    assert result["samples"] == 8 and 0.0 <= result["miou"] <= 1.0


def test_an_hd_checkpoint_becomes_a_refine_run_that_evaluates(hd_small_doc, caches, tmp_path, capsys):
    state = fake_state(hd_small_doc, seed=2)
    pth = save(state, tmp_path / "hd.pth")  # saved without nn.DataParallel this time
    mae = "\n".join(f"{k} = {v}" for k, v in SMALL_MAE.items())
    config = write_config(tmp_path / "hd.toml", extra=f"\n[mae]\n{mae}\n")
    out = tmp_path / "refine"
    status, stdout, err = run_pmapnet(capsys, "import-checkpoint", pth, "--config", config, "--out", out)
    assert status == 0, err
    lines = stdout.splitlines()
    unused = 48 + 12_336 + 49_000 + 48  # class token, timm's patch embedding and classifier, the last pos_embed row
    assert (
        f"not imported: unused (mae_head.cls_token, mae_head.patch_embed.*, mae_head.head.*): 5 keys, {unused:,} values"
        in stdout
    )
    assert "'refine' run imported from P-MapNet's PMapNet_HD: 409 of 896 keys mapped" in lines[-1]

    found = check_values(out, state, {})
    model = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)["model"]
    for theirs, ours in SD_SPOTS.items():
        assert torch.equal(model[f"sd_model.{ours}"], state[theirs]), theirs
    for theirs, ours in MAE_SPOTS.items():
        assert torch.equal(model[ours], state[theirs]), theirs
    assert torch.equal(model["mae.pos_embed"], state["mae_head.pos_embed"][:, :-1])  # P-MapNet adds pos_embed[:, :-1]
    assert len(found) == 409
    assert {k for k in state if k not in found} == {k for k in state if k.startswith(REPORTED + UNUSED)}

    info = json.loads((out / "run.json").read_text())
    assert info["kind"] == "refine" and info["inputs"]["imported"]["data_parallel"] is False
    saved = RunConfig.from_dict(read_toml(out / "config.toml"))
    assert saved.refine.mae_run == str(pth.resolve()) and saved.mae.vit_dim == 48

    status, stdout, err = run_pmapnet(
        capsys, "eval", "--run", out, "--cache", caches.val, "--device", "cpu", "--no-ap", "--fps-runs", 0, "--json"
    )
    assert status == 0, err
    result = json.loads(stdout)
    assert set(result) == {"S", "S+H"} and result["S+H"]["samples"] == 8

    # fine-tuning the refinement from it: 'pmapnet train --refine MAE_RUN --init-sd RUN_DIR' loads its SD model
    fresh = KINDS["sd"].build(saved, TINY_GRID)
    fresh.load_state_dict(sd_weights(open_run(out, "SD run", ("sd", "refine"), TINY_GRID)))


def test_an_hd_checkpoint_gives_its_sd_model_or_its_mae_alone(hd_small_doc, tmp_path):
    state = fake_state(hd_small_doc, seed=3, parallel=True)
    pth = save(state, tmp_path / "hd.pth")
    mae = "\n".join(f"{k} = {v}" for k, v in SMALL_MAE.items())
    config = write_config(tmp_path / "hd.toml", model='bev_source = "cached"', extra=f"\n[mae]\n{mae}\n")
    lines: list[str] = []
    sd = convert.import_checkpoint(pth, tmp_path / "sd", config, kind="sd", log=lines.append)
    assert (sd.kind, sd.plan.mapped_keys, sd.plan.fresh) == ("sd", 220, [])
    assert any(line.startswith("not imported: HD prior (mae_head.*): 194 keys") for line in lines)
    mae = convert.import_checkpoint(pth, tmp_path / "mae", config, kind="mae-pretrain")
    assert (mae.kind, mae.plan.mapped_keys) == ("mae-pretrain", 189)
    assert {c.name for c in mae.plan.not_imported} == {"camera encoder", "LiDAR encoder", "unused", "SD-prior model"}
    model = torch.load(tmp_path / "mae" / "checkpoint.pt", map_location="cpu", weights_only=True)["model"]
    assert torch.equal(model["mae.blocks.1.mlp.0.weight"], state["module.mae_head.blocks.1.mlp.fc1.weight"])
    assert open_run(tmp_path / "mae", "MAE pre-training run", ("mae-pretrain",), TINY_GRID).kind == "mae-pretrain"
    # P-MapNet's MAE pre-training checkpoint (hdmapnet_pretrain: the MapVisionTransformer alone, from DataParallel)
    alone = {f"module.{k[len('module.mae_head.') :]}": v for k, v in state.items() if k.startswith("module.mae_head.")}
    pretrain = convert.import_checkpoint(save(alone, tmp_path / "pretrain.pth"), tmp_path / "pre", config)
    assert (pretrain.kind, pretrain.model, pretrain.plan.mapped_keys) == ("mae-pretrain", "MapVisionTransformer", 189)
    assert [c.name for c in pretrain.plan.not_imported] == ["unused"]
    for kind in ("sd", "refine"):
        with pytest.raises(RunError, match="import it as an 'mae-pretrain' run"):
            convert.import_checkpoint(tmp_path / "pretrain.pth", tmp_path / "x", config, kind=kind)


@pytest.fixture(scope="module")
def lidar_cache(caches, tmp_path_factory) -> Path:
    """A 1-sample cache of the real Argoverse 2 sweep (``--lidar``) on the tiny caches' grid."""
    from cli.sdprior import main

    out = tmp_path_factory.mktemp("lidar") / "cache"
    argv = ["cache", "--sdmap", caches.store, "--av2-root", FIXTURES.parent / "av2_sensor", "--hdmap", "auto",
            "--lidar", "--range", TINY_RANGE, "--res", TINY_RES, "--out", out]  # fmt: skip
    assert main([str(a) for a in argv]) == 0
    return out


def test_p_mapnets_point_pillars_come_in_when_the_bev_source_ends_with_lidar(sd_doc, lidar_cache, tmp_path, capsys):
    """C+L: P-MapNet concatenates camera (64) then LiDAR (128); ``observed+lidar`` takes its ``pp.*`` weights
    (2-D kernels transposed: it convolves the (x, y) grid, we the (y, x) raster) and the run evaluates."""
    state = fake_state(sd_doc, seed=3)
    g = torch.Generator().manual_seed(4)
    for name, t in list(state.items()):
        if name.startswith("pp.") and t.is_floating_point():  # real values, not the reported parts' single value
            state[name] = (
                torch.rand(t.shape, generator=g) + 0.5
                if name.endswith("running_var")
                else t.new_empty(t.shape).normal_(generator=g)
            )
    pth = save(state, tmp_path / "sd_cl.pth")
    config = write_config(tmp_path / "c.toml", model='bev_source = "observed+lidar"')
    out = tmp_path / "imported"
    status, stdout, err = run_pmapnet(capsys, "import-checkpoint", pth, "--config", config, "--out", out)
    assert status == 0, err
    assert "LiDAR encoder" not in stdout and "306 of 702 keys mapped" in stdout
    assert "initialised fresh: BEV source (bev_source.parts.0.*)" in stdout  # the simulated camera stand-in
    model = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)["model"]
    lidar = {k.removeprefix("bev_source.parts.1."): v for k, v in model.items() if k.startswith("bev_source.parts.1.")}
    theirs = {k.removeprefix("pp."): v for k, v in state.items() if k.startswith("pp.")}
    assert len(lidar) == len(theirs) == 86
    for name, t in theirs.items():
        ours = lidar[name if name.startswith("pn.") else f"trunk.{name}"]
        assert torch.equal(ours, t.transpose(2, 3) if t.ndim == 4 else t), name
    status, stdout, err = run_pmapnet(
        capsys, "eval", "--run", out, "--cache", lidar_cache, "--device", "cpu", "--no-ap", "--fps-runs", 0
    )
    assert status == 0, err

    wrong_order = write_config(tmp_path / "c.toml", model='bev_source = "lidar+observed"')
    _refused(capsys, tmp_path, pth, wrong_order, "the 'lidar' part must come last")
    fast = write_config(tmp_path / "c.toml", model='bev_source = "observed+lidar"\n[model.lidar]\nvariant = "fast"')
    _refused(capsys, tmp_path, pth, fast, "need the 'reference' variant")


def test_the_bev_source_is_cached_unless_the_configuration_file_names_one(sd_pth, tmp_path, capsys):
    config = write_config(tmp_path / "c.toml", model="bev_channels = 192")
    status, stdout, err = run_pmapnet(capsys, "import-checkpoint", sd_pth, "--config", config, "--out", tmp_path / "r")
    assert status == 0, err
    assert "initialised fresh" not in stdout and "model.bev_source = 'cached'" in stdout
    assert 'bev_source = "cached"' in (tmp_path / "r" / "config.toml").read_text()


# -- errors: one line, nothing written ------------------------------------------------------------------


def _refused(capsys, tmp_path, pth, config, *fragments, extra=()):
    out = tmp_path / "run"
    status, _, err = run_pmapnet(capsys, "import-checkpoint", pth, "--config", config, "--out", out, *extra)
    line = assert_one_line_error(status, err, *fragments, prog="pmapnet")
    assert_no_leftovers(tmp_path, "run")
    return line


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        ([1, 2, 3], "holds a list, not a state dict"),
        ({"epoch": 3, "model": {}}, "the value of 'epoch' is not a tensor (int)"),
        ({}, "is an empty state dict"),
        (b"not a checkpoint at all", "is not a readable state dict"),
        (torch.nn.Linear(2, 2), "is not a readable state dict"),  # a pickled module: weights_only refuses it
    ],
)
def test_what_is_not_a_state_dict_is_refused(content, fragment, tmp_path, capsys):
    pth = tmp_path / "bad.pth"
    if isinstance(content, bytes):
        pth.write_bytes(content)
    else:
        torch.save(content, pth)
    _refused(capsys, tmp_path, pth, write_config(tmp_path / "c.toml"), str(pth), fragment)


def test_a_state_dict_of_another_model_is_refused(sd_state, tmp_path, capsys):
    config = write_config(tmp_path / "c.toml")
    other = save({"conv1.weight": torch.zeros(64, 3, 7, 7), "fc.weight": torch.zeros(10, 512)}, tmp_path / "resnet.pth")
    _refused(capsys, tmp_path, other, config, "is not a P-MapNet PMapNet_SD / PMapNet_HD / MAE pre-training state dict")
    hdmapnet = {k: v for k, v in sd_state.items() if not k.startswith(("conv_osm.", "sdmap_crossattn."))}
    _refused(capsys, tmp_path, save(hdmapnet, tmp_path / "hdmapnet.pth"), config, "is not a P-MapNet")
    extra = save({**sd_state, "foo.weight": torch.zeros(3)}, tmp_path / "extra.pth")
    _refused(capsys, tmp_path, extra, config, "holds 1 keys that P-MapNet's models do not have: foo.weight")
    ours = tmp_path / "run-copy.pth"
    torch.save({"format": "pmapnet-checkpoint", "model": {}}, ours)
    _refused(capsys, tmp_path, ours, config, "is a pmapnet checkpoint already")


def test_shapes_that_do_not_fit_are_one_line_naming_what_to_set(sd_state, tmp_path, capsys):
    pth = save(sd_state, tmp_path / "sd.pth")
    line = _refused(capsys, tmp_path, pth, write_config(tmp_path / "c.toml", model="bev_channels = 64"), "does not fit")
    assert "model.bev_channels = 192 (the configuration: 64)" in line
    line = _refused(capsys, tmp_path, pth, write_config(tmp_path / "c.toml", model="layers = 3"), "model.layers = 2")
    bad = save({**sd_state, "bevencode.up2.4.bias": torch.zeros(5)}, tmp_path / "bad.pth")
    line = _refused(capsys, tmp_path, bad, write_config(tmp_path / "c.toml"), "1 shapes differ")
    assert "bevencode.up2.4.bias is (5,), ours post_bev.decoder.heads.0.out.bias (4,)" in line
    cam = save(fake_state(key_list("pmapnet_sd_cam_keys.json")), tmp_path / "cam.pth")  # camera only: C = 64
    line = _refused(
        capsys, tmp_path, cam, write_config(tmp_path / "c.toml"), "model.bev_channels = 64 (the configuration: 192)"
    )
    missing = save({k: v for k, v in sd_state.items() if k != "conv_osm.0.bias"}, tmp_path / "missing.pth")
    _refused(
        capsys,
        tmp_path,
        missing,
        write_config(tmp_path / "c.toml"),
        "lacks 1 keys that this model needs: conv_osm.0.bias",
    )


def test_a_configuration_that_is_not_p_mapnets_structure_is_refused(sd_pth, hd_small_doc, tmp_path, capsys):
    line = _refused(capsys, tmp_path, sd_pth, write_config(tmp_path / "c.toml", grid=False), "data.range_m is not set")
    assert "data.range_m and data.resolution" in line  # named as they are (no flag of this command sets them)
    _refused(capsys, tmp_path, sd_pth, write_config(tmp_path / "c.toml", model="heads = 4"), "model.heads = 8")
    _refused(capsys, tmp_path, sd_pth, write_config(tmp_path / "c.toml", model='variant = "fast"'), "model.variant")
    _refused(
        capsys,
        tmp_path,
        sd_pth,
        write_config(tmp_path / "c.toml"),
        "import it as an 'sd' run",
        extra=("--kind", "refine"),
    )


def test_the_run_directory_is_written_at_once_or_not_at_all(sd_pth, tmp_path, monkeypatch, capsys):
    config = write_config(tmp_path / "c.toml", model="")
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    status, _, err = run_pmapnet(capsys, "import-checkpoint", sd_pth, "--config", config, "--out", tmp_path / "taken")
    assert_one_line_error(status, err, "choose another output directory", prog="pmapnet")

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(convert, "write_checkpoint", disk_full)
    with pytest.raises(OSError):
        convert.import_checkpoint(sd_pth, tmp_path / "run", config)
    assert_no_leftovers(tmp_path, "run")
    monkeypatch.undo()
    (tmp_path / "empty").mkdir()  # an empty directory is replaced by the run
    convert.import_checkpoint(sd_pth, tmp_path / "empty", config)
    assert sorted(p.name for p in (tmp_path / "empty").iterdir()) == ["checkpoint.pt", "config.toml", "run.json"]
    assert_no_leftovers(tmp_path)


def test_library_errors_name_parameters(sd_pth, tmp_path):
    with pytest.raises(ConfigError) as exc:
        convert.import_checkpoint(sd_pth, tmp_path / "r", write_config(tmp_path / "c.toml"), kind="lidar")
    assert exc.value.key == "kind"
    with pytest.raises(RunError, match="checkpoint not found"):
        convert.import_checkpoint(tmp_path / "nope.pth", tmp_path / "r", write_config(tmp_path / "c.toml"))
