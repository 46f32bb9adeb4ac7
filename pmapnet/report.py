"""How results read: the one module that formats pmapnet's results as text (torch-free).

- :func:`epoch_summary`: the training log's line per epoch (a ``metrics.csv`` row);
- :func:`train_summary`: the line ``pmapnet train`` / ``pretrain-mae`` print at the end;
- :func:`format_result`: ``pmapnet eval``'s tables (a refine run's S and S+H side by side, an MAE
  pre-training run's masked-area rows);
- :func:`bench_summary`: ``pmapnet bench``'s line;
- :func:`export_summary`: ``pmapnet export``'s lines.

What each shows follows from the keys present in the result (``val_miou_S`` for a refine run...), so a
new run kind that reports the same keys reads the same.
"""

from __future__ import annotations

from typing import Any

from sdprior.classes import CLASSES


def epoch_summary(row: dict[str, Any]) -> str:
    """The one-line summary of a ``metrics.csv`` row (the training log)."""
    if row.get("val_miou", float("nan")) is None:  # a row without validation (train.val_every_epochs)
        return (
            f"epoch {row['epoch']}{'' if row['complete'] else ' (partial)'}: step {row['step']}, "
            f"loss {row['train_loss']:.4f}, not validated, lr {row['lr']:.2g}, {row['seconds']:.1f} s"
        )
    bands = "  ".join(
        f"{k[len('val_miou_') :]} m {100 * v:.1f}" for k, v in row.items() if k[len("val_miou_") :][:1].isdigit()
    )
    extra = ""
    if "val_miou_S" in row:
        extra = f", S {100 * row['val_miou_S']:.2f}%"
    if "val_masked_miou" in row:
        extra = f", masked area {100 * row['val_masked_miou']:.2f}% (masked input {100 * row['val_input_miou']:.2f}%)"
    return (
        f"epoch {row['epoch']}{'' if row['complete'] else ' (partial)'}: step {row['step']}, "
        f"loss {row['train_loss']:.4f}, val mIoU {100 * row['val_miou']:.2f}% ({bands}){extra}, "
        f"lr {row['lr']:.2g}, {row['seconds']:.1f} s"
    )


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f}"


def format_result(result: dict[str, Any]) -> str:
    """Readable tables (percent) of an :func:`evaluate_run` result (a refine run's S and S+H side by side)."""
    if "S" in result and "S+H" in result:
        return _format_pair(result["S"], result["S+H"])
    cfg = result["config"]
    lines = [
        _header(result),
        "",
        f"{'IoU (%)':16}" + "".join(f"{c:>14}" for c in (*CLASSES, "mean")),
        f"{'all':16}" + "".join(f"{_pct(result['iou'][c]):>14}" for c in CLASSES) + f"{_pct(result['miou']):>14}",
    ]
    for label, values in result["iou_by_band"].items():
        lines.append(f"{label + ' m':16}" + "".join(f"{_pct(values[c]):>14}" for c in (*CLASSES, "mean")))
    if "masked_area" in result:  # MAE pre-training: what it filled in, and the masked input's own score
        area, base = result["masked_area"], result["input"]
        lines.append(
            f"{'masked area':16}"
            + "".join(f"{_pct(area['iou'][c]):>14}" for c in CLASSES)
            + f"{_pct(area['miou']):>14}"
        )
        lines.append(
            f"{'masked input':16}"
            + "".join(f"{_pct(base['iou'][c]):>14}" for c in CLASSES)
            + f"{_pct(base['miou']):>14}"
        )
        lines.append(f"{'masked (% px)':16}" + "".join(f"{_pct(area['fraction'][c]):>14}" for c in CLASSES))
    if result.get("ap") is not None:
        lines += ["", f"{'AP (%)':16}" + "".join(f"{c:>14}" for c in (*CLASSES, "mean"))]
        for t in cfg["thresholds_m"]:
            key = f"{t:g}"
            row = [result["ap"][c][key] for c in CLASSES]
            lines.append(f"{'CD < ' + key + ' m':16}" + "".join(f"{_pct(v):>14}" for v in (*row, _mean(row))))
        lines.append(f"mAP: {_pct(result['map'])}")
    if result.get("realism") is not None:
        lines += ["", *_realism_lines([result["realism"]], 14)]
    if result.get("vector") is not None:
        lines += ["", *vector_lines(result["vector"])]
    fps = result.get("fps")
    lines.append("")
    lines.append(f"forward: {fps:.2f} FPS (batch 1, median)" if fps else "forward: not timed")
    return "\n".join(lines)


