"""Time per 1280×960 image of the flange pose, per method (paper, refined) and for detection.

``--n`` rendered thin-plate images (``RenderOptions.realistic()``, random poses) — and, for the
last row, ``--n`` thick-flange images (8 mm side wall in front of a wrist body,
``RenderOptions.thick()``) — are each processed ``--repeat`` times after one warm-up call; the median and 95th percentile of the
wall-clock time and of the process CPU time (less sensitive to a loaded machine) per image are
printed and written into ``docs/pose.md`` between the
``pose_speed`` markers.  The numbers depend on the machine and on its load: the table records
the load average seen during the run.

Run ``python benchmarks/pose_speed.py [--n N] [--repeat R] [--no-docs]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from flangecal.flange import paper_flange
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.sim.render import RenderOptions, render_flange
from flangecal.vision.detect import detect_flange
from flangecal.vision.flange_pose import estimate_flange_pose

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pose_accuracy import write_doc  # noqa: E402

START, END = "<!-- pose_speed:start -->", "<!-- pose_speed:end -->"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=20, help="images (default 20)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per image (default 3)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-docs", action="store_true")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    camera = default_camera(1280, 960)
    flange = paper_flange()
    images = []
    for _ in range(args.n):
        truth = sample_flange2cam(rng, camera, flange)
        images.append(render_flange(camera, flange, truth, RenderOptions.realistic(), rng))
    thick = paper_flange(thickness=8.0)
    thick_images = []
    for _ in range(args.n):
        truth = sample_flange2cam(rng, camera, thick)
        thick_images.append(render_flange(camera, thick, truth, RenderOptions.thick(), rng))
    tasks = {"detect only": (images, lambda im: detect_flange(im, camera, flange)),
             "paper": (images, lambda im: estimate_flange_pose(im, camera, flange, "paper")),
             "refined": (images, lambda im: estimate_flange_pose(im, camera, flange, "refined")),
             "refined, 8 mm side wall + wrist": (
                 thick_images, lambda im: estimate_flange_pose(im, camera, thick, "refined"))}
    load0 = os.getloadavg()[0]
    rows = []
    for name, (images, fn) in tasks.items():
        fn(images[0])
        times, cpu_times = [], []
        for im in images:
            per, per_cpu = [], []
            for _ in range(args.repeat):
                t0, c0 = time.perf_counter(), time.process_time()
                fn(im)
                per.append(time.perf_counter() - t0)
                per_cpu.append(time.process_time() - c0)
            times.append(min(per))  # the least disturbed run of this image
            cpu_times.append(min(per_cpu))
        times = np.array(times) * 1e3
        cpu_times = np.array(cpu_times) * 1e3
        rows.append((name, float(np.median(times)), float(np.percentile(times, 95)),
                     float(np.median(cpu_times)), float(np.percentile(cpu_times, 95))))
    load1 = os.getloadavg()[0]
    cpu = platform.processor() or platform.machine()
    lines = [f"{args.n} images 1280×960, best of {args.repeat} runs each; {cpu}, "
             f"{os.cpu_count()} CPUs, load average {load0:.1f} → {load1:.1f} during the run.", "",
             "| method | wall median ms | wall p95 ms | CPU median ms | CPU p95 ms |",
             "|---|---|---|---|---|"]
    lines += [f"| {n} | {m:.1f} | {p:.1f} | {cm:.1f} | {cp:.1f} |" for n, m, p, cm, cp in rows]
    text = "\n".join(lines)
    print(text)
    if not args.no_docs:
        write_doc(text, START, END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
