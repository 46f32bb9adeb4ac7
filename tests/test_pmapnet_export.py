"""pmapnet export: a run's model as a torch.export program (.pt2) or an ONNX model, with its JSON sidecar.

Round trips on tiny trained runs (one optimizer step each): the fast and the reference variant of the SD
model (observed source, cross-attention fusion: channels-last and nn.MultiheadAttention), and a refine run
(an MAE pre-training step, then a refine step). Each exported program, loaded back from its file, is run
on a batch of the validation cache (the observed source's simulation of that batch as its ``observation``)
and must give the run model's own ``forward(batch)`` outputs. The ONNX test skips without the ``export``
extra (onnx, onnxscript, onnxruntime).
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

torch = pytest.importorskip("torch")

from conftest import (  # noqa: E402
    assert_no_leftovers,
    assert_one_line_error,
    mae_tiny,
    quiet_pretrain,
    quiet_train,
    run_pmapnet,
    tiny,
)

from pmapnet import export as export_mod  # noqa: E402
from pmapnet.errors import ExportError  # noqa: E402
from pmapnet.evaluate import eval_dataset, load_run  # noqa: E402
from pmapnet.export import TOLERANCE, export_module, export_run, model_outputs, synthetic_inputs  # noqa: E402
from pmapnet.models import BEVSource, build_model  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

ONE_STEP = {"train.max_steps": 1, "train.epochs": 0}


@pytest.fixture(scope="module")
def runs(caches, tmp_path_factory) -> SimpleNamespace:
    """Tiny runs trained one step each: ``fast`` and ``reference`` SD runs, ``mae`` and the ``refine`` run on it."""
    root = tmp_path_factory.mktemp("export-runs")
    fast = quiet_train(caches.val, caches.val, root / "fast", config=tiny(**ONE_STEP)).run_dir
    reference = quiet_train(
        caches.val, caches.val, root / "reference", config=tiny(**ONE_STEP, **{"model.variant": "reference"})
    ).run_dir
    mae = quiet_pretrain(caches.val, caches.val, root / "mae", config=mae_tiny(**ONE_STEP)).run_dir
    refine = quiet_train(
        caches.val, caches.val, root / "refine", config=mae_tiny(**ONE_STEP), overrides={"refine.mae_run": str(mae)}
    ).run_dir
    return SimpleNamespace(fast=fast, reference=reference, mae=mae, refine=refine)


@pytest.fixture(scope="module")
def cached_run(caches, tmp_path_factory):
    """A run of the cached source with concat fusion (a cheap trace), written as pmapnet train writes one."""
    from pmapnet.runs.checkpoint import TrainState, checkpoint_payload, write_checkpoint
    from pmapnet.runs.kinds import KINDS
    from pmapnet.runs.layout import CHECKPOINT, write_run_config, write_run_info

    overrides = {"model.bev_source": "cached", "model.fusion": "concat"}
    cfg = tiny(**overrides)
    model = hand_built(caches, **overrides)
    run = tmp_path_factory.mktemp("export-cached") / "run"
    run.mkdir()
    write_run_config(run, cfg, "sd", KINDS["sd"].sections)
    write_run_info(run, "sd", {}, 1, cfg.train.batch_size, {})
    write_checkpoint(run / CHECKPOINT, checkpoint_payload(model, "sd", cfg, TrainState(step=5)))
    return run


def cached_batch(run, cache, n: int = 2) -> dict[str, torch.Tensor]:
    """The first ``n`` samples of ``cache`` as the run's model reads them."""
    dataset = eval_dataset(run, cache)
    items = [dataset[i] for i in range(n)]
    return {k: torch.stack([item[k] for item in items]) for k in items[0]}


