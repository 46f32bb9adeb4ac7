"""The far-seeing benchmark: does the SD prior help beyond the (simulated) sensor range, as a raster, as
polyline tokens with their OSM attributes, or both? Made to decide: several seeds per variant and paired
intervals. On real maps we have.

Data: the real Argoverse 2 Pittsburgh log in fixtures/ (HD map: ground truth) and the OSM SD map of
Pittsburgh (fixtures/av2_sd/PIT.geojson). Patches of 120 x 60 m (--range 240x60: 240 x 60 m) at 0.3 m are
sampled along the HD lanes every --spacing metres; the map is cut by a north-south line into two halves
and a patch is kept for training only if its whole footprint (the rotated patch rectangle) lies west of
the line, for validation only if it lies wholly east of it, so no training footprint overlaps a
validation one. The caches are built with --sd-vectors (the raster and the tokens of the same poses)
and --instances --directions (the targets of P-MapNet's embedding and direction heads, which the vector
post-processing reads).

BEV input: the `observed` source, a SIMULATION of onboard perception built from the ground truth (visible
only within 30 m ahead and behind, with instance dropout, occlusion, blur and false positives; see
pmapnet.models.bev). Variants (configs/cpu-small.toml, the same steps, batch and seeds for each): `none`
(no SD), `cross-attn raster` (P-MapNet), `cross-attn tokens` (model.sd_input tokens), `cross-attn both`
and `tokens, no attributes` (tokens with model.token_attributes false: geometry only, so the difference
to `cross-attn tokens` is what the OSM attributes buy). Each is trained once per seed (--seeds N: seeds
0..N-1) and evaluated on the clean validation cache (and, with --misaligned, on one whose SD prior
carries a fixed seeded misalignment of 2 m / 3°).

The table: per variant the mean ± standard deviation over seeds of mIoU overall and per band, and of the
vector mAP of the post-processed heads (pmapnet.vectorize) under MapTR's and P-MapNet's protocols
(sdprior.metrics.vector_eval; against the HD map's own polylines cut to the patch); then the PAIRED
difference to `none` per band and protocol: for each seed, variant minus `none` (trained with the same seed,
scored on the same validation patches), and a 95 % Student's t-interval over the seeds of those
differences (n - 1 degrees of freedom; :func:`paired_interval`). A variant is "better"/"worse" than
`none` only when the interval excludes 0. A t-interval over seeds rather than a bootstrap over patches:
the patches of one run share its weights, so they are not independent draws of what a seed changes.

Writes <work>/far_seeing.md (the table) and <work>/far_seeing.png (the first seed's predictions vs GT)
and prints the table. Usage: .venv/bin/python benchmarks/far_seeing.py [--steps 25] [--seeds 3]
[--val-stride 3] [--range 120x60|240x60] [--misaligned] [--spacing 4] [--work benchmarks/_work/far_seeing]

Budget: the default (--steps 25 --seeds 3 --val-stride 3, 15 runs) is sized from a measured per-step cost
to stay within about 60 minutes on 2 shared CPU cores, and is far too short to learn much
(docs/far_seeing.md: the costs it was set from); on a GPU use e.g. --steps 3000 --seeds 5 --batch-size 8
--val-stride 1 (ibid.).

--hd-prior adds the HD-prior part (P-MapNet's S+H), on the same split and after the part above (whose
runs it reuses when they are done): the masked autoencoder of configs/cpu-small.toml ([mae]) is
pre-trained on ground truth alone with `random`, `grid` and `none` masking (the same --mae-steps, seed
and batch for each; GT patches of the WEST half only, every --spacing/2 m along the lanes), then put after
the `cross-attn raster` SD model of the first seed above (--init-sd) and trained end to end for
--refine-steps. Compared: S (the SD model alone), S continued for the same --refine-steps alone (a control: does refinement beat just
training longer?), and per mask the refined S+H and that run's own S branch. Measures: mIoU overall
and per band, and realism without learned weights (sdprior.metrics.realism: divider skeleton-length
ratio prediction/GT and divider fragments per 100 m of GT divider, GT's own rate as the reference).
Writes <work>/far_seeing_hd.md and <work>/far_seeing_hd.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
LOG = REPO / "fixtures" / "av2" / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
PIT_GEOJSON = REPO / "fixtures" / "av2_sd" / "PIT.geojson"
BIN = Path(sys.executable).parent
#: the run configuration every variant trains with (its [model.observed] is the simulated sensor)
CONFIG = REPO / "configs" / "cpu-small.toml"
RANGE, RES = (120.0, 60.0), 0.3
NOISE_XY_M, NOISE_YAW_DEG = 2.0, 3.0
DEFAULT_WORK = REPO / "benchmarks" / "_work" / "far_seeing"
#: training steps per run and validation-patch stride of the default budget (docs/far_seeing.md: how set)
DEFAULT_STEPS = 25
DEFAULT_VAL_STRIDE = 3

#: (name, fusion, model.sd_input, OSM attributes embedded); every variant trains without SD noise
VARIANTS = (
    ("none", "none", "raster", True),
    ("cross-attn raster", "cross-attn", "raster", True),
    ("cross-attn tokens", "cross-attn", "tokens", True),
    ("cross-attn both", "cross-attn", "both", True),
    ("tokens, no attributes", "cross-attn", "tokens", False),
)
#: the variant every other is compared with (paired: same seeds, same validation patches)
BASELINE = "none"


def run(*argv: object, quiet: bool = True) -> str:
    """Run a command of this environment; its stdout (stderr shown on failure)."""
    cmd = [str(a) for a in argv]
    done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    if done.returncode != 0:
        sys.exit(f"far_seeing: {' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    if not quiet:
        print(done.stdout, end="")
    return done.stdout


def footprints(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 2) city-frame corners of each pose's patch (RANGE: 120 x 60 m, or --range)."""
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * np.array(RANGE) / 2
    yaw = np.radians(poses[:, 2])
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = poses[:, None, 0] + cos * half[:, 0] - sin * half[:, 1]
    y = poses[:, None, 1] + sin * half[:, 0] + cos * half[:, 1]
    return np.stack([x, y], axis=-1)


