"""SD↔HD alignment report on the real Argoverse 2 Pittsburgh log: P-MapNet's OSM SD map of PIT vs the log map.

Extracts the PIT SD store from `fixtures/av2_sd/PIT.geojson` (into a temporary directory), reads the
log's HD map, and for every fit (none, translation, rigid, similarity) and reference (lanes,
road_centre) prints the median / p90 distances before and after, the fitted parameters and the median
time of --repeat runs. Then prints the full text report of one fit (--show, default rigid on lanes).
Usage: .venv/bin/python benchmarks/align.py [--repeat 3] [--show rigid:lanes]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sdprior.align import align  # noqa: E402
from sdprior.hdmap import load_hdmap  # noqa: E402
from sdprior.osm.extract import extract_store  # noqa: E402
from sdprior.store import load_sdmap  # noqa: E402

LOG = REPO / "fixtures" / "av2" / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SD_GEOJSON = REPO / "fixtures" / "av2_sd" / "PIT.geojson"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="timed runs per configuration (median reported)")
    parser.add_argument("--show", default="rigid:lanes", help="FIT:REFERENCE whose full report is printed")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        extract_store(city="PIT", osm=SD_GEOJSON, out=Path(tmp) / "PIT.parquet")
        sdmap = load_sdmap(Path(tmp) / "PIT.parquet")
        t1 = time.perf_counter()
        hdmap = load_hdmap(LOG)
        t2 = time.perf_counter()
    print(f"SD store: {len(sdmap.gdf)} ways extracted in {t1 - t0:.2f} s; HD map read in {(t2 - t1) * 1000:.0f} ms")
    print("distances in metres, median / p90 (SD -> lanes, SD -> road centres, HD lanes -> SD)")
    print(f"{'fit':<12}{'reference':<13}{'lanes':>13}{'road centre':>13}{'HD -> SD':>13}   parameters")
    shown = None
    for fit in ("none", "translation", "rigid", "similarity"):
        for reference in ("lanes",) if fit == "none" else ("lanes", "road_centre"):
            times = []
            for _ in range(max(args.repeat, 1)):
                report = align(sdmap, hdmap, fit=fit, reference=reference)
                times.append(report.seconds)
            phase = report.stats.get("after", report.stats["before"])
            cols = [
                f"{phase[k]['median_m']:5.2f} /{phase[k]['p90_m']:5.2f}" for k in ("lanes", "road_centre", "hd_to_sd")
            ]
            t = report.transform
            params = (
                ""
                if fit == "none"
                else (
                    f"tx {t.tx:+.2f} ty {t.ty:+.2f} m, rot {t.rotation_deg:+.3f} deg, scale {t.scale:.4f}, "
                    f"{report.icp['iterations']} it"
                )
            )
            print(
                f"{fit:<12}{reference:<13}"
                + "".join(f"{c:>13}" for c in cols)
                + f"   {params}  [{statistics.median(times):.2f} s]"
            )
            if f"{fit}:{reference}" == args.show:
                shown = report
    if shown is not None:
        print("\n" + shown.format_text())


if __name__ == "__main__":
    main()