def vector_lines(vector: dict[str, Any]) -> list[str]:
    """The vector AP table of ``pmapnet eval --vectors`` (its protocol, per class and threshold, mAP) and
    the post-processing time."""
    lines = [
        f"vector AP, {vector['protocol']} protocol",
        f"{'AP (%)':16}" + "".join(f"{c:>14}" for c in (*CLASSES, "mean")),
    ]
    for t in vector["thresholds_m"]:
        key = f"{t:g}" if f"{t:g}" in vector["ap"][CLASSES[0]] else f"{t}"
        row = [vector["ap"][c][key] for c in CLASSES]
        defined = [v for v in row if v is not None]
        mean = sum(defined) / len(defined) if defined else None
        lines.append(f"{'CD <= ' + f'{t:g}' + ' m':16}" + "".join(f"{_pct(v):>14}" for v in (*row, mean)))
    post = vector["postprocess"]
    ms = post["ms_per_sample_median"]
    lines.append(
        f"vector mAP: {_pct(vector['map'])} over {vector['samples']} samples; post-processing "
        + (f"{ms:.1f} ms/sample (median), {post['elements']} elements" if ms is not None else "not run")
    )
    return lines


def _realism_lines(realisms: list[dict[str, Any]], width: int, which: str = "") -> list[str]:
    """sdprior's realism measures (skeleton-length ratio pred/GT; fragments per 100 m of GT, predicted and
    the GT's own) of one result, or of several side by side (``a / b`` cells), overall and per band."""

    def num(value: float | None) -> str:
        return "-" if value is None else f"{value:.2f}"

    def row(label: str, key: str, level: str) -> str:
        cells = []
        for c in CLASSES:
            values = [r if level == "all" else r["by_band"][level] for r in realisms]
            cells.append(" / ".join(num(v[key][c]) for v in values))
        return f"{label:16}" + "".join(f"{cell:>{width}}" for cell in cells)

    levels = ["all", *realisms[0]["by_band"]]
    head = "".join(f"{c:>{width}}" for c in CLASSES)
    lines = [
        f"{'length pred/GT':16}{head}",
        *(row(f"{lv} m" if lv != "all" else lv, "length_ratio", lv) for lv in levels),
    ]
    lines += ["", f"{'fragments/100m':16}{head}"]
    lines += [row(f"{lv} m" if lv != "all" else lv, "fragments_per_100m", lv) for lv in levels]
    lines.append(
        f"{'(GT itself)':16}" + "".join(f"{num(realisms[0]['gt_fragments_per_100m'][c]):>{width}}" for c in CLASSES)
    )
    lines.append(f"(realism{which}: skeleton length ratio, pieces per 100 m of GT skeleton; - = no GT)")
    return lines


def _mean(values: list[float | None]) -> float | None:
    finite = [v for v in values if v is not None]
    return sum(finite) / len(finite) if finite else None


def _header(result: dict[str, Any], note: str = "") -> str:
    cfg = result["config"]
    what = "   MAE reconstruction of masked GT" if "masked_area" in result else ""
    return (
        f"samples: {result['samples']}   canvas: {cfg['range_m'][0]:g} x {cfg['range_m'][1]:g} m at "
        f"{cfg['resolution_m']:g} m/px   SD input: {result.get('sd_mode', 'cached')}{what}{note}"
    )


def _format_pair(s: dict[str, Any], sh: dict[str, Any]) -> str:
    """S and S+H of a refine run side by side: each cell ``S / S+H`` (percent)."""

    def cell(a: float | None, b: float | None) -> str:
        return f"{_pct(a):>7} / {_pct(b):<7}"

    columns = (*CLASSES, "mean")
    head = "  ".join(f"{c:^17}" for c in columns)
    overall = [cell(s["iou"][c], sh["iou"][c]) for c in CLASSES] + [cell(s["miou"], sh["miou"])]
    lines = [
        _header(s, "   S = SD branch alone, S+H = refined by the HD prior"),
        "",
        f"{'IoU (%) S / S+H':16}" + head,
        f"{'all':16}" + "  ".join(overall),
    ]
    for label, values in s["iou_by_band"].items():
        other = sh["iou_by_band"][label]
        lines.append(f"{label + ' m':16}" + "  ".join(cell(values[c], other[c]) for c in columns))
    if s.get("ap") is not None and sh.get("ap") is not None:
        lines += ["", f"{'AP (%) S / S+H':16}" + head]
        for t in s["config"]["thresholds_m"]:
            key = f"{t:g}"
            a = [s["ap"][c][key] for c in CLASSES]
            b = [sh["ap"][c][key] for c in CLASSES]
            cells = [cell(x, y) for x, y in zip([*a, _mean(a)], [*b, _mean(b)])]
            lines.append(f"{'CD < ' + key + ' m':16}" + "  ".join(cells))
        lines.append(f"mAP: S {_pct(s['map'])}   S+H {_pct(sh['map'])}")
    if s.get("realism") is not None and sh.get("realism") is not None:
        lines += ["", *_realism_lines([s["realism"], sh["realism"]], 19, " S / S+H")]
    lines.append("")
    if sh.get("vector") is not None:
        lines += ["", "S+H:", *vector_lines(sh["vector"])]
    if s.get("fps") and sh.get("fps"):
        lines.append(f"forward: S {s['fps']:.2f} FPS, S+H {sh['fps']:.2f} FPS (batch 1, median)")
    else:
        lines.append("forward: not timed")
    return "\n".join(line.rstrip() for line in lines)