def spatial_split(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Rows whose footprint lies wholly west / east of the north-south line that balances the two sides."""
    corners = footprints(poses)
    lo, hi = corners[..., 0].min(axis=1), corners[..., 0].max(axis=1)
    best = (0, 0.0)
    for line in np.linspace(poses[:, 0].min(), poses[:, 0].max(), 200):
        n = min(int((hi <= line).sum()), int((lo >= line).sum()))
        if n > best[0]:
            best = (n, float(line))
    line = best[1]
    return np.flatnonzero(hi <= line), np.flatnonzero(lo >= line), line


def write_poses(path: Path, poses: np.ndarray, prefix: str) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["x", "y", "yaw_deg", "city", "sample_id"])
        for i, (x, y, yaw) in enumerate(poses):
            writer.writerow([f"{x:.4f}", f"{y:.4f}", f"{yaw:.4f}", "PIT", f"{prefix}{i:05d}"])


def build_data(work: Path, spacing: float, misaligned: bool = True, val_stride: int = 1) -> dict[str, Path]:
    """The store and the caches: training patches (west), validation patches (east; every ``val_stride``-th
    of them), and with ``misaligned`` the validation patches with a misaligned SD prior."""
    from sdprior.hdmap import load_hdmap, sample_lane_poses

    store = work / "PIT.parquet"
    if not store.exists():
        run(BIN / "sdprior", "extract", "--city", "PIT", "--osm", PIT_GEOJSON, "--out", store)
    poses = sample_lane_poses(load_hdmap(LOG), spacing_m=spacing, seed=0)
    train_rows, val_rows, line = spatial_split(poses)
    print(
        f"lane patches every {spacing:g} m: {len(poses)}; split at x = {line:.1f} m (PIT city frame): "
        f"{len(train_rows)} train (west), {len(val_rows)} validation (east), footprints disjoint"
    )
    write_poses(work / "train.csv", poses[train_rows], "train")
    write_poses(work / "val.csv", poses[val_rows[::val_stride]], "val")
    caches = {"train": work / "train", "val": work / "val", "val-noisy": work / "val-noisy"}
    common = ["--hdmap", LOG, "--sdmap", store, "--range", range_text(), "--res", RES]
    common += ["--instances", "--directions", "--sd-vectors"]
    noise = ["--noise-xy", NOISE_XY_M, "--noise-yaw", NOISE_YAW_DEG, "--seed", 1]
    for key, poses_csv, extra in (("train", "train.csv", []), ("val", "val.csv", []), ("val-noisy", "val.csv", noise)):
        if key == "val-noisy" and not misaligned:
            del caches[key]
        elif not _cache_matches(caches[key], work / poses_csv):
            shutil.rmtree(caches[key], ignore_errors=True)  # other poses, or without SD vectors or directions
            run(BIN / "sdprior", "cache", "--poses", work / poses_csv, *common, *extra, "--out", caches[key])
            # what was made from the old cache is stale: runs (training cache) or their scores (validation)
            if key == "train":
                shutil.rmtree(work / "runs", ignore_errors=True)
            for stale in work.glob(f"runs/*/eval-{key}.json"):
                stale.unlink()
            shutil.rmtree(work / "predict", ignore_errors=True)
    return caches


def _cache_matches(cache: Path, poses_csv: Path) -> bool:
    """Whether ``cache`` was built (with SD vectors and direction targets) from the poses in ``poses_csv``,
    same sample ids."""
    from sdprior.cache import CacheDataset

    if not (cache / "manifest.json").exists() or not (cache / "sd_vectors.parquet").exists():
        return False
    with poses_csv.open() as f:
        ids = [row["sample_id"] for row in csv.DictReader(f)]
    built = CacheDataset(cache, arrays=[])
    return built.config.directions and list(built.sample_ids) == ids


def eval_keys(caches: dict[str, Path]) -> list[str]:
    """The validation caches every run is scored on: clean, and misaligned with --misaligned."""
    return [k for k in ("val", "val-noisy") if k in caches]


def range_text() -> str:
    return f"{RANGE[0]:g}x{RANGE[1]:g}"


def run_name(variant: str, seed: int) -> str:
    return f"{variant.replace(', ', '-').replace(' ', '-')}-s{seed}"


def train_and_eval(work: Path, caches: dict[str, Path], args: argparse.Namespace) -> list[dict]:
    """One row per (variant, seed): each variant trained once per seed (the same seeds for all), evaluated
    on the clean and the misaligned validation caches; runs and evaluations are reused when done."""
    rows = []
    grid_flags = [] if RANGE == (120.0, 60.0) else ["--set", f"data.range_m=[{RANGE[0]:g}, {RANGE[1]:g}]"]
    for seed in args.seeds:
        for name, fusion, sd_input, attributes in VARIANTS:
            run_dir = work / "runs" / run_name(name, seed)
            extra = ["--sd-input", sd_input] if fusion != "none" else []
            if not attributes:
                extra += ["--set", "model.token_attributes=false"]
            # no validation while training (--val-every-epochs 0): `pmapnet eval` below scores every run once
            seconds = _train_once(
                run_dir,
                [BIN / "pmapnet", "train", "--train-cache", caches["train"], "--val-cache", caches["val"],
                 "--config", CONFIG, "--fusion", fusion, "--bev", "observed", *extra, *grid_flags,
                 "--max-steps", args.steps, "--batch-size", args.batch_size, "--seed", seed, "--val-every-epochs", 0,
                 "--out", run_dir, "--quiet"],
            )  # fmt: skip
            row = {"variant": name, "fusion": fusion, "seed": seed, "train_s": seconds, "run": run_dir}
            for key in eval_keys(caches):
                row[key] = _evaluate_once(run_dir, key, caches[key])
            rows.append(row)
            misaligned = f", misaligned {pct(row['val-noisy']['miou'])}" if "val-noisy" in row else ""
            print(
                f"  {name} (seed {seed}): trained in {seconds:.0f} s; clean: mIoU {pct(row['val']['miou'])}, vector "
                f"mAP {pct(row['val']['vector']['map'])} (MapTR) / {pct(row['val']['vector_pmapnet']['map'])} "
                f"(P-MapNet){misaligned}"
            )
    return rows


#: the vector AP protocols of the table: (result key, protocol, its name in the table)
VECTOR_PROTOCOLS = (("vector", "maptr", "MapTR"), ("vector_pmapnet", "pmapnet", "P-MapNet"))


def _evaluate_once(run_dir: Path, key: str, cache: Path) -> dict:
    """``pmapnet eval`` of a run on one validation cache (kept with the run, so that a rerun only redoes
    what is missing): the raster IoU, the vector AP under MapTR's protocol of the vectors the eval
    post-processes (``"vector"``), and P-MapNet's protocol scored on the same vectors (``"vector_pmapnet"``)."""
    saved = run_dir / f"eval-{key}.json"
    if saved.exists():
        return json.loads(saved.read_text())
    from sdprior.atomicio import write_json_atomic
    from sdprior.cache import CacheDataset
    from sdprior.metrics.vector_eval import evaluate_vectors
    from sdprior.vectors import cache_gt_vectors, read_vectors

    vectors = run_dir / f"vectors-{key}.parquet"
    evaluation = [BIN / "pmapnet", "eval", "--run", run_dir, "--cache", cache, "--json", "--fps-runs", 0, "--no-ap"]
    result = json.loads(run(*evaluation, "--vectors", "--protocol", "maptr", "--vectors-out", vectors))
    val = CacheDataset(cache, arrays=[])
    result["vector_pmapnet"] = evaluate_vectors(
        read_vectors(vectors, "pred"), cache_gt_vectors(val, val.grid), protocol="pmapnet", range_m=RANGE
    )
    write_json_atomic(saved, result)
    return result


def picture(work: Path, caches: dict[str, Path], rows: list[dict], n_samples: int = 3) -> Path:
    """far_seeing.png: for a few validation patches, SD prior | observed BEV (simulated) | each variant's
    prediction | ground truth, the classes coloured as sdprior's pictures colour them."""
    import cv2

    from pmapnet.config import load_config
    from sdprior.cache import CacheDataset
    from sdprior.raster.png import render_sample

    observed_cfg = load_config(CONFIG).model.observed  # the simulation every variant was trained with
    val = CacheDataset(caches["val"])
    picks = np.linspace(0, len(val) - 1, n_samples).round().astype(int)
    preds = {}
    for row in rows:
        out = work / "predict" / row["run"].name
        if not (out / "vectors.parquet").exists():  # with the vectors drawn over prediction and GT, 3 PNGs
            argv = [BIN / "pmapnet", "predict", "--run", row["run"], "--cache", caches["val"], "--out", out]
            run(*argv, "--vectors", "--png", "--png-limit", 3)
        preds[row["variant"]] = np.load(out / "pred.npy", mmap_mode="r")

    def one_hot(prob: np.ndarray) -> np.ndarray:
        arg = np.asarray(prob, dtype=np.float32).argmax(axis=0)
        return (arg[None] == np.arange(1, 4)[:, None, None]).astype(np.uint8)

    tiles_rows = []
    for i in picks:
        sample = val[int(i)]
        tiles = [_labelled(render_sample(sample["sd"]), "SD prior (OSM)")]
        x = val.grid.column_x()
        visible = (x >= -observed_cfg.range_behind_m) & (x <= observed_cfg.range_ahead_m)
        observed = sample["gt"] * visible[None, None, :]
        sensor = f"simulated sensor range: GT {-observed_cfg.range_behind_m:g} <= x <= {observed_cfg.range_ahead_m:g} m"
        tiles.append(_labelled(render_sample(observed), sensor))
        for name, pred in preds.items():
            tiles.append(_labelled(render_sample(one_hot(pred[int(i)])), f"pred: {name}"))
        tiles.append(_labelled(render_sample(sample["gt"]), "ground truth"))
        gap = np.full((tiles[0].shape[0], 6, 3), 255, np.uint8)
        tiles_rows.append(np.concatenate([t for tile in tiles for t in (tile, gap)][:-1], axis=1))
    sep = np.full((6, tiles_rows[0].shape[1], 3), 255, np.uint8)
    image = np.concatenate([r for row in tiles_rows for r in (row, sep)][:-1], axis=0)
    path = work / "far_seeing.png"
    cv2.imwrite(str(path), image)  # render_sample draws BGR, as OpenCV writes it
    return path


def pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def band(result: dict, label: str) -> float | None:
    return result["iou_by_band"].get(label, {}).get("mean")


def paired_interval(differences: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high) of the paired differences (one per seed: variant minus baseline, trained with the
    same seed and scored on the same patches): Student's t-interval over the seeds (n - 1 degrees of
    freedom). With one seed the interval is unbounded (-inf, inf): a single run decides nothing."""
    from scipy.special import stdtrit  # Student's t quantile (scipy.stats would cost seconds to import)

    d = np.asarray(differences, dtype=np.float64)
    if d.size == 0 or not np.isfinite(d).all():
        raise ValueError(f"paired differences must be finite numbers, at least one; got {list(differences)!r}")
    mean = float(d.mean())
    if d.size < 2:
        return mean, -math.inf, math.inf
    half = float(stdtrit(d.size - 1, 0.5 + level / 2) * d.std(ddof=1) / math.sqrt(d.size))
    return mean, mean - half, mean + half


def verdict(low: float, high: float) -> str:
    """ "better" / "worse" when the interval excludes 0, else "no difference shown"."""
    return "better" if low > 0 else "worse" if high < 0 else "no difference shown"


def bands_of(rows: list[dict]) -> list[str]:
    """The distance bands the evaluations report, in order ("0-30", "30-60", ...)."""
    labels = rows[0]["val"]["iou_by_band"].keys()
    return sorted(labels, key=lambda b: float(b.split("-")[0]))


Score = Callable[[dict], "float | None"]


def _metrics(rows: list[dict]) -> list[tuple[str, Score]]:
    """The table's columns: (header, score of one evaluation): mIoU, mIoU per distance band, and the vector
    mAP under each of :data:`VECTOR_PROTOCOLS` (None where an evaluation lacks it)."""

    def miou(result: dict) -> float | None:
        return result["miou"]

    def of_band(label: str) -> Score:
        return lambda result: band(result, label)

    def vector_map(field: str) -> Score:
        return lambda result: result.get(field, {}).get("map")

    columns: list[tuple[str, Score]] = [("mIoU", miou)]
    columns += [(f"{b.replace('-', '–')} m", of_band(b)) for b in bands_of(rows)]
    columns += [(f"vector mAP {name}", vector_map(field)) for field, _, name in VECTOR_PROTOCOLS]
    return columns


def _seed_scores(rows: list[dict], variant: str, key: str, score: Score) -> dict[int, float]:
    """seed -> ``score`` (a column of :func:`_metrics`) of ``variant``'s evaluation on ``key``."""
    out = {}
    for r in rows:
        if r["variant"] == variant:
            value = score(r[key])
            out[r["seed"]] = float("nan") if value is None else float(value)
    return out


