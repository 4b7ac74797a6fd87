"""``flangecal tracker``: a robot's ``base2tracker`` from laser-tracker sweeps of an SMR."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .._io import dumps_json
from ..errors import InputError
from ..metrology.noise import TrackerNoise
from ..metrology.plausibility import check_readings_agree, check_registration_plausible
from ..metrology.registration import METHODS, TrackerResult, estimate_base2tracker
from ..metrology.tracker_io import read_tracker
from ..robots.kinematics import PRESETS, read_kinematics


#: 1σ per coordinate at 1 m (A + B, mm) a laser tracker can have: from 0.1 µm (far better than
#: any: 10 nm given in mm is a value in metres) to 5 mm (a value in µm).
TRACKER_NOISE_AT_1M_MM = (1e-4, 5.0)


def add_estimation_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``tracker`` and ``base-link``."""
    p.add_argument("--method", choices=METHODS, default="points",
                   help="points: joint ML fit of every measurement (default); single-axis: the "
                        "paper's circle method")
    p.add_argument("--noise", nargs=2, type=float, metavar=("A", "B"), default=(0.010, 0.003),
                   help="tracker 1σ per coord. A mm + B mm/m of distance (default 0.010 0.003)")
    p.add_argument("--joint-noise", type=float, default=0.0005, metavar="DEG",
                   help="1σ of the joint readings in degrees (default 0.0005)")
    p.add_argument("--pose-format", default="abb", choices=("abb", "kuka", "ur", "matrix"),
                   help="format of the f_ flange pose columns (default abb)")
    p.add_argument("--allow-inconsistent", action="store_true",
                   help="return a result even when the fit's residuals are far beyond any real "
                        "arm's kinematic errors (default: refuse, exit status 5)")
    p.add_argument("--json", action="store_true", help="print one JSON document on stdout")


def noise_from_args(args) -> TrackerNoise:
    """The tracker noise model of ``--noise A B`` and ``--joint-noise``; InputError naming the
    option (argparse's ``type=float`` lets ``nan`` and negative values through)."""
    a, b = args.noise
    if not (np.isfinite([a, b]).all() and a >= 0 and b >= 0 and a + b > 0):
        raise InputError(f"--noise is {a:g} {b:g}, expected two non-negative numbers A (mm) and "
                         f"B (mm/m), not both zero.")
    lo, hi = TRACKER_NOISE_AT_1M_MM
    if not lo <= a + b <= hi:
        raise InputError(f"--noise is {a:g} {b:g}, i.e. {a + b:g} mm at 1 m, outside what a "
                         f"laser tracker measures ({lo:g} to {hi:g} mm), expected A in mm and B "
                         f"in mm/m (metres or micrometres by mistake?).")
    if not (np.isfinite(args.joint_noise) and args.joint_noise >= 0):
        raise InputError(f"--joint-noise is {args.joint_noise:g}, expected a non-negative number "
                         f"of degrees.")
    return TrackerNoise(a, b, args.joint_noise)


def smr_from_args(values, option: str) -> np.ndarray | None:
    """A known SMR offset ``--smr X Y Z`` (mm) or None; InputError naming ``option`` unless
    finite."""
    if values is None:
        return None
    smr = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(smr)):
        raise InputError(f"{option} is {' '.join(f'{v:g}' for v in smr)}, expected three finite "
                         f"numbers (mm, SMR centre in the flange frame).")
    return smr


def estimate_from_file(path, kinematics, args, smr) -> TrackerResult:
    """Read one tracker file and estimate its robot's ``base2tracker``."""
    model = None if kinematics is None else read_kinematics(kinematics)
    data = read_tracker(path, args.pose_format)
    check_readings_agree(data, model, args.allow_inconsistent)
    result = estimate_base2tracker(data, model, args.method, smr, noise_from_args(args))
    check_registration_plausible(result, args.allow_inconsistent)
    return result


def format_matrix(T) -> str:
    return "\n".join("  [" + ", ".join(f"{v:12.6f}" for v in row) + "]" for row in np.asarray(T))


def summary_lines(name: str, r: TrackerResult) -> list[str]:
    s = r.std
    lines = [f"{name} ({r.method}, {len(r.residuals)} points, RMS {r.rms_mm:.4f} mm, "
             f"chi2/dof {r.chi2_per_dof:.2f}):", format_matrix(r.base2tracker),
             f"  1σ rotation {s['rotation_deg']:.5f}°, translation {s['translation_mm']:.4f} mm "
             f"(linearised covariance)",
             "  smr_in_flange [" + ", ".join(f"{v:.4f}" for v in r.smr_in_flange) + "] mm"
             + (" (given)" if r.smr_fixed else f", 1σ {s['smr_mm']:.4f} mm")]
    for c in r.circles:
        ci = c.circle
        lines.append(f"  circle '{c.sweep}' joint {c.joint}: radius {ci.radius:.4f} mm, arc "
                     f"{ci.arc_deg:.1f}°, RMS {ci.rms_mm:.4f} mm, normal ± "
                     f"{ci.normal_std_deg:.4f}°")
    return lines


def run(args) -> int:
    smr = smr_from_args(args.smr, "--smr")
    result = estimate_from_file(args.file, args.kinematics, args, smr)
    for w in result.warnings:
        print(f"flangecal tracker: warning: {w}", file=sys.stderr)
    if args.json:
        sys.stdout.write(dumps_json(result.to_document()))
    else:
        print("\n".join(summary_lines("base2tracker", result)))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tracker", help="a robot's base2tracker from laser-tracker sweeps of an SMR",
        description="Estimate a robot's base pose in the laser-tracker frame (base2tracker) and "
                    "the SMR offset on its flange from a tracker CSV (formats.md).")
    p.add_argument("file", help="tracker CSV: sweep, joint, x, y, z, q1..q6 and/or f_ columns")
    p.add_argument("--kinematics", metavar="FILE|PRESET",
                   help=f"kinematic model YAML or preset ({', '.join(PRESETS)}); needed for "
                        f"joint readings")
    p.add_argument("--smr", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="known SMR centre in the flange frame (mm), held fixed")
    add_estimation_options(p)
    p.set_defaults(func=run)