def program_inputs(run, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """The exported program's inputs for ``batch`` (observed source: its simulation of the batch)."""
    sd_model = getattr(run.model, "sd_model", run.model)
    with torch.no_grad():
        observation = sd_model.bev_source.simulate(batch)
    return observation, batch["sd"]


@pytest.mark.parametrize("which", ["fast", "reference", "refine"])
def test_round_trip_on_a_cached_batch(runs, caches, tmp_path, which):
    run_dir = getattr(runs, which)
    out = tmp_path / "model.pt2"
    info = export_run(run_dir, out, batch_size=2)

    refined = which == "refine"
    heads = ["seg", "embedding", "direction"]
    names = heads + [f"sd_{k}" for k in heads] if refined else heads
    assert [s["name"] for s in info["inputs"]] == ["observation", "sd"]
    assert info["inputs"][0]["shape"] == [2, 4, 40, 80] and info["inputs"][1]["shape"] == [2, 1, 40, 80]
    assert [s["name"] for s in info["outputs"]] == names
    assert info["outputs"][0]["shape"] == [2, 4, 40, 80] and info["outputs"][1]["shape"] == [2, 16, 40, 80]
    assert {s["dtype"] for s in info["inputs"] + info["outputs"]} == {"float32"}
    assert info["kind"] == ("refine" if refined else "sd") and info["step"] == 1
    assert info["grid"] == {"range_m": [24.0, 12.0], "resolution": 0.3}
    assert info["bev_source"]["name"] == "observed" and "not exported" in info["bev_source"]["note"]
    assert set(info["check"]["max_abs_diff"]) == set(names)
    assert 0.0 <= info["check"]["max_abs_diff_all"] <= TOLERANCE
    assert json.loads((tmp_path / "model.pt2.json").read_text()) == info
    assert_no_leftovers(tmp_path)

    # the program from the file, on real data, against the run model's whole forward (simulation included)
    run = load_run(run_dir, "cpu")
    batch = cached_batch(run, caches.val)
    program = torch.export.load(out).module()
    with torch.no_grad():
        got = program(*program_inputs(run, batch))
        expected = run.model(batch)
    assert len(got) == len(names)
    for name, value in zip(names, got):
        assert value.shape == expected[name].shape
        assert torch.allclose(value, expected[name], rtol=0, atol=TOLERANCE), name


def test_the_cli_writes_the_program_and_its_sidecar(cached_run, tmp_path, capsys):
    out = tmp_path / "deploy" / "cached.pt2"
    status, stdout, err = run_pmapnet(capsys, "export", "--run", cached_run, "--out", out, "--batch-size", 3)
    assert status == 0, err
    assert out.is_file() and (out.parent / "cached.pt2.json").is_file()
    assert f"{out}: torch.export program of the sd run" in stdout
    assert "inputs  bev (3x8x40x80), sd (3x1x40x80)" in stdout
    assert "outputs seg (3x4x40x80), embedding (3x16x40x80), direction (3x37x40x80)" in stdout
    assert "max abs difference" in stdout
    info = json.loads((out.parent / "cached.pt2.json").read_text())
    assert info["batch_size"] == 3 and info["program"] == "torch-export" and info["file"] == "cached.pt2"
    assert info["pmapnet_version"] and info["export_seconds"] > 0 and info["device"] == "cpu"
    assert_no_leftovers(out.parent)


def test_an_mae_pretrain_run_is_refused(runs, tmp_path, capsys):
    status, _, err = run_pmapnet(capsys, "export", "--run", runs.mae, "--out", tmp_path / "m.pt2")
    assert_one_line_error(status, err, "mae-pretrain", "export takes a run of", prog="pmapnet")
    assert_no_leftovers(tmp_path, "m.pt2", "m.pt2.json")


def pretend_installed(monkeypatch, installed: bool) -> None:
    """The ONNX packages look installed (or absent) to pmapnet.export, whatever this machine has."""
    real = export_mod.importlib.util.find_spec

    def find_spec(name, *args):
        if name in export_mod.ONNX_PACKAGES:
            return object() if installed else None
        return real(name, *args)

    monkeypatch.setattr(export_mod.importlib.util, "find_spec", find_spec)


def test_onnx_without_its_packages_is_one_line(runs, tmp_path, capsys, monkeypatch):
    pretend_installed(monkeypatch, False)
    status, _, err = run_pmapnet(capsys, "export", "--run", runs.fast, "--out", tmp_path / "m.onnx", "--format", "onnx")
    assert_one_line_error(status, err, "onnx", "pip install 'sdprior[export]'", prog="pmapnet")
    assert_no_leftovers(tmp_path, "m.onnx", "m.onnx.json")


@pytest.mark.parametrize(
    ("argv", "fragments"),
    [
        (["--out", "m.onnx"], ["m.onnx", "give a name ending in .pt2"]),
        (["--out", "m.pt2", "--format", "onnx"], ["m.pt2", "give a name ending in .onnx"]),
        (["--out", "m.pt2", "--batch-size", "0"], ["--batch-size", "at least 1"]),
    ],
)
def test_bad_outputs_and_flags_are_one_line(runs, tmp_path, capsys, monkeypatch, argv, fragments):
    monkeypatch.chdir(tmp_path)
    pretend_installed(monkeypatch, True)
    status, _, err = run_pmapnet(capsys, "export", "--run", runs.fast, *argv)
    assert_one_line_error(status, err, *fragments, prog="pmapnet")
    assert not list(tmp_path.iterdir())


def test_a_program_that_does_not_reproduce_the_model_writes_nothing(cached_run, tmp_path, monkeypatch):
    monkeypatch.setattr(export_mod, "TOLERANCE", -1.0)  # every difference, even 0, is too large
    with pytest.raises(ExportError) as exc:
        export_run(cached_run, tmp_path / "m.pt2")
    message = str(exc.value)
    assert "\n" not in message and "does not reproduce the model" in message and "nothing was written" in message
    assert_no_leftovers(tmp_path, "m.pt2", "m.pt2.json")


# -- the other BEV sources (hand-built models: the signature and the plain-tensor module, no trace) ----------


class ConstantPlugin(BEVSource):
    """A plug-in source reading a batch key export cannot know."""

    def forward(self, batch):
        return batch["lidar"].mean(dim=1, keepdim=True).expand(-1, self.channels, -1, -1)


def hand_built(caches, plugin: bool = False, **overrides):
    from sdprior.cache import CacheDataset

    grid = CacheDataset(caches.val).grid
    cfg = tiny(**overrides).model
    torch.manual_seed(0)
    source = ConstantPlugin(channels=cfg.bev_channels, grid=grid) if plugin else None
    return build_model(cfg, grid, source).eval()


@pytest.mark.parametrize(
    ("overrides", "plugin", "inputs", "included"),
    [
        ({"model.bev_source": "cached"}, False, [("bev", 8), ("sd", 1)], True),
        ({"model.bev_source": "cached", "model.fusion": "none"}, False, [("bev", 8)], True),
        ({"model.bev_source": "sd-only", "model.fusion": "concat"}, False, [("sd", 1)], True),
        ({"model.fusion": "cnn-concat", "model.variant": "reference"}, False, [("observation", 4), ("sd", 1)], True),
        ({}, True, [("bev", 8), ("sd", 1)], False),
        ({"model.bev_source": "lidar"}, False, [("bev", 8), ("sd", 1)], False),  # points: not exported
    ],
)
def test_each_source_has_a_plain_tensor_signature(caches, overrides, plugin, inputs, included):
    model = hand_built(caches, plugin, **overrides)
    module, signature = export_module(model, batch_size=3)
    assert [(n, s[1]) for n, s in signature.inputs] == inputs
    assert all(s[0] == 3 and s[2:] == (40, 80) for _, s in signature.inputs)
    assert signature.bev_source["included"] is included
    x = synthetic_inputs(signature, torch.device("cpu"))
    with torch.no_grad():
        got = module(*x)
    expected = model_outputs(module, signature, x)  # the model's own forward(batch)
    assert [tuple(v.shape) for v in got] == [s for _, s in signature.outputs]
    for a, b in zip(got, expected):
        assert torch.equal(a, b)


def test_a_run_without_any_input_is_refused(caches):
    model = hand_built(caches, **{"model.bev_source": "sd-only", "model.fusion": "none"})
    with pytest.raises(ExportError, match="reads no input at all"):
        export_module(model)


def test_a_cached_source_run_exports(cached_run, tmp_path):
    """A cached-features run (inputs bev and sd) through torch.export."""
    info = export_run(cached_run, tmp_path / "cached.pt2", batch_size=2)
    assert [s["name"] for s in info["inputs"]] == ["bev", "sd"] and info["step"] == 5
    assert info["bev_source"] == {
        "name": "cached",
        "included": True,
        "input": "bev",
        "note": "the program reads the cached BEV features",
    }
    program = torch.export.load(tmp_path / "cached.pt2").module()
    model = load_run(cached_run, "cpu").model
    gen = torch.Generator().manual_seed(5)
    bev, sd = torch.randn(2, 8, 40, 80, generator=gen), (torch.rand(2, 1, 40, 80, generator=gen) > 0.9).float()
    with torch.no_grad():
        got = program(bev, sd)
        expected = model({"bev": bev, "sd": sd, "index": torch.arange(2)})
    for name, value in zip(("seg", "embedding", "direction"), got):
        assert torch.allclose(value, expected[name], rtol=0, atol=TOLERANCE), name


# -- ONNX (only with the export extra) ------------------------------------------------------------------------


def test_onnx_round_trip(runs, caches, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    ort = pytest.importorskip("onnxruntime")
    out = tmp_path / "fast.onnx"
    info = export_run(runs.fast, out, format="onnx", batch_size=2)
    assert info["program"] == "onnx" and info["check"]["max_abs_diff_all"] <= TOLERANCE
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["observation", "sd"]
    assert [o.name for o in session.get_outputs()] == ["seg", "embedding", "direction"]
    run = load_run(runs.fast, "cpu")
    batch = cached_batch(run, caches.val)
    observation, sd = program_inputs(run, batch)
    got = session.run(None, {"observation": observation.numpy(), "sd": sd.numpy()})
    with torch.no_grad():
        expected = run.model(batch)
    for name, value in zip(("seg", "embedding", "direction"), got):
        assert torch.allclose(torch.from_numpy(value), expected[name], rtol=0, atol=TOLERANCE), name
    assert_no_leftovers(tmp_path)