def _mean_sd(values: Sequence[float]) -> str:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if not v.size:
        return "–"
    spread = f" ± {100 * v.std(ddof=1):.1f}" if v.size > 1 else ""
    return f"{100 * v.mean():.1f}{spread}"


def table(rows: list[dict], args: argparse.Namespace, n_train: int, n_val: int) -> str:
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    columns = _metrics(rows)
    names = [name for name, _ in columns]
    out = []
    titles = {"val": "clean SD prior", "val-noisy": f"SD misaligned {NOISE_XY_M:g} m / {NOISE_YAW_DEG:g}°"}
    for key, title in ((k, titles[k]) for k in titles if all(k in r for r in rows)):
        out.append(f"**Validation, {title}: mean ± standard deviation over seeds (mIoU %, vector mAP %)**\n")
        out.append("| variant | " + " | ".join(names) + " |\n|---|" + "---|" * len(names) + "\n")
        for v in variants:
            cells = [_mean_sd(list(_seed_scores(rows, v, key, score).values())) for _, score in columns]
            out.append(f"| {v} | " + " | ".join(cells) + " |\n")
        comparisons = [(v, BASELINE) for v in variants if v != BASELINE]
        heading = f"Paired difference to `{BASELINE}`"
        out.append(_paired_table(rows, key, title, heading, comparisons, columns))
        if {ATTRIBUTES_ON, ATTRIBUTES_OFF} <= set(variants):
            heading = f"What the OSM attributes buy: `{ATTRIBUTES_ON}` minus `{ATTRIBUTES_OFF}`, paired"
            out.append(_paired_table(rows, key, title, heading, [(ATTRIBUTES_ON, ATTRIBUTES_OFF)], columns))
    pairs = len(variants) - 1 + int({ATTRIBUTES_ON, ATTRIBUTES_OFF} <= set(variants))
    intervals = pairs * len(columns)
    out.append(
        f"Many intervals ({intervals} per validation cache): at 95 % each, about {0.05 * intervals:.1f} of them "
        "would exclude 0 by chance alone if no variant differed from another, so a lone 'better'/'worse' "
        "is weak evidence.\n\n"
    )
    seconds = sum(r["train_s"] for r in rows)
    out.append(
        f"Pittsburgh AV2 log, {n_train} training / {n_val} validation patches (spatially disjoint halves), "
        f"{range_text()} m @{RES:g} m, BEV = observed (**simulated** perception, 30 m range), configs/cpu-small.toml, "
        f"{args.steps} steps × batch {args.batch_size} per run, seeds {', '.join(map(str, args.seeds))} (every variant "
        f"the same seeds); bands by |x| ahead/behind; interval: Student's t over the {len(args.seeds)} seeds' "
        f"paired differences; vector mAP: the post-processed heads (pmapnet.vectorize, default parameters) "
        f"against the HD map's polylines cut to the patch, MapTR's protocol and P-MapNet's (sdprior "
        f"eval-vectors; mean over classes and the 0.5/1.0/1.5 m thresholds). Training {seconds:.0f} s in all.\n"
    )
    return "".join(out)