def train_summary(run_dir: Any, step: int, epoch: int, history: list[dict[str, Any]], samples_per_s: float) -> str:
    """The last line of a training command: steps, epochs, the last validation mIoU and the speed."""
    last = next((row for row in reversed(history) if row.get("val_miou") is not None), history[-1])
    miou = last.get("val_miou")
    miou = float("nan") if miou is None else miou
    extra = ""
    if "val_miou_S" in last:
        extra = f" (S+H; S {100 * last['val_miou_S']:.2f}%)"
    if "val_masked_miou" in last:
        extra = f" (reconstruction; masked area {100 * last['val_masked_miou']:.2f}%)"
    return (
        f"run {run_dir}: {step} steps, {epoch} complete epochs, "
        f"val mIoU {100 * miou:.2f}%{extra}, {samples_per_s:.1f} samples/s"
    )


def best_summary(best: dict[str, Any] | None, stopped: str) -> str:
    """The training command's line on the best row (``best.pt``) and early stopping ("" when neither)."""
    parts = []
    if best is not None:
        parts.append(
            f"best {best['metric']} {best['value']:.6g} at step {best['step']} (epoch {best['epoch']}): best.pt"
        )
    if stopped:
        parts.append(f"stopped early: {stopped.split(';')[0]}")
    return "; ".join(parts)


def bench_summary(result: dict[str, Any]) -> str:
    """``pmapnet bench``'s line for a :func:`pmapnet.bench.bench` or :func:`pmapnet.bench.bench_mae` result."""
    range_x, range_y = result["range_m"]
    where = f"{range_x:g}x{range_y:g} m @ {result['resolution']:g} m, batch {result['batch_size']}, {result['device']}"
    cost = (
        f"forward {result['ms_per_forward']:.1f} ms, train step {result['train_step_ms']:.1f} ms, "
        f"peak {result['peak_mem_mb']:.0f} MB, {result['params']:,} parameters"
    )
    if result.get("model") == "mae":
        what = (
            f"MAE head ({result['variant']}, patch {result['patch']}, embed {result['embed_dim']}, depth "
            f"{result['depth']}, {result['tokens']} tokens)"
        )
    else:
        what = f"{result.get('fusion')} / {result.get('variant')}, C = {result.get('bev_channels')}"
        if "tokens" in result:
            what += f", SD {result['sd_input']} ({result['tokens']} tokens)"
    if "bev_ms_per_forward" in result:
        cloud = f", {result['points']:,} points" if "points" in result else ""
        if "cameras" in result:
            h, w = result["image_size"]
            cloud += f", {result['cameras']} cameras {h}x{w}"
        cost += (
            f"; BEV source {result['bev_source']}{cloud}: forward {result['bev_ms_per_forward']:.1f} ms, "
            f"{result['bev_params']:,} parameters"
        )
    return f"{what}, {where}: {cost}"


def export_summary(out: Any, info: dict[str, Any]) -> str:
    """``pmapnet export``'s lines for a :func:`pmapnet.export.export_run` sidecar object written for ``out``."""

    def specs(items: list[dict[str, Any]]) -> str:
        return ", ".join(f"{s['name']} ({'x'.join(str(v) for v in s['shape'])})" for s in items)

    what = "torch.export program" if info["program"] == "torch-export" else "ONNX model"
    check = info["check"]
    return (
        f"{out}: {what} of the {info['kind']} run {info['run']} (step {info['step']}) on {info['device']}, "
        f"exported in {info['export_seconds']:.1f} s\n"
        f"  inputs  {specs(info['inputs'])}\n"
        f"  outputs {specs(info['outputs'])}\n"
        f"  BEV source {info['bev_source']['name']}: {info['bev_source']['note']}\n"
        f"  check: reloaded, max abs difference {check['max_abs_diff_all']:.3g} (tolerance {check['tolerance']}); "
        f"signature in {out}.json"
    )
