"""``flangecal base-link``: ``tbase2vbase`` (the paper's H3) from two robots' tracker files."""

from __future__ import annotations

import sys

from .._io import dumps_json
from ..errors import InputError
from ..metrology.base_link import base_link
from ..robots.kinematics import PRESETS
from .tracker import (add_estimation_options, estimate_from_file, format_matrix, smr_from_args,
                      summary_lines)


def run(args) -> int:
    kin = args.kinematics or [None]
    if len(kin) > 2:
        raise InputError(f"--kinematics given {len(kin)} times, expected once (both robots) or "
                         f"twice (target, then vision).")
    kin_target, kin_vision = kin[0], kin[-1]
    smr_t = smr_from_args(args.smr_target, "--smr-target")
    smr_v = smr_from_args(args.smr_vision, "--smr-vision")
    target = estimate_from_file(args.target_file, kin_target, args, smr_t)
    vision = estimate_from_file(args.vision_file, kin_vision, args, smr_v)
    result = base_link(target, vision)
    for w in result.warnings:
        print(f"flangecal base-link: warning: {w}", file=sys.stderr)
    if args.json:
        sys.stdout.write(dumps_json(result.to_document()))
    else:
        s = result.std
        print("tbase2vbase:")
        print(format_matrix(result.tbase2vbase))
        print(f"  1σ rotation {s['rotation_deg']:.5f}°, translation {s['translation_mm']:.4f} mm "
              f"(linearised covariance)")
        print("\n".join(summary_lines("tbase2tracker", target)))
        print("\n".join(summary_lines("vbase2tracker", vision)))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "base-link", help="tbase2vbase from the two robots' laser-tracker files",
        description="Register both robot bases to one laser tracker and combine them: "
                    "tbase2vbase = inv(vbase2tracker) @ tbase2tracker, with its covariance.")
    p.add_argument("target_file", help="tracker CSV of the target robot")
    p.add_argument("vision_file", help="tracker CSV of the vision robot")
    p.add_argument("--kinematics", action="append", metavar="FILE|PRESET",
                   help=f"kinematic model YAML or preset ({', '.join(PRESETS)}); once for both "
                        f"robots, or twice: target then vision")
    p.add_argument("--smr-target", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="known SMR offset on the target flange (mm)")
    p.add_argument("--smr-vision", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="known SMR offset on the vision flange (mm)")
    add_estimation_options(p)
    p.set_defaults(func=run)