#: the pair of variants whose paired difference is what the OSM attributes buy
ATTRIBUTES_ON, ATTRIBUTES_OFF = "cross-attn tokens", "tokens, no attributes"


def _paired_table(
    rows: list[dict],
    key: str,
    title: str,
    heading: str,
    comparisons: Sequence[tuple[str, str]],
    columns: Sequence[tuple[str, Score]],
) -> str:
    """One table of paired differences (variant minus reference, same seeds, same patches) with their 95 %
    intervals over the seeds, one row per (variant, reference) of ``comparisons``."""
    names = [name for name, _ in columns]
    out = [
        f"\n**{heading} ({title}; points, mean [95 % interval]; better/worse only when the interval excludes 0)**\n",
        "| variant | " + " | ".join(names) + " |\n|---|" + "---|" * len(names) + "\n",
    ]
    for variant, reference in comparisons:
        cells = []
        for _, score in columns:
            base, mine = _seed_scores(rows, reference, key, score), _seed_scores(rows, variant, key, score)
            seeds = [s for s in mine if s in base and np.isfinite(mine[s]) and np.isfinite(base[s])]
            if not seeds:
                cells.append("–")
                continue
            mean, lo, hi = paired_interval([mine[s] - base[s] for s in seeds])
            cells.append(f"{100 * mean:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] {verdict(lo, hi)}")
        out.append(f"| {variant} | " + " | ".join(cells) + " |\n")
    return "".join(out) + "\n"


