"""The far-seeing benchmark: does the SD prior help beyond the (simulated) sensor range, and does
cross-attention cope with SD misalignment better than concatenation? On real maps we have.

Data: the real Argoverse 2 Pittsburgh log in fixtures/ (HD map: ground truth) and the OSM SD map of
Pittsburgh (fixtures/av2_sd/PIT.geojson). Patches of 120 x 60 m at 0.3 m are sampled along the HD
lanes every --spacing metres; the map is cut by a north-south line into two halves and a patch is kept
for training only if its whole footprint (the rotated 120 x 60 m rectangle) lies west of the line, for
validation only if it lies wholly east of it, so no training footprint overlaps a validation one.

BEV input: the `observed` source, a SIMULATION of onboard perception built from the ground truth (visible
only within 30 m ahead and behind, with instance dropout, occlusion, blur and false positives; see
pmapnet.models.bev). Every variant gets the same budget (steps, batch, seed, config
configs/cpu-small.toml): `none` (no SD), `cnn-concat`, `cross-attn`, and `cross-attn` trained with
online SD misalignment noise (2 m / 3°). Each is evaluated on the clean validation cache and on one
whose SD rasters carry a fixed seeded misalignment of 2 m / 3°.

Writes <work>/far_seeing.md (the table) and <work>/far_seeing.png (predictions vs GT) and prints the
table. Usage: .venv/bin/python benchmarks/far_seeing.py [--steps 150] [--spacing 4] [--work benchmarks/_work/far_seeing]

--hd-prior adds the HD-prior part (P-MapNet's S+H), on the same split and after the part above (whose
runs it reuses when they are done): the masked autoencoder of configs/cpu-small.toml ([mae]) is
pre-trained on ground truth alone with `random`, `grid` and `none` masking (the same --mae-steps, seed
and batch for each; GT patches of the WEST half only, every --spacing/2 m along the lanes), then put after
the `cross-attn` SD model above (--init-sd) and trained end to end for --refine-steps. Compared: S (the SD
model alone), S continued for the same --refine-steps alone (a control: does refinement beat just
training longer?), and per mask the refined S+H and that run's own S branch. Measures: mIoU overall
and per band, and realism without learned weights (sdprior.metrics.realism: divider skeleton-length
ratio prediction/GT and divider fragments per 100 m of GT divider, GT's own rate as the reference).
Writes <work>/far_seeing_hd.md and <work>/far_seeing_hd.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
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

#: (name, fusion, trained with SD misalignment noise)
VARIANTS = (
    ("none", "none", False),
    ("cnn-concat", "cnn-concat", False),
    ("cross-attn", "cross-attn", False),
    ("cross-attn + noise", "cross-attn", True),
)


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
    """(N, 4, 2) city-frame corners of each pose's 120 x 60 m patch."""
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


def build_data(work: Path, spacing: float) -> dict[str, Path]:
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
    write_poses(work / "val.csv", poses[val_rows], "val")
    caches = {"train": work / "train", "val": work / "val", "val-noisy": work / "val-noisy"}
    common = ["--hdmap", LOG, "--sdmap", store, "--range", "120x60", "--res", RES, "--instances"]
    run(BIN / "sdprior", "cache", "--poses", work / "train.csv", *common, "--out", caches["train"])
    run(BIN / "sdprior", "cache", "--poses", work / "val.csv", *common, "--out", caches["val"])
    noise = ["--noise-xy", NOISE_XY_M, "--noise-yaw", NOISE_YAW_DEG, "--seed", 1]
    run(BIN / "sdprior", "cache", "--poses", work / "val.csv", *common, *noise, "--out", caches["val-noisy"])
    return caches


def train_and_eval(work: Path, caches: dict[str, Path], args: argparse.Namespace) -> list[dict]:
    rows = []
    for name, fusion, noisy in VARIANTS:
        run_dir = work / "runs" / name.replace(" + ", "-").replace(" ", "-")
        extra = ["--sd-noise-xy", NOISE_XY_M, "--sd-noise-yaw", NOISE_YAW_DEG] if noisy else []
        seconds = _train_once(
            run_dir,
            [BIN / "pmapnet", "train", "--train-cache", caches["train"], "--val-cache", caches["val"],
             "--config", CONFIG, "--fusion", fusion, "--bev", "observed",
             "--max-steps", args.steps, "--batch-size", args.batch_size, "--seed", args.seed,
             "--out", run_dir, "--quiet", *extra],
        )  # fmt: skip
        row = {"variant": name, "fusion": fusion, "trained_noisy": noisy, "train_s": seconds, "run": run_dir}
        for key in ("val", "val-noisy"):
            saved = run_dir / f"eval-{key}.json"  # kept with the run, so a rerun only redoes what is missing
            if not saved.exists():
                saved.write_text(
                    run(BIN / "pmapnet", "eval", "--run", run_dir, "--cache", caches[key], "--json", "--fps-runs", 0)
                )
            row[key] = json.loads(saved.read_text())
        rows.append(row)
        print(
            f"  {name}: trained in {seconds:.0f} s; mIoU clean {pct(row['val']['miou'])}, misaligned {pct(row['val-noisy']['miou'])}"
        )
    return rows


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
        if not (out / "pred.npy").exists():
            run(BIN / "pmapnet", "predict", "--run", row["run"], "--cache", caches["val"], "--out", out)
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
    cv2.imwrite(str(path), image[..., ::-1] if image.shape[-1] == 3 else image)
    return path


def pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def band(result: dict, label: str) -> float | None:
    return result["iou_by_band"].get(label, {}).get("mean")


def table(rows: list[dict], args: argparse.Namespace, n_train: int, n_val: int) -> str:
    head = (
        "| variant | SD noise in training | mIoU | 0–30 m | 30–60 m | mIoU (SD misaligned 2 m/3°) | 0–30 m | 30–60 m |\n"
        "|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for row in rows:
        clean, noisy = row["val"], row["val-noisy"]
        lines.append(
            f"| {row['variant']} | {'2 m / 3°' if row['trained_noisy'] else 'none'} | {pct(clean['miou'])} | "
            f"{pct(band(clean, '0-30'))} | {pct(band(clean, '30-60'))} | {pct(noisy['miou'])} | "
            f"{pct(band(noisy, '0-30'))} | {pct(band(noisy, '30-60'))} |"
        )
    base = next(r for r in rows if r["fusion"] == "none")["val"]
    gains = []
    for row in rows:
        if row["fusion"] == "none":
            continue
        near = (band(row["val"], "0-30") or 0) - (band(base, "0-30") or 0)
        far = (band(row["val"], "30-60") or 0) - (band(base, "30-60") or 0)
        gains.append(
            f"- {row['variant']}: SD gain over `none` {100 * near:+.1f} points at 0–30 m, {100 * far:+.1f} at 30–60 m"
        )
    note = (
        f"\nPittsburgh AV2 log, {n_train} training / {n_val} validation patches (spatially disjoint halves), "
        f"120×60 m @0.3 m, BEV = observed (**simulated** perception, 30 m range), configs/cpu-small.toml, "
        f"{args.steps} steps × batch {args.batch_size}, seed {args.seed}; mIoU in %, bands by |x| ahead/behind.\n"
    )
    return head + "\n".join(lines) + "\n" + note + "\n".join(gains) + "\n"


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
        common = ["--hdmap", LOG, "--sdmap", work / "PIT.parquet", "--range", "120x60", "--res", RES, "--instances"]
        run(BIN / "sdprior", "cache", "--poses", work / "pretrain.csv", *common, "--out", out)
    print(f"MAE pre-training: {len(west)} GT patches of the west half, every {spacing:g} m (split at x = {line:.1f} m)")
    return out


def _train_once(run_dir: Path, argv: list[object], start_from: Path | None = None) -> float:
    """Run ``argv`` (a pmapnet training command writing ``run_dir``) unless it finished before (its ``done``
    marker holds the seconds it took); ``start_from``: a finished run copied to ``run_dir`` first (the
    command then resumes it). Returns the seconds."""
    import shutil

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
    sd_run = work / "runs" / "cross-attn"
    pre_cache = build_pretrain_cache(work, args.spacing, args.spacing / 2)
    config = CONFIG
    common = ["--batch-size", args.batch_size, "--seed", args.seed, "--quiet"]
    rows = [{"variant": "S (cross-attn)", "pred": work / "predict" / "cross-attn" / "pred.npy", "seconds": None}]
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
    cv2.imwrite(str(path), image[..., ::-1])
    return path


def _labelled(image: np.ndarray, text: str) -> np.ndarray:
    import cv2

    strip = np.full((22, image.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([strip, image], axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=REPO / "benchmarks" / "_work" / "far_seeing")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--spacing", type=float, default=4.0, help="lane-pose spacing, metres (default 4)")
    parser.add_argument("--hd-prior", action="store_true", help="also the HD-prior part (MAE pre-training, S vs S+H)")
    parser.add_argument("--mae-steps", type=int, default=300, help="MAE pre-training steps per mask (default 300)")
    parser.add_argument("--refine-steps", type=int, default=60, help="S+H fine-tuning steps (default 60)")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    caches = build_data(args.work, args.spacing)
    n_train = len((args.work / "train.csv").read_text().splitlines()) - 1
    n_val = len((args.work / "val.csv").read_text().splitlines()) - 1
    rows = train_and_eval(args.work, caches, args)
    text = table(rows, args, n_train, n_val)
    (args.work / "far_seeing.md").write_text(text)
    print(text)
    print(f"picture: {picture(args.work, caches, rows)}")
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
