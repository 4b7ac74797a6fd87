"""``flangecal simulate``: write a complete simulated session folder with its ground truth."""

from __future__ import annotations

import sys
import time

import numpy as np

from .._io import dumps_json
from ..geometry.transforms import POSE_FORMATS
from ..errors import InputError
from ..sim.cell import PRESETS, simulate_cell
from ..sim.render import RenderOptions
from ..sim.session_writer import check_output_dir, write_session


def run(args) -> int:
    if args.shots is not None and args.shots < 1:
        raise InputError(f"--shots is {args.shots}, expected at least one calibrate shot.")
    if args.validate < 0:
        raise InputError(f"--validate is {args.validate}, expected zero or more validation "
                         f"shots.")
    if args.seed < 0:
        raise InputError(f"--seed is {args.seed}, expected a non-negative integer.")
    # A tracker-free session must be solvable: refuse one that calibrate can only reject.
    if args.base_link == "estimate" and args.preset == "paper":
        raise InputError("--base-link estimate with --preset paper: the paper cell's vision "
                         "robot stays still, so tbase2vbase cannot be estimated from its shots; "
                         "expected --preset free or --base-link tracker or matrix.")
    if (args.base_link or ("estimate" if args.preset == "free" else "tracker")) == "estimate" \
            and args.shots is not None and args.shots < 3:
        raise InputError(f"--shots is {args.shots}, expected at least 3 for a tracker-free "
                         f"session (tbase2vbase estimated from the vision robot's rotations).")
    check_output_dir(args.out, args.force)  # refuse before spending seconds on rendering
    t0 = time.perf_counter()
    options = getattr(RenderOptions, args.images)()
    cell = simulate_cell(np.random.default_rng(args.seed), args.preset, options, seed=args.seed,
                         n_calibrate=args.shots, n_validate=args.validate)
    paths = write_session(cell, args.out, pose_format=args.pose_format, force=args.force,
                          base_link=args.base_link)
    elapsed = time.perf_counter() - t0
    base_link = args.base_link or ("estimate" if cell.estimate_tbase2vbase else "tracker")
    if args.json:
        sys.stdout.write(dumps_json({
            "format": "flangecal.simulate/1", "out": str(args.out), "preset": args.preset,
            "seed": args.seed, "base_link": base_link, "pose_format": args.pose_format,
            "session": paths["session"], "truth": paths["truth"],
            "shots": len(cell.shots), "seconds": elapsed}))
    else:
        n_cal = sum(1 for s in cell.shots if s.role == "calibrate")
        print(f"wrote {paths['session']}: {args.preset} cell, {n_cal} calibrate + "
              f"{len(cell.shots) - n_cal} validate shots"
              + {"tracker": ", tbase2vbase from the tracker files",
                 "matrix": ", tbase2vbase given as a surveyed matrix",
                 "estimate": ", tbase2vbase to be estimated"}[base_link]
              + f", ground truth in {paths['truth']}"
              f" ({elapsed:.1f} s)")
        print(f"next: flangecal calibrate {paths['session']}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="write a simulated session folder (images, readings, tracker, truth)",
        description="Simulate a dual-robot cell and write a complete session folder in the "
                    "formats of docs/formats.md, plus truth.json with all ground truth.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (must be empty)")
    p.add_argument("--preset", choices=PRESETS, default="paper",
                   help="paper: the paper's layout with a tracker (default); free: both robots "
                        "move, tbase2vbase estimated from the shots")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--pose-format", choices=tuple(POSE_FORMATS), default="abb",
                   help="how robot readings are written (default abb)")
    p.add_argument("--shots", type=int, default=None, metavar="N",
                   help="calibrate shots (default: 5 for paper, 12 for free)")
    p.add_argument("--validate", type=int, default=2, metavar="N",
                   help="validation shots (default 2)")
    p.add_argument("--images", choices=("clean", "realistic", "thick"), default="thick",
                   help="image realism preset of flangecal.sim.render (default thick: 8 mm side "
                        "wall, wrist, clutter, noise)")
    p.add_argument("--base-link", choices=("tracker", "matrix", "estimate"), default=None,
                   help="how session.yaml obtains tbase2vbase (default: tracker for paper, "
                        "estimate for free; matrix: the truth with a 0.005°/0.05 mm survey "
                        "error, given with its 1σ)")
    p.add_argument("--force", action="store_true", help="overwrite files in a non-empty DIR")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(func=run)
