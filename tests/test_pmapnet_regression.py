"""The behaviour pin of the pmapnet 0.3 restructuring: tiny runs of every run kind, bit for bit on CPU.

The ``pmapnet`` package is being restructured (modules moved, no change of behaviour). This module pins
what today's code computes, through stable public interfaces only: the ``pmapnet`` CLI in-process
(``pmapnet.cli.main``), the run directory's ``metrics.csv``, its ``checkpoint.pt`` read with
``torch.load(..., weights_only=True)`` (the ``"model"`` state dict) and the ``eval --json`` / ``predict``
outputs. The run configurations are TOML text written out literally below (not produced by pmapnet).

Pinned, on the tiny caches of :func:`conftest.tiny_caches` (16 training samples = 4 steps an
epoch at batch 4, 8 validation samples, 40 x 80 px):

- ``sd``: the tiny model (observed BEV simulation, cross-attn fusion) trained 6 steps (2 epochs, the
  second partial): metrics.csv rows (less the timing columns ``seconds`` and ``samples_per_s``), a
  sha256 of the trained weights, ``eval --json`` with the cached SD, with ``--sd none`` and with
  ``--sd shifted`` (and ``--realism``), and the bytes of ``predict``'s ``pred.npy`` (after 6 steps at
  lr 5e-4 this run's scores hardly depend on the SD input: its pred.npy digest is the sensitive pin);
- ``sd`` resumed: the same run stopped after 3 steps (mid-epoch) and continued with ``--resume`` to 6
  steps gives the uninterrupted run's rows (after its own partial row) and weights exactly;
- ``sd`` with concat fusion, the sd-only BEV source, online SD noise (``--sd-noise-xy/--sd-noise-yaw``),
  SD dropout and another seed: metrics, weights, eval (cached, ``--sd none``, ``--sd shifted``);
- ``mae-pretrain``: the tiny MAE pre-trained 6 steps (``--checkpoint-every 2``): metrics, weights, eval;
- ``refine``: ``train --refine`` on that MAE run, 6 steps: metrics, weights, eval (both ``"S"`` and
  ``"S+H"``) and predict (``pred.npy`` = S+H, ``pred_S.npy`` = S).

The expected values in :data:`EXPECTED` were recorded from commit 8ffb789's code (the SD runs re-recorded
when every fusion came to build its decoder first, so that one seed gives each fusion ``none``'s decoder
weights; the MAE pins unchanged) on CPU with one torch
thread (every training command passes ``--threads 1 --device cpu``; the module holds
``torch.set_num_threads(1)`` for eval and predict too), and are compared exactly: strings, ``==`` on
floats, sha256 digests. A commit that changes this behaviour deliberately must update the recorded
values in that same commit and say why in its message. To regenerate the literals (then paste them
over :data:`EXPECTED` and run ``ruff format``)::

    PYTHONPATH=. .venv/bin/python tests/test_pmapnet_regression.py
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from conftest import tiny_caches  # noqa: E402

from pmapnet.cli import main  # noqa: E402

# -- the run configurations, written out literally ----------------------------------------------------

#: ``pmapnet.models.config.TINY`` key by key (attn_dropout: unset, i.e. None)
TINY_MODEL_TOML = """\
[model]
bev_channels = 8
sd_channels = 1
fusion = "cross-attn"
variant = "fast"
bev_source = "observed"
d_model = 16
heads = 2
ffn = 32
layers = 1
dropout = 0.1
embed_dim = 16
n_direction = 37
n_classes = 3
downsample = 8
sd_hidden = 8
decoder_width = 8
decoder_blocks = 1
sd_dropout = 0.0
seed = 0

[model.observed]
range_ahead_m = 30.0
range_behind_m = 30.0
range_lateral_m = 0.0
instance_dropout = 0.15
cell_m = 6.0
occluders = 3
occluder_min_m = 2.0
occluder_max_m = 8.0
blur_px = 1.0
false_positive_rate = 0.01
fp_cell_m = 1.5
visibility_channel = true
stem_channels = 8
"""

TINY_TRAIN_TOML = """\
[train]
batch_size = 4
threads = 1
device = "cpu"
"""

#: tests/test_pmapnet_train.py's ``tiny()``: RunConfig(model=TINY), one thread, batch 4, CPU, step_size 1000
TINY_TOML = f"""\
# the tiny run configuration (40 x 80 px caches)
{TINY_MODEL_TOML}
[optim]
step_size = 1000