# -- HD prior (--hd-prior) ------------------------------------------------------------------------------

#: MAE pre-training masks compared
MAE_MASKS = ("random", "grid", "none")


def build_pretrain_cache(work: Path, split_spacing: float, spacing: float) -> Path:
    """GT patches of the WEST half only (the training side), every ``spacing`` metres along the lanes; the
    split line is the SD part's (its patches every ``split_spacing`` metres)."""
    from sdprior.hdmap import load_hdmap, sample_lane_poses

    hdmap = load_hdmap(LOG)
    line = spatial_split(sample_lane_poses(hdmap, spacing_m=split_spacing, seed=0))[2]
    poses = sample_lane_poses(hdmap, spacing_m=spacing, seed=0)
    corners = footprints(poses)
    west = np.flatnonzero(corners[..., 0].max(axis=1) <= line)
    out = work / "pretrain"
    if not (out / "manifest.json").exists():
        write_poses(work / "pretrain.csv", poses[west], "pre")
        common = ["--hdmap", LOG, "--sdmap", work / "PIT.parquet", "--range", range_text(), "--res", RES, "--instances"]
        run(BIN / "sdprior", "cache", "--poses", work / "pretrain.csv", *common, "--out", out)
    print(f"MAE pre-training: {len(west)} GT patches of the west half, every {spacing:g} m (split at x = {line:.1f} m)")
    return out


