"""pmapnet 0.3's seams: a plug-in BEV source and a plug-in fusion mode in the user's own module (CLI and
Python API: trained, resumed, evaluated, predicted), the registry's refusals, the torch-free config, and
resuming with the same command."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

torch = pytest.importorskip("torch")

from conftest import REPO, assert_one_line_error, run_pmapnet, tiny_caches  # noqa: E402

import pmapnet  # noqa: E402
from pmapnet import registry  # noqa: E402
from pmapnet.config import TINY, RunConfig, load_config, to_toml  # noqa: E402
from pmapnet.engine.history import read_metrics  # noqa: E402
from pmapnet.errors import ConfigError, PluginError  # noqa: E402
from pmapnet.evaluate import evaluate_run  # noqa: E402
from pmapnet.models import build_model  # noqa: E402
from pmapnet.models.bev import bev_source_class  # noqa: E402
from pmapnet.models.fusion import fusion_class  # noqa: E402
from pmapnet.runs.checkpoint import read_checkpoint  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

#: a user's own encoder and fusion, in their own file: the only file a new source or fusion needs
PLUGIN = '''
import torch
from torch import nn

import pmapnet
from pmapnet.models.fusion import Fusion


class SDLift(pmapnet.BEVSource):
    """A toy encoder: a conv over the SD raster."""

    def __init__(self, channels, grid):
        super().__init__(channels=channels, grid=grid)
        self.conv = nn.Conv2d(1, channels, 3, padding=1)

    def forward(self, batch):
        return self.conv(batch["sd"][:, :1])


class WrongShape(SDLift):
    def forward(self, batch):
        return super().forward(batch)[:, :, :-1]


class SumFusion(Fusion):
    """The SD raster's 1x1 projection added to the BEV map, then the decoder."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.project = nn.Conv2d(cfg.sd_channels, cfg.bev_channels, 1)
        self.decoder = self.make_decoder(cfg.bev_channels)
        self.finish_layout()

    def forward(self, bev, sd=None):
        bev, sd = self.inputs(bev, sd)
        return self.decoder(bev + self.project(sd))
