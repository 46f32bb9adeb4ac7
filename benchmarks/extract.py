"""Extraction speed: `sdprior.osm.extract` vs a bare pyosmium pass over the same large PBF.

Builds a large PBF by tiling the embedded Boston Seaport ways (default 100 copies on a 10 x 10 grid,
fresh node and way ids, each copy shifted by the map extent), then times, each in a fresh process so
peak memory is its own:

- bare: pyosmium reads the file with node locations and counts the ways with a highway tag;
- extract: `sdprior.osm.extract.extract_store` (extract, then write the store) of the whole file
  (default preset) for boston-seaport (only the first tile lies inside its extent + margin; every way
  is still read, projected and clipped), and for a custom city covering all the tiles (every selected
  way is kept and written).

Target: extract time / bare time <= 2.0. Prints medians of --repeat runs and peak RSS.
Usage: .venv/bin/python benchmarks/extract.py [--copies 100] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import osmium

REPO = Path(__file__).resolve().parents[1]
BOSTON = REPO / "fixtures" / "osm" / "boston-seaport.osm.pbf"
sys.path.insert(0, str(REPO))

from sdprior.cities import get_city  # noqa: E402


def build_tiled_pbf(out: Path, copies: int) -> tuple[int, int]:
    """Write ``copies`` shifted copies of the Boston ways to ``out``; return (nodes, ways) written."""
    city = get_city("boston-seaport")
    side = math.ceil(math.sqrt(copies))
    dlat = math.degrees(city.extent[1] / 6371000.0)
    dlon = math.degrees(city.extent[0] / (6371000.0 * math.cos(math.radians(city.origin_lat))))
    nodes = [(n.id, n.location.lon, n.location.lat) for n in osmium.FileProcessor(str(BOSTON), osmium.osm.NODE)]
    ways = [(w.id, [n.ref for n in w.nodes], dict(w.tags)) for w in osmium.FileProcessor(str(BOSTON), osmium.osm.WAY)]
    node_step = 10 ** math.ceil(math.log10(max(i for i, _, _ in nodes) + 1))
    way_step = 10 ** math.ceil(math.log10(max(i for i, _, _ in ways) + 1))
    out.unlink(missing_ok=True)
    writer = osmium.SimpleWriter(str(out))
    try:
        for k in range(copies):  # all nodes first, then all ways (sorted file, as OSM files are)
            row, col = divmod(k, side)
            for nid, lon, lat in nodes:
                writer.add_node(
                    osmium.osm.mutable.Node(
                        id=k * node_step + nid, location=(lon + col * dlon, lat + row * dlat), version=1
                    )
                )
        for k in range(copies):
            for wid, refs, tags in ways:
                writer.add_way(
                    osmium.osm.mutable.Way(
                        id=k * way_step + wid, nodes=[k * node_step + r for r in refs], tags=tags, version=1
                    )
                )
    finally:
        writer.close()
    return len(nodes) * copies, len(ways) * copies


BARE = """
import json, resource, sys, time, osmium
t = time.perf_counter()
count = 0
for way in osmium.FileProcessor(sys.argv[1], osmium.osm.NODE | osmium.osm.WAY).with_locations().with_filter(
        osmium.filter.EntityFilter(osmium.osm.WAY)):
    if "highway" in way.tags:
        count += 1
print(json.dumps({"seconds": time.perf_counter() - t, "ways": count,
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

EXTRACT = """
import json, resource, sys, time
sys.path.insert(0, sys.argv[4])
from sdprior.osm.extract import extract_store
import geopandas, osmium, pandas, pyarrow.parquet, pyproj, tqdm  # imports are not part of the timed extraction
t = time.perf_counter()
sdmap = extract_store(sys.argv[2], osm=sys.argv[1], out=sys.argv[3], cities_file=sys.argv[5] or None)
print(json.dumps({"seconds": time.perf_counter() - t, "ways": len(sdmap),
                  "km": float(sdmap.column("length_m").sum() / 1000),
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run(code: str, *args: str) -> dict:
    done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pbf = tmp / "tiled.osm.pbf"
        n_nodes, n_ways = build_tiled_pbf(pbf, args.copies)
        side = math.ceil(math.sqrt(args.copies))
        city = get_city("boston-seaport")
        cities = tmp / "cities.toml"
        cities.write_text(
            f'[[city]]\nname = "tiled-boston"\norigin = [{city.origin_lat}, {city.origin_lon}]\n'
            f"extent = [{city.extent[0] * side * 1.01}, {city.extent[1] * side * 1.01}]\n"
        )
        print(f"tiled PBF: {args.copies} copies, {n_nodes:,} nodes, {n_ways:,} ways, {pbf.stat().st_size / 1e6:.1f} MB")
        results: dict[str, list[dict]] = {"bare": [], "extract boston-seaport": [], "extract tiled-boston": []}
        for _ in range(args.repeat):
            results["bare"].append(run(BARE, str(pbf)))
            results["extract boston-seaport"].append(
                run(EXTRACT, str(pbf), "boston-seaport", str(tmp / "a.parquet"), str(REPO), "")
            )
            results["extract tiled-boston"].append(
                run(EXTRACT, str(pbf), "tiled-boston", str(tmp / "b.parquet"), str(REPO), str(cities))
            )
        bare = statistics.median(r["seconds"] for r in results["bare"])
        print(f"\n{'pass':26} {'median s':>9} {'ratio':>6} {'peak RSS MB':>12} {'ways':>8}")
        for name, runs in results.items():
            median = statistics.median(r["seconds"] for r in runs)
            rss = max(r["rss_mb"] for r in runs)
            print(f"{name:26} {median:9.3f} {median / bare:6.2f} {rss:12.1f} {runs[0]['ways']:8d}")
        worst = (
            max(statistics.median(r["seconds"] for r in runs) for name, runs in results.items() if name != "bare")
            / bare
        )
        print(f"\ntarget extract/bare <= 2.0: worst ratio {worst:.2f} -> {'PASS' if worst <= 2.0 else 'FAIL'}")


if __name__ == "__main__":
    main()
