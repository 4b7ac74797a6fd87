"""Accuracy of base2tracker / SMR offset / tbase2vbase: both methods vs simulated truth.

Monte Carlo over seeds, tracker noise (×0.5, ×1, ×2 of 10 µm + 3 µm/m, 1σ), and arc spans (the
acceptance sweeps 80°/60°/180° of joints 1/3/4, and halved), two IRB 1400s with a tracker about
2 m from each base, joint readings ±0.0005° (1σ), 30 points per sweep; one extra row adds DH
errors to the true robots to show what an uncalibrated arm does. Errors are geodesic (deg) and
Euclidean (mm); "pred" is the mean linearised 1σ (RMS over axes) the tool reports, to compare
with the RMS error.

Usage: python benchmarks/tracker_accuracy.py [--seeds N] [--no-docs] [--robustness N]
Writes the table into docs/tracker.md between the tracker_accuracy markers.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

from flangecal.geometry import transforms as tf
from flangecal.metrology.base_link import base_link
from flangecal.metrology.noise import TrackerNoise
from flangecal.metrology.registration import estimate_base2tracker
from flangecal.robots.kinematics import read_kinematics
from flangecal.sim.tracker import DEFAULT_SWEEPS, dual_robot_cell, simulate_sweeps

DOCS = Path(__file__).resolve().parents[1] / "docs" / "tracker.md"
START, END = "<!-- tracker_accuracy:start -->", "<!-- tracker_accuracy:end -->"
BASE_NOISE = (0.010, 0.003)
JOINT_NOISE = 0.0005
N_POINTS = 30


def halved(sweeps):
    return {j: (start + span / 4, span / 2) for j, (start, span) in sweeps.items()}


def run_config(model, noise_scale, sweeps, seeds, dh_sigma=None):
    noise = (BASE_NOISE[0] * noise_scale, BASE_NOISE[1] * noise_scale)
    est_noise = TrackerNoise(noise[0], noise[1], JOINT_NOISE)
    rows = {"points": [], "single-axis": []}
    for seed in range(seeds):
        rng = np.random.default_rng(1000 + seed)
        cell = dual_robot_cell(rng)
        dh_t = dh_v = None
        if dh_sigma is not None:
            scale = np.array([dh_sigma[1], dh_sigma[0], dh_sigma[0], dh_sigma[1]])
            dh_t = rng.normal(size=(6, 4)) * scale
            dh_v = rng.normal(size=(6, 4)) * scale
        data_t = simulate_sweeps(rng, model, cell["tbase2tracker"], cell["smr_target"],
                                 cell["home_q"], sweeps, N_POINTS, noise, JOINT_NOISE, dh_t)
        data_v = simulate_sweeps(rng, model, cell["vbase2tracker"], cell["smr_vision"],
                                 cell["home_q"], sweeps, N_POINTS, noise, JOINT_NOISE, dh_v)
        link_truth = tf.invert_transform(cell["vbase2tracker"]) @ cell["tbase2tracker"]
        for method in rows:
            t = estimate_base2tracker(data_t, model, method, noise=est_noise)
            v = estimate_base2tracker(data_v, model, method, noise=est_noise)
            link = base_link(t, v)
            rot, trans = tf.transform_errors(t.base2tracker, cell["tbase2tracker"])
            lrot, ltrans = tf.transform_errors(link.tbase2vbase, link_truth)
            rows[method].append([rot, trans, np.linalg.norm(t.smr_in_flange - cell["smr_target"]),
                                 lrot, ltrans, t.std["rotation_deg"], t.std["translation_mm"],
                                 t.std["smr_mm"], link.std["rotation_deg"],
                                 link.std["translation_mm"]])
    return {m: np.array(v) for m, v in rows.items()}


def robustness(model, n_cells):
    """Random cells: tracker pose at 1.5-2.5 m in any orientation, random home pose, SMR offset
    30-150 mm, 10-40 points per sweep, sweeps in either direction; acceptance-level noise.
    Returns the worst errors per method and the cases beyond the acceptance bounds."""
    bounds = {"points": (0.006, 0.15, 0.03), "single-axis": (0.02, 0.4, np.inf)}
    worst = {m: np.zeros(3) for m in bounds}
    beyond = []
    for cell in range(n_cells):
        rng = np.random.default_rng(5000 + cell)
        direction = rng.normal(size=3)
        base2tracker = tf.transform_from(tf.random_rotation(rng), direction
                                         / np.linalg.norm(direction) * rng.uniform(1500, 2500))
        smr = rng.normal(size=3)
        smr *= rng.uniform(30, 150) / np.linalg.norm(smr)
        home = rng.uniform([-30, -10, -10, -60, -60, -90], [30, 30, 30, 60, 60, 90])
        if abs(home[4]) < 10:  # keep the SMR off the joint-4 axis
            home[4] = rng.choice([-1, 1]) * rng.uniform(10, 60)
        n = int(rng.integers(10, 41))
        starts = (rng.uniform(-60, -20), rng.uniform(-40, -10), rng.uniform(-120, -60))
        sweeps = {1: (starts[0], 80.0), 3: (starts[1], 60.0), 4: (starts[2], 180.0)}
        if rng.random() < 0.3:
            sweeps = {j: (s + span, -span) for j, (s, span) in sweeps.items()}
        data = simulate_sweeps(rng, model, base2tracker, smr, home, sweeps, n, BASE_NOISE,
                               JOINT_NOISE)
        for method, lim in bounds.items():
            r = estimate_base2tracker(data, model, method)
            rot, trans = tf.transform_errors(r.base2tracker, base2tracker)
            err = np.array([rot, trans, np.linalg.norm(r.smr_in_flange - smr)])
            worst[method] = np.maximum(worst[method], err)
            if np.any(err > lim):
                beyond.append((cell, method, n, err, r.std["rotation_deg"],
                               r.std["translation_mm"]))
    return worst, beyond


def fmt(errors, pred, digits):
    med, p95 = np.median(errors), np.percentile(errors, 95)
    rms = np.sqrt(np.mean(errors ** 2))
    return f"{med:.{digits}f} / {p95:.{digits}f} / {rms:.{digits}f} ({np.mean(pred):.{digits}f})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=25)
    ap.add_argument("--no-docs", action="store_true", help="print only, do not edit the docs")
    ap.add_argument("--robustness", type=int, default=0, metavar="N",
                    help="instead of the table: N randomised cells against the acceptance bounds")
    args = ap.parse_args(argv)
    model = read_kinematics("abb_irb1400")
    if args.robustness:
        worst, beyond = robustness(model, args.robustness)
        for method, w in worst.items():
            print(f"{method}: worst rotation {w[0]:.4f}°, translation {w[1]:.3f} mm, "
                  f"SMR {w[2]:.3f} mm over {args.robustness} cells")
        for cell, method, n, err, srot, strans in beyond:
            print(f"  beyond the bound: cell {cell} {method} ({n} points/sweep): {err[0]:.4f}°, "
                  f"{err[1]:.3f} mm, SMR {err[2]:.3f} mm (1σ {srot:.4f}°, {strans:.3f} mm)")
        return 0
    configs = [(0.5, "full", DEFAULT_SWEEPS, None), (1.0, "full", DEFAULT_SWEEPS, None),
               (2.0, "full", DEFAULT_SWEEPS, None), (0.5, "halved", halved(DEFAULT_SWEEPS), None),
               (1.0, "halved", halved(DEFAULT_SWEEPS), None),
               (2.0, "halved", halved(DEFAULT_SWEEPS), None),
               (1.0, "full + DH errors", DEFAULT_SWEEPS, (0.1, 0.005))]
    t0 = time.time()
    lines = [f"{args.seeds} seeds per row, {N_POINTS} points per sweep, joint noise "
             f"{JOINT_NOISE}° (1σ). Each cell: median / p95 / RMS error (mean predicted 1σ). "
             f"base2tracker and SMR are the target robot's; tbase2vbase combines both robots.",
             "",
             "| method | noise | arcs | base2tracker rot (deg) | base2tracker trans (mm) | "
             "SMR (mm) | tbase2vbase rot (deg) | tbase2vbase trans (mm) |",
             "|---|---|---|---|---|---|---|---|"]
    for scale, arcs, sweeps, dh in configs:
        res = run_config(model, scale, sweeps, args.seeds, dh)
        for method, r in res.items():
            noise = f"×{scale:g} ({10 * scale:g} µm + {3 * scale:g} µm/m)"
            lines.append(f"| {method} | {noise} | {arcs} | {fmt(r[:, 0], r[:, 5], 4)} | "
                         f"{fmt(r[:, 1], r[:, 6], 3)} | {fmt(r[:, 2], r[:, 7], 3)} | "
                         f"{fmt(r[:, 3], r[:, 8], 4)} | {fmt(r[:, 4], r[:, 9], 3)} |")
        print(lines[-2] + "\n" + lines[-1], flush=True)
    lines.append("")
    lines.append(f"DH errors row: every DH row of each true robot perturbed with 1σ 0.1 mm (a, d) "
                 f"and 0.005° (alpha, theta offset); the tool uses the nominal model. "
                 f"Run time {time.time() - t0:.0f} s.")
    table = "\n".join(lines)
    print(table)
    if not args.no_docs:
        text = DOCS.read_text(encoding="utf-8")
        if START not in text or END not in text:
            print(f"{DOCS} has no {START} ... {END} markers; table not written.", file=sys.stderr)
            return 1
        new = re.sub(re.escape(START) + ".*?" + re.escape(END),
                     lambda _: f"{START}\n{table}\n{END}", text, flags=re.S)
        DOCS.write_text(new, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
