"""PointPillars BEV encoder speed: ours (``reference`` and ``fast``) against P-MapNet's own
``PointPillarEncoder`` (the anchor), eval-mode forwards under ``torch.no_grad``.

Setting (issue 16): 81,920 points (:func:`pmapnet.bench.synthetic_cloud`: 3 seeded "sweeps" of ground
and wall points, dt 0 / 0.05 / 0.1 s, ~95 % inside the patch), 120 x 60 m @ 0.3 m (200 x 400 pillars, one z cell
-10..10 m), C = 128, batch 1, ``--threads`` 2; the median of ``--repeats`` forwards after one warm-up.

The anchor is P-MapNet's ``model/utils/pointpillar.py`` + ``voxel.py`` imported from ``--anchor
CHECKOUT`` (a clone of jike5/P-MapNet; nothing of it is copied here), with ``torch_scatter`` replaced,
when it is not installed, by an equal pure-torch ``scatter_sum`` / ``scatter_mean`` (``index_add_``; the
same results, SENSORS_AND_PROTOCOLS.md §1). Without ``--anchor`` the anchor is skipped with a message.

    python benchmarks/lidar_encoder.py --anchor /path/to/P-MapNet [--repeats 5] [--threads 2] [--json]

Prints one line per encoder (median ms, parameters), the ratios anchor / ours (the encoders are timed
round-robin, so a changing machine load slows all alike), and, with the anchor, the largest difference
between our reference encoder and the anchor given the same weights (:func:`check_equal`).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
import types
from pathlib import Path

import torch

from pmapnet.bench import synthetic_cloud
from pmapnet.models.bev.pointpillars import PointPillarsBEV
from sdprior.grid import EgoGrid

RANGE_M = (120.0, 60.0)
RESOLUTION = 0.3
Z_RANGE = (-10.0, 10.0)


# -- the anchor ---------------------------------------------------------------------------------------------


def _scatter_shim() -> types.ModuleType:
    """A stand-in ``torch_scatter`` module: ``scatter_sum`` / ``scatter_mean`` along ``dim`` with
    ``dim_size`` (index broadcast over the other dims as torch_scatter does), via ``index_add_``."""
    mod = types.ModuleType("torch_scatter")

    def _broadcast(index: torch.Tensor, src: torch.Tensor, dim: int) -> torch.Tensor:
        dim = dim % src.dim()
        while index.dim() < src.dim():
            index = index.unsqueeze(-1)
        return index.expand_as(src)

    def scatter_sum(src: torch.Tensor, index: torch.Tensor, dim: int = -1, dim_size: int | None = None) -> torch.Tensor:
        # one flat index_add_ (the fastest pure-torch scatter on the CPU, §1): dim moved last, the other
        # dims folded into offsets of dim_size
        dim = dim % src.dim()
        size = int(dim_size if dim_size is not None else int(index.max()) + 1)
        values = src.movedim(dim, -1)
        where = _broadcast(index, src, dim).movedim(dim, -1)
        rows = values.numel() // max(1, values.shape[-1])
        offsets = torch.arange(rows, device=src.device).view(*values.shape[:-1], 1) * size
        out = src.new_zeros(rows * size).index_add_(0, (where + offsets).reshape(-1), values.reshape(-1))
        return out.view(*values.shape[:-1], size).movedim(-1, dim)

    def scatter_mean(
        src: torch.Tensor, index: torch.Tensor, dim: int = -1, dim_size: int | None = None
    ) -> torch.Tensor:
        total = scatter_sum(src, index, dim, dim_size)
        count = scatter_sum(torch.ones_like(src), index, dim, dim_size)
        return total / count.clamp(min=1)

    mod.scatter_sum = scatter_sum  # type: ignore[attr-defined]
    mod.scatter_mean = scatter_mean  # type: ignore[attr-defined]
    return mod


def load_anchor(checkout: Path) -> type[torch.nn.Module]:
    """P-MapNet's ``PointPillarEncoder`` class from a checkout (its ``model/utils``, without running that
    package's ``__init__``, which imports the camera code)."""
    utils = checkout / "model" / "utils"
    if not (utils / "pointpillar.py").is_file():
        raise SystemExit(f"lidar_encoder: {utils / 'pointpillar.py'} not found; --anchor takes a P-MapNet checkout")
    try:
        import torch_scatter  # noqa: F401
    except ImportError:
        sys.modules["torch_scatter"] = _scatter_shim()
    package = types.ModuleType("pmapnet_anchor")
    package.__path__ = [str(utils)]  # type: ignore[attr-defined]
    sys.modules["pmapnet_anchor"] = package
    for name in ("voxel", "pointpillar"):
        spec = importlib.util.spec_from_file_location(f"pmapnet_anchor.{name}", utils / f"{name}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
    return sys.modules["pmapnet_anchor.pointpillar"].PointPillarEncoder  # type: ignore[no-any-return]


# -- timing -----------------------------------------------------------------------------------------------


def interleaved_ms(fns: dict[str, object], repeats: int) -> dict[str, float]:
    """Median ms per call of each of ``fns``, called round-robin (one warm-up round), so a machine whose
    load changes during the run slows every encoder alike."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    with torch.no_grad():
        for k in range(repeats + 1):
            for name, fn in fns.items():
                start = time.perf_counter()
                fn()  # type: ignore[operator]
                if k:
                    times[name].append((time.perf_counter() - start) * 1000.0)
    return {name: statistics.median(t) for name, t in times.items()}


def anchor_state(ours: PointPillarsBEV) -> dict[str, torch.Tensor]:
    """Our reference encoder's weights in the anchor's layout: the same names without ``trunk.``, and the
    2-D kernels transposed (the anchor convolves the (x, y) grid, we the (y, x) raster)."""
    return {k.replace("trunk.", ""): (v.transpose(2, 3) if v.dim() == 4 else v) for k, v in ours.state_dict().items()}


def check_equal(cls: type[torch.nn.Module]) -> float:
    """Max |ours − anchor| (eval mode, random batch-norm statistics) on a 24 x 12 m grid, C = 16, with a
    cloud entirely inside it and no padding (where the anchor's quirks do not apply)."""
    torch.manual_seed(0)
    grid = EgoGrid.make((24.0, 12.0), RESOLUTION)
    ours = PointPillarsBEV(16, grid, z_range=Z_RANGE)
    for m in ours.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    anchor = cls(16, [-12.0, 12.0, RESOLUTION], [-6.0, 6.0, RESOLUTION], [*Z_RANGE, Z_RANGE[1] - Z_RANGE[0]])
    anchor.load_state_dict(anchor_state(ours))
    cloud = synthetic_cloud(20000)
    cloud = cloud[(cloud[:, 0].abs() < 11.9) & (cloud[:, 1].abs() < 5.9)][None]
    mask = torch.ones(cloud.shape[:2])
    with torch.no_grad():
        a = anchor.eval()(cloud, mask)
        o = ours.eval()({"points": cloud, "points_mask": mask})
    return float((a - o).abs().max())


def params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--anchor", type=Path, help="a jike5/P-MapNet checkout (its PointPillarEncoder is timed)")
    ap.add_argument("--points", type=int, default=81920)
    ap.add_argument("--channels", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--only", choices=("reference", "fast", "anchor"), action="append", help="time only these")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    grid = EgoGrid.make(RANGE_M, RESOLUTION)
    cloud = synthetic_cloud(args.points)[None]
    mask = torch.ones(1, args.points)
    batch = {"points": cloud, "points_mask": mask}
    wanted = set(args.only or ("reference", "fast", "anchor"))
    fns: dict[str, object] = {}
    counts: dict[str, int] = {}
    for variant in ("reference", "fast"):
        if variant not in wanted:
            continue
        ours = PointPillarsBEV(args.channels, grid, variant=variant, z_range=Z_RANGE).eval()
        if variant == "fast":
            ours = ours.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        fns[variant], counts[variant] = (lambda m=ours: m(batch)), params(ours)
    difference = None
    if "anchor" in wanted:
        if args.anchor is None:
            print("lidar_encoder: anchor skipped (give --anchor PATH_TO_P-MapNet_CHECKOUT to time it)", file=sys.stderr)
        else:
            cls = load_anchor(args.anchor)
            half_x, half_y = RANGE_M[0] / 2, RANGE_M[1] / 2
            anchor = cls(
                args.channels,
                [-half_x, half_x, RESOLUTION],
                [-half_y, half_y, RESOLUTION],
                [*Z_RANGE, Z_RANGE[1] - Z_RANGE[0]],
            ).eval()
            fns["anchor"], counts["anchor"] = (lambda: anchor(cloud, mask)), params(anchor)
            difference = check_equal(cls)
    medians = interleaved_ms(fns, args.repeats)
    results = {name: {"ms": medians[name], "params": counts[name]} for name in fns}
    ratios = {
        f"anchor/{v}": results["anchor"]["ms"] / results[v]["ms"]
        for v in ("reference", "fast")
        if v in results and "anchor" in results
    }
    if args.json:
        setting = vars(args) | {"anchor": str(args.anchor), "threads": torch.get_num_threads()}
        print(
            json.dumps(
                {"setting": setting, "results": results, "ratios": ratios, "max_abs_diff_vs_anchor": difference},
                indent=2,
            )
        )
        return 0
    print(f"{args.points} points, {RANGE_M[0]:g}x{RANGE_M[1]:g} m @ {RESOLUTION} m {grid.shape}, C={args.channels}, "
          f"batch 1, {torch.get_num_threads()} threads, median of {args.repeats}")  # fmt: skip
    for name, r in results.items():
        print(f"  {name:9s} {r['ms']:9.1f} ms/forward  {int(r['params']):>10,} params")
    for name, ratio in ratios.items():
        print(f"  {name}: {ratio:.2f}x")
    if difference is not None:
        print(f"  ours (reference) vs anchor, same weights, in-patch cloud, no padding: max |diff| {difference:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