{TINY_TRAIN_TOML}"""

#: tests/test_pmapnet_mae_train.py's ``mae_tiny()``: tiny() with lr 4e-3 and [mae] = MAE_TINY
MAE_TINY_TOML = f"""\
# the tiny MAE pre-training configuration (40 x 80 px caches, patch 8)
{TINY_MODEL_TOML}
[optim]
lr = 0.004
step_size = 1000

{TINY_TRAIN_TOML}
[mae]
patch = 8
embed_dim = 32
depth = 1
heads = 2
mlp_ratio = 2.0
qkv_bias = true
dropout = 0.0
decoder_width = 8
decoder_blocks = 1
variant = "fast"
embed_out = 16
n_direction = 37
n_classes = 3

[mae.mask]
mode = "random"
ratio_range = [0.0, 0.7]
boundary_ratio_range = [0.0, 0.5]
grid_counts = [25, 20, 10, 8]
grid_count = 10
seed = 0
"""

STEPS = 6  # 1.5 epochs: one complete epoch row and one partial
RESUME_AT = 3  # mid-epoch
CPU = ["--threads", "1", "--device", "cpu", "--quiet"]
#: the second SD run's flags: another fusion and BEV source, online SD noise, SD dropout, another seed
CONCAT_FLAGS = ["--fusion", "concat", "--bev", "sd-only", "--sd-noise-xy", "1.0", "--sd-noise-yaw", "2.0"]
CONCAT_FLAGS += ["--sd-dropout", "0.25", "--seed", "3"]
TIMING_COLUMNS = ("seconds", "samples_per_s")


# -- observing a run through the public interfaces ----------------------------------------------------


def pmapnet(*argv: object) -> str:
    """Run the ``pmapnet`` command in-process; its stdout (exit status 0 asserted)."""
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        status = main([str(a) for a in argv])
    assert status == 0, (argv, buffer.getvalue())
    return buffer.getvalue()


def metrics_rows(run: Path) -> list[dict[str, str]]:
    """metrics.csv as string rows, less the timing columns."""
    with open(run / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]


def weights_digest(run: Path) -> dict[str, Any]:
    """The checkpoint's model state dict: tensor count, sha256 of the sorted key names, and sha256 over
    (key, dtype, shape, bytes) of every tensor in key order."""
    state = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)["model"]
    names, everything = hashlib.sha256(), hashlib.sha256()
    for key in sorted(state):
        t = state[key].detach().cpu().contiguous()
        names.update(key.encode() + b"\0")
        everything.update(key.encode() + b"\0" + f"{t.dtype}{tuple(t.shape)}".encode() + b"\0")
        everything.update(t.numpy().tobytes())
    return {"tensors": len(state), "names_sha256": names.hexdigest(), "sha256": everything.hexdigest()}


def _without_fps(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _without_fps(v) for k, v in obj.items() if k != "fps"}
    if isinstance(obj, list):
        return [_without_fps(v) for v in obj]
    if isinstance(obj, float) and math.isnan(obj):
        return "nan"  # NaN != NaN: compared as a marker
    return obj


def evaluate(run: Path, cache: Path, *flags: object) -> dict[str, Any]:
    """``pmapnet eval --json`` parsed, ``fps`` removed (at every level: refine runs nest S and S+H)."""
    out = pmapnet("eval", "--run", run, "--cache", cache, "--json", "--fps-runs", "0", "--device", "cpu", *flags)
    return _without_fps(json.loads(out))


def predictions(run: Path, cache: Path, out: Path) -> dict[str, str]:
    """sha256 of the .npy files ``pmapnet predict`` writes."""
    pmapnet("predict", "--run", run, "--cache", cache, "--out", out, "--device", "cpu")
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.glob("*.npy"))}


def train_sd(caches: SimpleNamespace, config: Path, out: Path, steps: int, *flags: object) -> Path:
    common = ["--train-cache", caches.train, "--val-cache", caches.val, "--max-steps", steps, "--out", out]
    pmapnet("train", *common, "--config", config, *CPU, *flags)
    return out


def observe_run(run: Path) -> dict[str, Any]:
    return {"metrics": metrics_rows(run), "weights": weights_digest(run)}


# -- the runs, once per module ------------------------------------------------------------------------


@contextlib.contextmanager
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    with one_thread():
        yield


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    return tiny_caches(tmp_path_factory)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> SimpleNamespace:
    base = tmp_path_factory.mktemp("pmapnet-regression")
    (base / "tiny.toml").write_text(TINY_TOML)
    (base / "mae-tiny.toml").write_text(MAE_TINY_TOML)
    return SimpleNamespace(path=base, tiny=base / "tiny.toml", mae=base / "mae-tiny.toml")


@pytest.fixture(scope="module")
def sd_run(caches, root) -> Path:
    return train_sd(caches, root.tiny, root.path / "sd", STEPS)


@pytest.fixture(scope="module")
def mae_run(caches, root) -> Path:
    out = root.path / "mae"
    common = ["--train-cache", caches.train, "--val-cache", caches.val, "--max-steps", STEPS, "--out", out]
    pmapnet("pretrain-mae", *common, "--config", root.mae, "--checkpoint-every", "2", *CPU)
    return out


@pytest.fixture(scope="module")
def refine_run(caches, root, mae_run) -> Path:
    return train_sd(caches, root.tiny, root.path / "refine", STEPS, "--refine", mae_run)


# -- what was recorded --------------------------------------------------------------------------------

EXPECTED: dict[str, Any] = {
    "sd": {
        "metrics": [
            {
                "epoch": "1",
                "step": "4",
                "complete": "1",
                "train_loss": "1.18676",
                "val_miou": "0.0767318",
                "val_iou_divider": "0.230195",
                "val_iou_ped_crossing": "0",
                "val_iou_boundary": "0",
                "val_miou_0-12": "0.0767318",
                "lr": "0.0005",
            },
            {
                "epoch": "2",
                "step": "6",
                "complete": "0",
                "train_loss": "1.12394",
                "val_miou": "0.0767318",
                "val_iou_divider": "0.230195",
                "val_iou_ped_crossing": "0",
                "val_iou_boundary": "0",
                "val_miou_0-12": "0.0767318",
                "lr": "0.0005",
            },
        ],
        "weights": {
            "tensors": 140,
            "names_sha256": "ca31ca9232ffb0d4b6342a5f8b88e0e020c6c5bf8700e36645607d00f25cc51d",
            "sha256": "c028d243524a6106144b53e8a5a599bf9a753bd75b3858f00e33663006873612",
        },
    },
    "sd_eval": {
        "samples": 8,
        "iou": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0},
        "miou": 0.07673177083333334,
        "iou_by_band": {
            "0-12": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0, "mean": 0.07673177083333334}
        },
        "ap": {
            "divider": {"0.5": 0.0, "1": 0.0, "1.5": 0.05555555555555555},
            "ped_crossing": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "boundary": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
        },
        "map": 0.006172839506172839,
        "config": {
            "range_m": [24.0, 12.0],
            "resolution_m": 0.3,
            "canvas_px": [40, 80],
            "thresholds_m": [0.5, 1.0, 1.5],
            "step_m": 0.25,
            "interpolation": "all",
        },
        "sd_mode": "cached",
    },
    "sd_eval_sd_none": {
        "samples": 8,
        "iou": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0},
        "miou": 0.07673177083333334,
        "iou_by_band": {
            "0-12": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0, "mean": 0.07673177083333334}
        },
        "ap": {
            "divider": {"0.5": 0.0, "1": 0.0, "1.5": 0.05555555555555555},
            "ped_crossing": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "boundary": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
        },
        "map": 0.006172839506172839,
        "config": {
            "range_m": [24.0, 12.0],
            "resolution_m": 0.3,
            "canvas_px": [40, 80],
            "thresholds_m": [0.5, 1.0, 1.5],
            "step_m": 0.25,
            "interpolation": "all",
        },
        "sd_mode": "none",
    },
    "sd_eval_shifted_realism": {
        "samples": 8,
        "iou": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0},
        "miou": 0.07673177083333334,
        "iou_by_band": {
            "0-12": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0, "mean": 0.07673177083333334}
        },
        "ap": {
            "divider": {"0.5": 0.0, "1": 0.0, "1.5": 0.05555555555555555},
            "ped_crossing": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "boundary": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
        },
        "map": 0.006172839506172839,
        "realism": {
            "length_ratio": {"divider": 0.41562923236922694, "ped_crossing": 0.0, "boundary": 0.0},
            "fragments_per_100m": {"divider": 3.552386601446384, "ped_crossing": 0.0, "boundary": 0.0},
            "gt_fragments_per_100m": {
                "divider": 7.992869853254364,
                "ped_crossing": 4.324545333896686,
                "boundary": 6.478021326723321,
            },
            "pred_length_m": {"divider": 93.6, "ped_crossing": 0.0, "boundary": 0.0},
            "gt_length_m": {
                "divider": 225.20071426749365,
                "ped_crossing": 115.619090885901,
                "boundary": 231.55218613006977,
            },
            "pred_pieces": {"divider": 8, "ped_crossing": 0, "boundary": 0},
            "gt_pieces": {"divider": 18, "ped_crossing": 5, "boundary": 15},
            "by_band": {
                "0-12": {
                    "length_ratio": {"divider": 0.41562923236922694, "ped_crossing": 0.0, "boundary": 0.0},
                    "fragments_per_100m": {"divider": 3.552386601446384, "ped_crossing": 0.0, "boundary": 0.0},
                    "gt_fragments_per_100m": {
                        "divider": 7.992869853254364,
                        "ped_crossing": 4.324545333896686,
                        "boundary": 6.478021326723321,
                    },
                    "pred_length_m": {"divider": 93.6, "ped_crossing": 0.0, "boundary": 0.0},
                    "gt_length_m": {
                        "divider": 225.20071426749365,
                        "ped_crossing": 115.619090885901,
                        "boundary": 231.55218613006977,
                    },
                    "pred_pieces": {"divider": 8, "ped_crossing": 0, "boundary": 0},
                    "gt_pieces": {"divider": 18, "ped_crossing": 5, "boundary": 15},
                }
            },
        },
        "config": {
            "range_m": [24.0, 12.0],
            "resolution_m": 0.3,
            "canvas_px": [40, 80],
            "thresholds_m": [0.5, 1.0, 1.5],
            "step_m": 0.25,
            "interpolation": "all",
        },
        "sd_mode": "shifted",
        "sd_shift": {"dx_m": 1.5, "dy_m": -0.6, "dyaw_deg": 4.0},
    },
    "sd_predict": {"pred.npy": "054b3a4f1b01fe38f4cb41d503b7fb4ac0610d3d089d0918eb6bff61ebc50532"},
    "sd_stopped": {
        "metrics": [
            {
                "epoch": "1",
                "step": "3",
                "complete": "0",
                "train_loss": "1.19633",
                "val_miou": "0.0767318",
                "val_iou_divider": "0.230195",
                "val_iou_ped_crossing": "0",
                "val_iou_boundary": "0",
                "val_miou_0-12": "0.0767318",
                "lr": "0.0005",
            }
        ],
        "weights": {
            "tensors": 140,
            "names_sha256": "ca31ca9232ffb0d4b6342a5f8b88e0e020c6c5bf8700e36645607d00f25cc51d",
            "sha256": "806aa148282468043ce385f63db7489f32886c1ae4c125ebc1b0dbcaf733ab20",
        },
    },
    "concat": {
        "metrics": [
            {
                "epoch": "1",
                "step": "4",
                "complete": "1",
                "train_loss": "1.18494",
                "val_miou": "0.078776",
                "val_iou_divider": "0",
                "val_iou_ped_crossing": "0",
                "val_iou_boundary": "0.236328",
                "val_miou_0-12": "0.078776",
                "lr": "0.0005",
            },
            {
                "epoch": "2",
                "step": "6",
                "complete": "0",
                "train_loss": "1.1668",
                "val_miou": "0.078776",
                "val_iou_divider": "0",
                "val_iou_ped_crossing": "0",
                "val_iou_boundary": "0.236328",
                "val_miou_0-12": "0.078776",
                "lr": "0.0005",
            },
        ],
        "weights": {
            "tensors": 86,
            "names_sha256": "327128436953e51951497bb45f1b3cc5cffb43d66016e5a8be78ac51bb5f2940",
            "sha256": "9af1279f88ebeab0dfbe78006217cce9092f78699d297b25831d253113534c4e",
        },
    },
    "concat_eval": {
        "samples": 8,
        "iou": {"divider": 0.0, "ped_crossing": 0.0, "boundary": 0.236328125},
        "miou": 0.07877604166666667,
        "iou_by_band": {
            "0-12": {"divider": 0.0, "ped_crossing": 0.0, "boundary": 0.236328125, "mean": 0.07877604166666667}
        },
        "ap": {
            "divider": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "ped_crossing": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "boundary": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
        },
        "map": 0.0,
        "config": {
            "range_m": [24.0, 12.0],
            "resolution_m": 0.3,
            "canvas_px": [40, 80],
            "thresholds_m": [0.5, 1.0, 1.5],
            "step_m": 0.25,
            "interpolation": "all",
        },
        "sd_mode": "cached",
    },
    "concat_eval_sd_none": {
        "samples": 8,
        "iou": {"divider": 0.0, "ped_crossing": 0.0, "boundary": 0.236328125},
        "miou": 0.07877604166666667,
        "iou_by_band": {
            "0-12": {"divider": 0.0, "ped_crossing": 0.0, "boundary": 0.236328125, "mean": 0.07877604166666667}
        },
        "ap": {
            "divider": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "ped_crossing": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "boundary": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
        },
        "map": 0.0,
        "config": {
            "range_m": [24.0, 12.0],
            "resolution_m": 0.3,
            "canvas_px": [40, 80],
            "thresholds_m": [0.5, 1.0, 1.5],
            "step_m": 0.25,
            "interpolation": "all",
        },
        "sd_mode": "none",
    },
    "concat_eval_shifted": {
        "samples": 8,
        "iou": {"divider": 0.0, "ped_crossing": 0.0, "boundary": 0.236328125},
        "miou": 0.07877604166666667,
        "iou_by_band": {
            "0-12": {"divider": 0.0, "ped_crossing": 0.0, "boundary": 0.236328125, "mean": 0.07877604166666667}
        },
        "ap": {
            "divider": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "ped_crossing": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "boundary": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
        },
        "map": 0.0,
        "config": {
            "range_m": [24.0, 12.0],
            "resolution_m": 0.3,
            "canvas_px": [40, 80],
            "thresholds_m": [0.5, 1.0, 1.5],
            "step_m": 0.25,
            "interpolation": "all",
        },
        "sd_mode": "shifted",
        "sd_shift": {"dx_m": 1.5, "dy_m": -0.6, "dyaw_deg": 4.0},
    },
    "mae": {
        "metrics": [
            {
                "epoch": "1",
                "step": "4",
                "complete": "1",
                "train_loss": "1.15886",
                "val_miou": "0.0767318",
                "val_iou_divider": "0.230195",
                "val_iou_ped_crossing": "0",
                "val_iou_boundary": "0",
                "val_miou_0-12": "0.0767318",
                "val_masked_miou": "0.0806834",
                "val_masked_iou_divider": "0.24205",
                "val_masked_iou_ped_crossing": "0",
                "val_masked_iou_boundary": "0",
                "val_input_miou": "0.597488",
                "lr": "0.004",
            },
            {
                "epoch": "2",
                "step": "6",
                "complete": "0",
                "train_loss": "1.03937",
                "val_miou": "0.0767318",
                "val_iou_divider": "0.230195",
                "val_iou_ped_crossing": "0",
                "val_iou_boundary": "0",
                "val_miou_0-12": "0.0767318",
                "val_masked_miou": "0.0806834",
                "val_masked_iou_divider": "0.24205",
                "val_masked_iou_ped_crossing": "0",
                "val_masked_iou_boundary": "0",
                "val_input_miou": "0.597488",
                "lr": "0.004",
            },
        ],
        "weights": {
            "tensors": 105,
            "names_sha256": "0cdb3386c5e2541365a04743f5fe8f33b078726cd19fe5a54cd6a02889e7c731",
            "sha256": "fd8923476c9c6a127f7dd5b5bb0cb8c09601a95e0d4a5fe7d1d4314cf38a2698",
        },
    },
    "mae_eval": {
        "samples": 8,
        "iou": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0},
        "miou": 0.07673177083333334,
        "iou_by_band": {
            "0-12": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0, "mean": 0.07673177083333334}
        },
        "ap": {
            "divider": {"0.5": 0.0, "1": 0.0, "1.5": 0.009259259259259259},
            "ped_crossing": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            "boundary": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
        },
        "map": 0.0010288065843621398,
        "config": {
            "range_m": [24.0, 12.0],
            "resolution_m": 0.3,
            "canvas_px": [40, 80],
            "thresholds_m": [0.5, 1.0, 1.5],
            "step_m": 0.25,
            "interpolation": "all",
        },
        "sd_mode": "cached",
        "kind": "mae-pretrain",
        "mask": {
            "mode": "random",
            "ratio_range": [0.0, 0.7],
            "boundary_ratio_range": [0.0, 0.5],
            "grid_counts": [25, 20, 10, 8],
            "grid_count": 10,
            "seed": 0,
        },
        "masked_area": {
            "iou": {"divider": 0.24205026574182506, "ped_crossing": 0.0, "boundary": 0.0},
            "miou": 0.08068342191394169,
            "fraction": {"divider": 0.4336328125, "ped_crossing": 0.4336328125, "boundary": 0.262890625},
        },
        "input": {
            "iou": {"divider": 0.5440352961140336, "ped_crossing": 0.56, "boundary": 0.6884297520661157},
            "miou": 0.597488349393383,
            "iou_by_band": {
                "0-12": {
                    "divider": 0.5440352961140336,
                    "ped_crossing": 0.56,
                    "boundary": 0.6884297520661157,
                    "mean": 0.597488349393383,
                }
            },
        },
    },
    "refine": {
        "metrics": [
            {
                "epoch": "1",
                "step": "4",
                "complete": "1",
                "train_loss": "1.19832",
                "val_miou": "0.0771098",
                "val_iou_divider": "0.230339",
                "val_iou_ped_crossing": "0",
                "val_iou_boundary": "0.000990099",
                "val_miou_0-12": "0.0771098",
                "val_miou_S": "0.0767318",
                "val_iou_S_divider": "0.230195",
                "val_iou_S_ped_crossing": "0",
                "val_iou_S_boundary": "0",
                "lr": "0.0005",
            },
            {
                "epoch": "2",
                "step": "6",
                "complete": "0",
                "train_loss": "1.11857",
                "val_miou": "0.0770697",
                "val_iou_divider": "0.230219",
                "val_iou_ped_crossing": "0",
                "val_iou_boundary": "0.000990099",
                "val_miou_0-12": "0.0770697",
                "val_miou_S": "0.0767318",
                "val_iou_S_divider": "0.230195",
                "val_iou_S_ped_crossing": "0",
                "val_iou_S_boundary": "0",
                "lr": "0.0005",
            },
        ],
        "weights": {
            "tensors": 245,
            "names_sha256": "4a4270a7f2b6f6cd1fb9ac5de189fb6404fcb04d6e81390d912bc1cae350e301",
            "sha256": "083c5013eccd0d072c053b6b3b10a4c2289d5f5dc2362ebc9fa55c64ced4f7c4",
        },
    },
    "refine_eval": {
        "S": {
            "samples": 8,
            "iou": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0},
            "miou": 0.07673177083333334,
            "iou_by_band": {
                "0-12": {"divider": 0.2301953125, "ped_crossing": 0.0, "boundary": 0.0, "mean": 0.07673177083333334}
            },
            "ap": {
                "divider": {"0.5": 0.0, "1": 0.0, "1.5": 0.05555555555555555},
                "ped_crossing": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
                "boundary": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            },
            "map": 0.006172839506172839,
            "config": {
                "range_m": [24.0, 12.0],
                "resolution_m": 0.3,
                "canvas_px": [40, 80],
                "thresholds_m": [0.5, 1.0, 1.5],
                "step_m": 0.25,
                "interpolation": "all",
            },
            "sd_mode": "cached",
        },
        "S+H": {
            "samples": 8,
            "iou": {"divider": 0.2302189210320563, "ped_crossing": 0.0, "boundary": 0.0009900990099009901},
            "miou": 0.0770696733473191,
            "iou_by_band": {
                "0-12": {
                    "divider": 0.2302189210320563,
                    "ped_crossing": 0.0,
                    "boundary": 0.0009900990099009901,
                    "mean": 0.0770696733473191,
                }
            },
            "ap": {
                "divider": {"0.5": 0.0, "1": 0.0, "1.5": 0.011111111111111112},
                "ped_crossing": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
                "boundary": {"0.5": 0.0, "1": 0.0, "1.5": 0.0},
            },
            "map": 0.0012345679012345679,
            "config": {
                "range_m": [24.0, 12.0],
                "resolution_m": 0.3,
                "canvas_px": [40, 80],
                "thresholds_m": [0.5, 1.0, 1.5],
                "step_m": 0.25,
                "interpolation": "all",
            },
            "sd_mode": "cached",
        },
    },
    "refine_predict": {
        "pred.npy": "79972c45ab372a71820b819b3e32c0b30b4dd8aa886edc19cac93cb5ca07ad2d",
        "pred_S.npy": "84a1b314e657645983256adaf2a4ce173eb254690218ee00814c450cf4829c40",
    },
}


# -- the pins -----------------------------------------------------------------------------------------


def test_sd_run(sd_run):
    assert observe_run(sd_run) == EXPECTED["sd"]


def test_sd_run_eval(sd_run, caches):
    assert evaluate(sd_run, caches.val) == EXPECTED["sd_eval"]
    assert evaluate(sd_run, caches.val, "--sd", "none") == EXPECTED["sd_eval_sd_none"]
    shifted = ["--sd", "shifted", "--shift-m", "1.5,-0.6", "--shift-yaw", "4", "--realism"]
    assert evaluate(sd_run, caches.val, *shifted) == EXPECTED["sd_eval_shifted_realism"]


def test_sd_run_predict(sd_run, caches, tmp_path):
    assert predictions(sd_run, caches.val, tmp_path / "pred") == EXPECTED["sd_predict"]


def test_sd_resume_continues_exactly(caches, root):
    out = train_sd(caches, root.tiny, root.path / "sd-resumed", RESUME_AT)
    assert observe_run(out) == EXPECTED["sd_stopped"]
    common = ["--train-cache", caches.train, "--val-cache", caches.val, "--max-steps", STEPS, "--out", out]
    pmapnet("train", *common, "--resume", *CPU)
    resumed = observe_run(out)
    # the stopped run's partial row, then exactly the uninterrupted run's rows; the same weights
    assert resumed["metrics"] == EXPECTED["sd_stopped"]["metrics"] + EXPECTED["sd"]["metrics"]
    assert resumed["weights"] == EXPECTED["sd"]["weights"]


def test_concat_noise_run(caches, root):
    out = train_sd(caches, root.tiny, root.path / "concat", STEPS, *CONCAT_FLAGS)
    assert observe_run(out) == EXPECTED["concat"]
    assert evaluate(out, caches.val) == EXPECTED["concat_eval"]
    assert evaluate(out, caches.val, "--sd", "none") == EXPECTED["concat_eval_sd_none"]
    shifted = ["--sd", "shifted", "--shift-m", "1.5,-0.6", "--shift-yaw", "4"]
    assert evaluate(out, caches.val, *shifted) == EXPECTED["concat_eval_shifted"]


def test_mae_pretrain_run(mae_run, caches):
    assert observe_run(mae_run) == EXPECTED["mae"]
    assert evaluate(mae_run, caches.val) == EXPECTED["mae_eval"]


def test_refine_run(refine_run, caches, tmp_path):
    assert observe_run(refine_run) == EXPECTED["refine"]
    result = evaluate(refine_run, caches.val)
    assert set(result) == {"S", "S+H"}
    assert result["S"] == EXPECTED["refine_eval"]["S"]
    assert result["S+H"] == EXPECTED["refine_eval"]["S+H"]
    assert predictions(refine_run, caches.val, tmp_path / "pred") == EXPECTED["refine_predict"]


# -- regenerating EXPECTED ----------------------------------------------------------------------------


def record(base: Path) -> dict[str, Any]:
    """Every pinned value, computed as the tests compute them (runs and caches under ``base``)."""

    class _TmpPaths:  # what tiny_caches needs of pytest's tmp_path_factory
        def getbasetemp(self) -> Path:
            return base

    caches = tiny_caches(_TmpPaths())
    (base / "tiny.toml").write_text(TINY_TOML)
    (base / "mae-tiny.toml").write_text(MAE_TINY_TOML)
    root = SimpleNamespace(path=base, tiny=base / "tiny.toml", mae=base / "mae-tiny.toml")
    got: dict[str, Any] = {}
    sd = train_sd(caches, root.tiny, base / "sd", STEPS)
    got["sd"] = observe_run(sd)
    got["sd_eval"] = evaluate(sd, caches.val)
    got["sd_eval_sd_none"] = evaluate(sd, caches.val, "--sd", "none")
    shifted = ["--sd", "shifted", "--shift-m", "1.5,-0.6", "--shift-yaw", "4", "--realism"]
    got["sd_eval_shifted_realism"] = evaluate(sd, caches.val, *shifted)
    got["sd_predict"] = predictions(sd, caches.val, base / "sd-pred")
    got["sd_stopped"] = observe_run(train_sd(caches, root.tiny, base / "sd-stopped", RESUME_AT))
    concat = train_sd(caches, root.tiny, base / "concat", STEPS, *CONCAT_FLAGS)
    got["concat"] = observe_run(concat)
    got["concat_eval"] = evaluate(concat, caches.val)
    got["concat_eval_sd_none"] = evaluate(concat, caches.val, "--sd", "none")
    shifted = ["--sd", "shifted", "--shift-m", "1.5,-0.6", "--shift-yaw", "4"]
    got["concat_eval_shifted"] = evaluate(concat, caches.val, *shifted)
    mae = base / "mae"
    common = ["--train-cache", caches.train, "--val-cache", caches.val, "--max-steps", STEPS, "--out", mae]
    pmapnet("pretrain-mae", *common, "--config", root.mae, "--checkpoint-every", "2", *CPU)
    got["mae"] = observe_run(mae)
    got["mae_eval"] = evaluate(mae, caches.val)
    refine = train_sd(caches, root.tiny, base / "refine", STEPS, "--refine", mae)
    got["refine"] = observe_run(refine)
    got["refine_eval"] = evaluate(refine, caches.val)
    got["refine_predict"] = predictions(refine, caches.val, base / "refine-pred")
    return got


if __name__ == "__main__":  # prints the EXPECTED literal from the code on sys.path (see the docstring)
    import pprint
    import sys
    import tempfile

    import pmapnet as _package

    print(f"# recorded from {Path(_package.__file__).parent}", file=sys.stderr)
    with (
        one_thread(),
        tempfile.TemporaryDirectory(prefix="pmapnet-regression-") as tmp,
        contextlib.redirect_stdout(sys.stderr),  # the commands' own output
    ):
        got = record(Path(tmp))
    print("EXPECTED: dict[str, Any] = " + pprint.pformat(got, width=120, sort_dicts=False))
