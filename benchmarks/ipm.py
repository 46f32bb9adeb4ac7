"""Camera speed: the ground-plane projection (``sdprior ipm``) and image decoding.

Prints, as medians of --repeat runs, wall-clock and process CPU time (with one thread the CPU time is close
to what an idle core takes, on a machine shared with other jobs; targets of issue 18 in brackets):
- ``ground_pixel_maps`` + ``ipm`` for the six cameras of a rendered nuScenes sample at 60 x 30 m @ 0.15 m
  (the pixel maps alone, the remap alone with precomputed maps, both) [<= 50 ms], on the fixture's
  640x360 images and on the same images at nuScenes' 1600x900 (upscaled, intrinsics scaled to match);
- ``read_image`` of a 1600x900 JPEG (a rendered view upscaled, quality 90, written to a temporary
  directory: decoding time depends on the content, a real street photo has more detail) [<= 10 ms], of a
  fixture PNG, ``resize_image`` to HDMapNet's 352x128, and ``read_resized`` (a 1/4 reduced JPEG decode,
  then the resize) against a full decode and the resize.
Usage: .venv/bin/python benchmarks/ipm.py [--repeat 30] [--threads N]   (OpenCV threads; default 1)
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

from sdprior.grid import EgoGrid  # noqa: E402
from sdprior.sensors.cameras import (  # noqa: E402
    ground_pixel_maps,
    ipm,
    nuscenes_camera_frames,
    nuscenes_tables,
    read_image,
    read_images,
    read_resized,
    resize_image,
    resize_intrinsic,
)

NUSC = REPO / "fixtures" / "nuscenes_cameras"
TARGET_IPM_MS, TARGET_DECODE_MS = 50.0, 10.0


class Timing(float):
    """A median wall-clock time (ms) that also carries the median CPU time of the process (``cpu``, ms):
    with one thread, CPU time is close to what an idle core would take on a machine shared with others."""

    cpu: float

    def __format__(self, spec: str) -> str:
        return f"{float(self):{spec}} ms wall / {self.cpu:{spec}} ms CPU"


def median_ms(fn, repeat: int) -> Timing:
    fn()  # warm: imports, page cache
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    out = Timing(1e3 * statistics.median(walls))
    out.cpu = 1e3 * statistics.median(cpus)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (default 1: a loader worker)")
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)
    tables = nuscenes_tables(NUSC, None)
    frames = nuscenes_camera_frames(tables, tables.sample_tokens()[0])
    images = read_images(frames)
    grid = EgoGrid(60.0, 30.0, 0.15)
    print(f"OpenCV {cv2.__version__}, {args.threads} thread(s); medians of {args.repeat} runs")
    print(
        f"6 cameras -> {grid.range_x:g} x {grid.range_y:g} m @ {grid.resolution:g} m ({grid.height} x {grid.width} cells)"
    )
    scale = 1600 / frames[0].width
    big_frames = [
        dataclasses.replace(f, intrinsic=resize_intrinsic(f.intrinsic, (scale, scale)), size=(1600, 900))
        for f in frames
    ]
    big_images = [cv2.resize(im, (1600, 900), interpolation=cv2.INTER_LINEAR) for im in images]
    for label, fr, ims in (("640x360", frames, images), ("1600x900", big_frames, big_images)):
        maps = ground_pixel_maps(fr, grid)
        t_maps = median_ms(lambda fr=fr: ground_pixel_maps(fr, grid), args.repeat)
        t_remap = median_ms(lambda fr=fr, ims=ims, maps=maps: ipm(fr, ims, grid, maps), args.repeat)
        t_all = median_ms(lambda fr=fr, ims=ims: ipm(fr, ims, grid), args.repeat)
        print(
            f"  images {label}: pixel maps {t_maps:.1f}, remap {t_remap:.1f}, both {t_all:.1f} "
            f"({t_all.cpu / TARGET_IPM_MS:.2f} x the {TARGET_IPM_MS:g} ms target in CPU time)"
        )
    with tempfile.TemporaryDirectory() as tmp:
        jpeg = Path(tmp) / "CAM_FRONT.jpg"
        ok, data = cv2.imencode(".jpg", big_images[1][..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        jpeg.write_bytes(data.tobytes())
        t_jpeg = median_ms(lambda: read_image(jpeg), args.repeat)
        print(
            f"read_image 1600x900 JPEG ({jpeg.stat().st_size / 1e3:.0f} kB): {t_jpeg:.1f} "
            f"({t_jpeg.cpu / TARGET_DECODE_MS:.2f} x the {TARGET_DECODE_MS:g} ms target in CPU time)"
        )
        frame = dataclasses.replace(big_frames[1], path=jpeg)
        t_small = median_ms(lambda: read_resized(frame, (352, 128)), args.repeat)
        t_naive = median_ms(lambda: resize_image(read_image(jpeg), frame.intrinsic, (352, 128)), args.repeat)
        print(
            f"read_resized to 352x128 (1/4 reduced decode + resize): {t_small:.1f}; full decode + resize "
            f"{t_naive:.1f} ({t_naive.cpu / t_small.cpu:.1f} x in CPU time)"
        )
    t_png = median_ms(lambda: read_image(frames[1].path), args.repeat)
    print(f"read_image 640x360 PNG (fixture): {t_png:.1f}")
    t_resize = median_ms(lambda: resize_image(big_images[1], big_frames[1].intrinsic, (352, 128)), args.repeat)
    print(f"resize_image 1600x900 -> 352x128 (INTER_AREA, intrinsic adjusted): {t_resize:.1f}")


if __name__ == "__main__":
    main()