def _train_once(run_dir: Path, argv: list[object], start_from: Path | None = None) -> float:
    """Run ``argv`` (a pmapnet training command writing ``run_dir``) unless it finished before (its ``done``
    marker holds the seconds it took); ``start_from``: a finished run copied to ``run_dir`` first (the
    command then resumes it). Returns the seconds."""

    done = run_dir / "done"
    if not done.exists():
        shutil.rmtree(run_dir, ignore_errors=True)
        if start_from is not None:
            shutil.copytree(start_from, run_dir)
            (run_dir / "done").unlink(missing_ok=True)
        start = time.perf_counter()
        run(*argv)
        done.write_text(f"{time.perf_counter() - start:.1f}\n")
    return float(done.read_text())


def _predict_once(run_dir: Path, cache: Path, out: Path) -> Path:
    if not (out / "pred.npy").exists():
        run(BIN / "pmapnet", "predict", "--run", run_dir, "--cache", cache, "--out", out)
    return out


def _scores(pred_path: Path, val_cache: Path) -> dict:
    """mIoU / bands and realism of saved predictions (sdprior.metrics.evaluate, no AP)."""
    from sdprior.cache import CacheDataset
    from sdprior.metrics import evaluate

    val = CacheDataset(val_cache, arrays=["gt"])
    gt = np.stack([val[i]["gt"] for i in range(len(val))])
    pred = np.load(pred_path, mmap_mode="r")
    return evaluate(pred, gt, val.grid, ap=False, realism=True)