'''


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    return tiny_caches(tmp_path_factory)


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory):
    """A directory holding the user's module ``my_plugins`` (not on sys.path until a test puts it there)."""
    root = tmp_path_factory.mktemp("plugins")
    (root / "my_plugins.py").write_text(textwrap.dedent(PLUGIN))
    return root


@pytest.fixture
def on_path(plugin_dir, monkeypatch):
    monkeypatch.syspath_prepend(str(plugin_dir))
    yield plugin_dir
    sys.modules.pop("my_plugins", None)


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    cfg = RunConfig(model=TINY).override(
        {"train.threads": 1, "train.batch_size": 4, "train.device": "cpu", "optim.step_size": 1000}
    )
    path = tmp_path_factory.mktemp("ext-config") / "tiny.toml"
    path.write_text(to_toml(cfg))
    return path


def train_args(caches, config, out, *extra):
    return ["train", "--train-cache", caches.train, "--val-cache", caches.val, "--config", config, "--out", out,
            "--quiet", *extra]  # fmt: skip


# -- plug-in BEV source through the CLI ------------------------------------------------------------------


def test_plugin_bev_source_trains_resumes_evaluates_and_predicts(
    caches, config, on_path, tmp_path, capsys, monkeypatch
):
    monkeypatch.chdir(on_path)  # `pmapnet train --bev my_plugins:SDLift` from the directory holding the module
    run = tmp_path / "run"
    status, _, err = run_pmapnet(
        capsys, *train_args(caches, config, run, "--bev", "my_plugins:SDLift", "--max-steps", 2)
    )
    assert status == 0, err
    assert load_config(run / "config.toml").model.bev_source == "my_plugins:SDLift"
    info = json.loads((run / "run.json").read_text())
    assert info["inputs"]["bev_source"] == {"class": "my_plugins:SDLift", "file": str(on_path / "my_plugins.py")}
    assert any(k.startswith("bev_source.conv.") for k in read_checkpoint(run / "checkpoint.pt")["model"])
    # the same command plus --resume and a larger budget continues it
    status, _, err = run_pmapnet(
        capsys, *train_args(caches, config, run, "--bev", "my_plugins:SDLift", "--max-steps", 6, "--resume")
    )
    assert status == 0, err
    assert [row["step"] for row in read_metrics(run)] == ["2", "4", "6"]

    # eval / predict from elsewhere, with the module no longer importable: the run's record finds it
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p != str(on_path)])
    sys.modules.pop("my_plugins", None)
    status, out, err = run_pmapnet(capsys, "eval", "--run", run, "--cache", caches.val, "--json", "--fps-runs", 0,
                                   "--no-ap", "--device", "cpu")  # fmt: skip
    assert status == 0, err
    assert json.loads(out)["samples"] == 8
    status, _, err = run_pmapnet(capsys, "predict", "--run", run, "--cache", caches.val, "--out", tmp_path / "pred",
                                 "--device", "cpu")  # fmt: skip
    assert status == 0, err
    assert (tmp_path / "pred" / "pred.npy").is_file()


def test_plugin_that_cannot_be_imported_or_returns_a_wrong_shape_is_one_line(caches, config, on_path, tmp_path, capsys):
    for bev, fragment in (
        ("no_such_module:Encoder", "cannot import module 'no_such_module'"),
        ("my_plugins:Missing", "has no 'Missing'"),
        ("my_plugins:SumFusion", "is not a subclass of pmapnet.BEVSource"),
        ("my_plugins:WrongShape", "returned (4, 8, 39, 80)"),
    ):
        out = tmp_path / bev.replace(":", "-")
        status, _, err = run_pmapnet(capsys, *train_args(caches, config, out, "--bev", bev, "--max-steps", 1))
        assert_one_line_error(status, err, fragment, prog="pmapnet")
        assert not out.exists(), bev


# -- plug-ins from Python (a notebook) -------------------------------------------------------------------


def test_python_api_trains_an_instance_and_a_plugin_fusion(caches, config, on_path, tmp_path):
    import my_plugins

    from sdprior.cache import CacheDataset

    grid = CacheDataset(caches.train).grid
    encoder = my_plugins.SDLift(channels=8, grid=grid)
    cfg = load_config(config).override({"model.fusion": "my_plugins:SumFusion"})
    result = pmapnet.fit(caches.train, caches.val, tmp_path / "api", config=cfg, bev_source=encoder,
                         overrides={"train.max_steps": 2, "train.epochs": 0}, progress=False, log=lambda line: None)  # fmt: skip
    assert result.finished and result.step == 2 and result.kind == "sd"
    saved = load_config(tmp_path / "api" / "config.toml").model
    assert (saved.bev_source, saved.fusion) == ("my_plugins:SDLift", "my_plugins:SumFusion")
    # the trained instance is the model's source: its weights are in the checkpoint
    state = read_checkpoint(tmp_path / "api" / "checkpoint.pt")["model"]
    assert torch.equal(state["bev_source.conv.weight"], encoder.conv.weight.detach().cpu())
    # resumed as it was started (the same config and a new instance: the checkpoint's weights replace its own)
    quiet = {"progress": False, "log": lambda line: None}
    fresh = my_plugins.SDLift(channels=8, grid=grid)
    again = pmapnet.fit(caches.train, caches.val, tmp_path / "api", config=cfg, bev_source=fresh, resume=True,
                        overrides={"train.max_steps": 3, "train.epochs": 0}, **quiet)  # fmt: skip
    assert again.step == 3
    state = read_checkpoint(tmp_path / "api" / "checkpoint.pt")["model"]
    assert torch.equal(state["bev_source.conv.weight"], fresh.conv.weight.detach().cpu())
    # or with no config at all: the run's own, whose source is imported by name
    again = pmapnet.fit(caches.train, caches.val, tmp_path / "api", resume=True,
                        overrides={"train.max_steps": 4, "train.epochs": 0}, **quiet)  # fmt: skip
    assert again.step == 4
    result = evaluate_run(tmp_path / "api", caches.val, device="cpu", fps_runs=0, ap=False)
    assert result["samples"] == 8 and result["miou"] is not None


def test_a_new_fusion_mode_is_one_file(on_path):
    """Counting what a new fusion touches: the user's file (my_plugins.py) and nothing in the package."""
    from sdprior.grid import EgoGrid

    model = build_model(TINY.replace(fusion="my_plugins:SumFusion"), EgoGrid.make((24.0, 12.0), 0.3))
    batch = {"sd": torch.rand(2, 1, 40, 80), "gt": torch.zeros(2, 3, 40, 80), "index": torch.arange(2)}
    out = model(batch)
    assert out["seg"].shape == (2, 4, 40, 80) and model.uses_sd
    assert type(model.post_bev).__name__ == "SumFusion"


# -- the registry ------------------------------------------------------------------------------------------


def test_registry_refuses_an_unknown_name_listing_the_known_ones():
    with pytest.raises(PluginError, match=r"unknown BEV source 'radar'; use one of: cached, sd-only, observed, lidar"):
        bev_source_class("radar")
    with pytest.raises(PluginError, match=r"unknown fusion 'sum'; use one of: none, concat, cnn-concat, cross-attn"):
        fusion_class("sum")
    with pytest.raises(ConfigError, match=r"model.bev_source: unknown value 'radar'; use one of: cached"):
        RunConfig.from_dict({"model": {"bev_source": "radar"}})
    for name, cls in ((n, bev_source_class(n)) for n in registry.BEV_SOURCES):
        assert issubclass(cls, pmapnet.BEVSource), name
    for name in registry.FUSIONS:
        assert fusion_class(name).__module__.startswith("pmapnet.models.fusion."), name


# -- torch-free configuration ------------------------------------------------------------------------------


def test_config_imports_and_validates_without_torch(config):
    code = (
        "import sys\n"
        "import pmapnet.config as c\n"
        f"cfg = c.load_config({str(config)!r})\n"
        "assert cfg.model.fusion == 'cross-attn'\n"
        "from pmapnet.errors import ConfigError\n"
        "try:\n"
        "    c.RunConfig.from_dict({'train': {'batch_size': 0}})\n"
        "    raise SystemExit('a bad config was accepted')\n"
        "except ConfigError as exc:\n"
        "    assert exc.key == 'train.batch_size', exc.key\n"
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert done.stdout.strip() == "[]", done.stdout


def test_help_and_version_without_torch():
    code = "import sys; sys.modules['torch'] = None\nfrom pmapnet.cli import main\nsys.exit(main(sys.argv[1:]))"
    for argv, fragment in ((["--version"], f"pmapnet {pmapnet.__version__}"), (["--help"], "usage: pmapnet")):
        done = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, cwd=REPO)
        assert done.returncode == 0 and fragment in done.stdout, done.stderr
    done = subprocess.run([sys.executable, "-c", code, "bench"], capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "pip install 'sdprior[model]'" in done.stderr


# -- resume with the same command --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_run(caches, config, tmp_path_factory):
    from pmapnet.cli import main

    out = tmp_path_factory.mktemp("resume") / "run"
    argv = train_args(caches, config, out, "--fusion", "concat", "--max-steps", 2, "--seed", 3)
    assert main([str(a) for a in argv]) == 0
    return out, argv


def test_resume_accepts_the_same_command_and_a_larger_budget(short_run, capsys):
    out, argv = short_run
    before = (out / "checkpoint.pt").read_bytes()
    status, _, err = run_pmapnet(capsys, *argv, "--resume")  # the same command: nothing left to do
    assert status == 0, err
    assert (out / "checkpoint.pt").read_bytes() == before
    # the run's own config.toml in place of the original config, and an extended budget
    bigger = [*(str(a) for a in argv), "--resume"]
    bigger[bigger.index("--max-steps") + 1] = "3"
    bigger[bigger.index("--config") + 1] = str(out / "config.toml")
    status, _, err = run_pmapnet(capsys, *bigger)
    assert status == 0, err
    assert [row["step"] for row in read_metrics(out)][-1] == "3"


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        (["--fusion", "cross-attn"], "model.fusion (--fusion) = 'concat' (asked: 'cross-attn')"),
        (["--seed", "4"], "model.seed (--seed) = 3 (asked: 4)"),
        (["--batch-size", "8"], "train.batch_size (--batch-size) = 4 (asked: 8)"),
    ],
)
def test_resume_refuses_a_changed_key_naming_it(short_run, change, fragment, capsys):
    out, argv = short_run
    args = [str(a) for a in argv]
    flag = change[0]
    if flag in args:
        args[args.index(flag) + 1] = change[1]
    else:
        args += change
    before = (out / "checkpoint.pt").read_bytes()
    status, _, err = run_pmapnet(capsys, *args, "--resume")
    assert_one_line_error(status, err, fragment, prog="pmapnet")
    assert (out / "checkpoint.pt").read_bytes() == before


def test_resume_refuses_a_config_file_that_differs(short_run, tmp_path, capsys):
    out, argv = short_run
    other = tmp_path / "other.toml"
    other.write_text((out / "config.toml").read_text().replace("lr = 0.0005", "lr = 0.001"))
    args = [str(a) for a in argv]
    args[args.index("--config") + 1] = str(other)
    status, _, err = run_pmapnet(capsys, *args, "--resume")
    assert_one_line_error(status, err, "optim.lr (--lr) = 0.0005 (asked: 0.001)", prog="pmapnet")


# -- a damaged run directory -------------------------------------------------------------------------------


@pytest.mark.parametrize(("damage", "fragment"), [("garble", "run.json is damaged"), ("remove", "has no run.json")])
def test_a_damaged_or_missing_run_json_is_refused_not_read_as_an_sd_run(
    short_run, caches, damage, fragment, tmp_path, capsys
):
    import shutil

    out, argv = short_run
    run = tmp_path / "copy"
    shutil.copytree(out, run)
    if damage == "garble":
        (run / "run.json").write_text('{"format": "pmapnet-run", "kind": ')
    else:
        (run / "run.json").unlink()
    status, _, err = run_pmapnet(capsys, "eval", "--run", run, "--cache", caches.val, "--fps-runs", 0, "--no-ap")
    assert_one_line_error(status, err, fragment, prog="pmapnet")
    args = [str(a) for a in argv]
    args[args.index("--out") + 1] = str(run)
    status, _, err = run_pmapnet(capsys, *args, "--max-steps", 3, "--resume")
    assert_one_line_error(status, err, fragment, prog="pmapnet")