def hd_prior(work: Path, caches: dict[str, Path], args: argparse.Namespace) -> tuple[list[dict], str]:
    args.seed = args.seeds[0]  # the HD part is one seed: the first
    sd_run = work / "runs" / run_name("cross-attn raster", args.seed)
    pre_cache = build_pretrain_cache(work, args.spacing, args.spacing / 2)
    config = CONFIG
    common = ["--batch-size", args.batch_size, "--seed", args.seed, "--quiet"]
    rows = [{"variant": "S (cross-attn)", "pred": work / "predict" / sd_run.name / "pred.npy", "seconds": None}]
    # control: the SD model alone, trained --refine-steps more (an exact resume of a copy of its run)
    cont = work / "runs" / "cross-attn-continued"
    seconds = _train_once(
        cont,
        [BIN / "pmapnet", "train", "--train-cache", caches["train"], "--val-cache", caches["val"], "--out", cont,
         "--resume", "--max-steps", args.steps + args.refine_steps, "--quiet"],
        start_from=sd_run,
    )  # fmt: skip
    pred = _predict_once(cont, caches["val"], work / "predict" / "cross-attn-continued") / "pred.npy"
    rows.append({"variant": f"S, +{args.refine_steps} steps alone (control)", "pred": pred, "seconds": seconds})
    for mask in MAE_MASKS:
        mae_run = work / "runs" / f"mae-{mask}"
        pre_s = _train_once(
            mae_run,
            [BIN / "pmapnet", "pretrain-mae", "--train-cache", pre_cache, "--val-cache", caches["val"],
             "--config", config, "--mask", mask, "--max-steps", args.mae_steps, "--out", mae_run, *common],
        )  # fmt: skip
        last = list(csv.DictReader((mae_run / "metrics.csv").open()))[-1]
        refine_run = work / "runs" / f"refine-{mask}"
        ref_s = _train_once(
            refine_run,
            [BIN / "pmapnet", "train", "--train-cache", caches["train"], "--val-cache", caches["val"],
             "--config", config, "--fusion", "cross-attn", "--bev", "observed", "--refine", mae_run,
             "--init-sd", sd_run, "--max-steps", args.refine_steps, "--out", refine_run, *common],
        )  # fmt: skip
        out = _predict_once(refine_run, caches["val"], work / "predict" / f"refine-{mask}")
        masked = {k: last.get(k) for k in ("val_masked_miou", "val_input_miou", "val_miou")}
        rows.append({"variant": f"S+H, MAE mask {mask}", "pred": out / "pred.npy", "seconds": pre_s + ref_s,
                     "mae": masked, "mask": mask})  # fmt: skip
        rows.append({"variant": f"S of that run ({mask})", "pred": out / "pred_S.npy", "seconds": None})
        print(f"  MAE {mask}: pre-trained in {pre_s:.0f} s, refined in {ref_s:.0f} s")
    for row in rows:
        row["scores"] = _scores(row["pred"], caches["val"])
    return rows, hd_table(rows, args)


def _real(result: dict, key: str, label: str) -> float | None:
    value = result["realism"]["by_band"].get(label, {}).get(key, {}).get("divider")
    return None if value is None else float(value)


def _num(value: float | None, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def hd_table(rows: list[dict], args: argparse.Namespace) -> str:
    head = (
        "| variant | mIoU | 0–30 m | 30–60 m | divider length pred/GT 0–30 / 30–60 | "
        "divider fragments per 100 m 0–30 / 30–60 (GT) | MAE pre-training: masked-area mIoU (masked input) |\n"
        "|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for row in rows:
        r = row["scores"]
        gt_frag = [_real(r, "gt_fragments_per_100m", b) for b in ("0-30", "30-60")]
        frag = [_real(r, "fragments_per_100m", b) for b in ("0-30", "30-60")]
        length = [_real(r, "length_ratio", b) for b in ("0-30", "30-60")]
        mae = row.get("mae")
        pre = "" if not mae else f"{pct(_float(mae['val_masked_miou']))} ({pct(_float(mae['val_input_miou']))})"
        lines.append(
            f"| {row['variant']} | {pct(r['miou'])} | {pct(band(r, '0-30'))} | {pct(band(r, '30-60'))} | "
            f"{_num(length[0])} / {_num(length[1])} | {_num(frag[0], 1)} / {_num(frag[1], 1)} "
            f"({_num(gt_frag[0], 1)} / {_num(gt_frag[1], 1)}) | {pre} |"
        )
    note = (
        f"\nSame split and validation patches as the SD table; BEV = observed (**simulated** perception). "
        f"S: the `cross-attn` run above ({args.steps} steps). MAE: configs/cpu-small.toml [mae], pre-trained "
        f"{args.mae_steps} steps × batch {args.batch_size} on west-half GT only; S+H: that MAE after S "
        f"(--init-sd), {args.refine_steps} steps end to end, loss on the refined output, seed {args.seed}. "
        "mIoU in %; realism: sdprior.metrics.realism (skeleton of the arg-max prediction), divider class; "
        "the GT's own fragment rate in parentheses is what a perfect prediction scores.\n"
    )
    return head + "\n".join(lines) + "\n" + note


def _float(value: object) -> float | None:
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None


def hd_picture(work: Path, caches: dict[str, Path], rows: list[dict], n_samples: int = 3) -> Path:
    """far_seeing_hd.png: per validation patch, S | each S+H | ground truth."""
    import cv2

    from sdprior.cache import CacheDataset
    from sdprior.raster.png import render_sample

    val = CacheDataset(caches["val"])
    picks = np.linspace(0, len(val) - 1, n_samples).round().astype(int)
    shown = [r for r in rows if r["variant"].startswith(("S (", "S+H"))]
    preds = {r["variant"]: np.load(r["pred"], mmap_mode="r") for r in shown}
    lines = []
    for i in picks:
        tiles = []
        for name, pred in preds.items():
            arg = np.asarray(pred[int(i)], dtype=np.float32).argmax(axis=0)
            tiles.append(_labelled(render_sample((arg[None] == np.arange(1, 4)[:, None, None]).astype(np.uint8)), name))
        tiles.append(_labelled(render_sample(val[int(i)]["gt"]), "ground truth"))
        gap = np.full((tiles[0].shape[0], 6, 3), 255, np.uint8)
        lines.append(np.concatenate([t for tile in tiles for t in (tile, gap)][:-1], axis=1))
    sep = np.full((6, lines[0].shape[1], 3), 255, np.uint8)
    image = np.concatenate([r for row in lines for r in (row, sep)][:-1], axis=0)
    path = work / "far_seeing_hd.png"
    cv2.imwrite(str(path), image)  # render_sample draws BGR, as OpenCV writes it
    return path


def _labelled(image: np.ndarray, text: str) -> np.ndarray:
    import cv2

    strip = np.full((22, image.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([strip, image], axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK)
    parser.add_argument(
        "--steps", type=int, default=DEFAULT_STEPS, help=f"training steps per run (default {DEFAULT_STEPS})"
    )
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument(
        "--seeds", type=int, default=3, help="seeds per variant, 0..N-1 (default 3; at least 3 to decide)"
    )
    parser.add_argument(
        "--range", dest="range_m", default="120x60", help="patch XxY metres: 120x60 (default) or 240x60"
    )
    parser.add_argument(
        "--val-stride",
        type=int,
        default=DEFAULT_VAL_STRIDE,
        help=f"score every N-th validation patch (they overlap, 'spacing' m apart; default {DEFAULT_VAL_STRIDE})",
    )
    parser.add_argument(
        "--misaligned", action="store_true", help=f"also score on SD misaligned {NOISE_XY_M:g} m / {NOISE_YAW_DEG:g}°"
    )
    parser.add_argument("--spacing", type=float, default=4.0, help="lane-pose spacing, metres (default 4)")
    parser.add_argument("--hd-prior", action="store_true", help="also the HD-prior part (MAE pre-training, S vs S+H)")
    parser.add_argument("--mae-steps", type=int, default=300, help="MAE pre-training steps per mask (default 300)")
    parser.add_argument("--refine-steps", type=int, default=60, help="S+H fine-tuning steps (default 60)")
    args = parser.parse_args()
    global RANGE
    try:
        rx, ry = (float(v) for v in args.range_m.lower().split("x"))
    except ValueError:
        parser.error(f"--range must be XxY metres (120x60, 240x60); got {args.range_m!r}")
    RANGE = (rx, ry)
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    args.seeds = list(range(args.seeds))
    if RANGE != (120.0, 60.0) and args.work == DEFAULT_WORK:
        args.work = DEFAULT_WORK.with_name(f"far_seeing_{range_text()}")
    args.work.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    caches = build_data(args.work, args.spacing, args.misaligned, args.val_stride)
    n_train = len((args.work / "train.csv").read_text().splitlines()) - 1
    n_val = len((args.work / "val.csv").read_text().splitlines()) - 1
    rows = train_and_eval(args.work, caches, args)
    text = table(rows, args, n_train, n_val)
    (args.work / "far_seeing.md").write_text(text)
    print(text)
    print(f"picture: {picture(args.work, caches, [r for r in rows if r['seed'] == args.seeds[0]])}")
    if args.hd_prior:
        hd_start = time.perf_counter()
        hd_rows, hd_text = hd_prior(args.work, caches, args)
        (args.work / "far_seeing_hd.md").write_text(hd_text)
        print(hd_text)
        print(f"picture: {hd_picture(args.work, caches, hd_rows)}")
        print(f"HD-prior part {time.perf_counter() - hd_start:.0f} s")
    print(f"total {time.perf_counter() - start:.0f} s; table in {args.work / 'far_seeing.md'}")


if __name__ == "__main__":
    main()
