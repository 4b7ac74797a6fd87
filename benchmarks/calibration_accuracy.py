"""Accuracy of the whole calibration on simulated cells: the paper's method, the joint ML
estimate, and OpenCV's hand-eye solvers fed with this project's flange poses.

Protocol
--------
For every seed a cell is simulated (``flangecal.sim.cell``), its images rendered and written as a
session; the flange pose of every image is estimated once with the project's vision
(``estimate_flange_pose``: the refined estimate, and the paper's single-image method for the
paper chain). Then, for each robot-reading noise level, the readings are redrawn around the true
flange poses and the cell is calibrated by

- ``paper``: ``flangecal.calibrate(method="paper")`` — eq. (1) + five-pose fusion with the
  tracker (``paper`` preset); the closed-form A X = Y B (Shah) on the paper's poses
  (``free`` preset);
- ``ml``: ``flangecal.calibrate(method="ml")``, the joint maximum-likelihood estimate;
- ``cv2 <method>`` (``free`` preset only, where the vision robot moves):
  ``cv2.calibrateRobotWorldHandEye`` (Shah, Li) with world = the target robot's base
  (``tbase2cam_i = tflange2cam_i @ inv(tflange2tbase_i)``, the same refined flange poses), and
  ``cv2.calibrateHandEye`` (Tsai, Park, Daniilidis) for ``cam2vflange``, with ``tbase2vbase``
  then averaged over the shots.

Errors against the truth (geodesic rotation angle, Euclidean translation) are summarised by the
median and the 95th percentile over seeds. Image-noise levels are render presets: ``standard``
(``RenderOptions.thick()``) and ``hard`` (2× read noise, half the photon count, 15 % wider
blur); ``--image-levels raycast`` renders with the ray-traced ``sim.raycast`` instead (one
random light and set of materials per cell, ``RaycastOptions.randomized``).

Run ``python benchmarks/calibration_accuracy.py`` (``--seeds``, ``--presets``, ``--no-docs``);
the table is printed and written into ``docs/calibration.md`` between the
``calibration_accuracy`` markers. The default grid runs in about ten minutes on two cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from flangecal.calib.calibrate import calibrate, default_pose_estimator
from flangecal.calib.session import ReadingNoise as SessionNoise
from flangecal.calib.session import RobotSpec, read_session
from flangecal.errors import FlangecalError
from flangecal.geometry.transforms import (
    exp_pose,
    invert_transform,
    orthonormalize,
    log_pose,
    transform_errors,
    transform_from,
)
from flangecal.sim.cell import ReadingNoise, simulate_cell
from flangecal.sim.raycast import RaycastOptions, raycast_flange
from flangecal.sim.render import RenderOptions
from flangecal.sim.session_writer import write_session

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "calibration.md"
START, END = "<!-- calibration_accuracy:start -->", "<!-- calibration_accuracy:end -->"

#: Robot-reading noise levels (1σ per axis): exact readings (noise 0, the default 1× declared, as a
#: user who copies the data sheet would), the simulation default (IRB 1400 repeatability) and 4×
#: (declared as drawn).
READING_LEVELS = {"0 (1× declared)": 0.0, "1×": 1.0, "4×": 4.0}
CV2_AXYB = [("Shah", cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH),
            ("Li", cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI)]
CV2_AXXB = [("Tsai", cv2.CALIB_HAND_EYE_TSAI), ("Park", cv2.CALIB_HAND_EYE_PARK),
            ("Daniilidis", cv2.CALIB_HAND_EYE_DANIILIDIS)]


def image_levels() -> dict:
    standard = RenderOptions.thick()
    # twice the read noise, half the photons (≈ 1.4× the shot noise), 15 % more blur; at 4×,
    # a quarter and 30 % the coarse detection fails on most cells
    hard = dataclasses.replace(standard, read_noise=standard.read_noise * 2.0,
                               shot_noise=standard.shot_noise / 2.0,
                               blur_sigma_px=standard.blur_sigma_px * 1.15)
    return {"standard": standard, "hard": hard, "raycast": RaycastCell}


class RaycastCell:
    """Renders a cell's shots with the ray-traced ``sim.raycast``: one light and one set of
    materials per cell (``RaycastOptions.randomized``, drawn at the first shot), as in a real
    cell whose lamp does not move."""

    def __init__(self):
        self.options = None

    def __call__(self, camera, flange, flange2cam, rng):
        if self.options is None:
            self.options = RaycastOptions.randomized(rng, flange2cam, flange.thickness > 0)
        return raycast_flange(camera, flange, flange2cam, self.options, rng)


class CachedPoses:
    """``calibrate``'s pose estimator, computing each (image, method) flange pose once."""

    def __init__(self):
        self.cache = {}

    def __call__(self, shot, session, method):
        key = (str(shot.path), "paper" if method == "paper" else "refined")
        if key not in self.cache:
            self.cache[key] = default_pose_estimator(shot, session, method)
        return self.cache[key]


def redraw_readings(session, cell, factor: float, rng: np.random.Generator):
    """The session with both robots' readings redrawn at ``factor`` × the simulated noise,
    declared at that level (exact readings, ``factor`` 0, are declared at 1×)."""
    noise = cell.noise.scaled(factor)
    declared = cell.noise.scaled(factor if factor > 0 else 1.0)
    sr, st = math.radians(noise.pose_rot_deg), noise.pose_trans_mm

    def reading(T):
        delta = np.concatenate([rng.normal(scale=sr, size=3), rng.normal(scale=st, size=3)])
        return exp_pose(delta) @ T

    shots = tuple(dataclasses.replace(s, tflange2tbase=reading(c.tflange2tbase),
                                      vflange2vbase=reading(c.vflange2vbase))
                  for s, c in zip(session.shots, cell.shots))
    spec = SessionNoise(rotation_deg=declared.pose_rot_deg,
                        translation_mm=declared.pose_trans_mm)
    robots = {k: RobotSpec(v.kinematics, spec) for k, v in session.robots.items()}
    return dataclasses.replace(session, shots=shots, robots=robots)


def opencv_solutions(session, poses: CachedPoses) -> dict:
    """cam2vflange, tbase2vbase from OpenCV's solvers fed with the refined flange poses."""
    cal = [s for s in session.shots if s.role == "calibrate"]
    F = [poses(s, session, "ml").flange2cam for s in cal]
    tbase2cam = [f @ invert_transform(s.tflange2tbase) for f, s in zip(F, cal)]
    vbase2vflange = [invert_transform(s.vflange2vbase) for s in cal]
    out = {}
    for name, m in CV2_AXYB:
        R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
            [T[:3, :3] for T in tbase2cam], [T[:3, 3:] for T in tbase2cam],
            [T[:3, :3] for T in vbase2vflange], [T[:3, 3:] for T in vbase2vflange], method=m)
        vbase2tbase = transform_from(R_b2w, np.ravel(t_b2w))
        vflange2cam = transform_from(R_g2c, np.ravel(t_g2c))
        out[f"cv2 {name}"] = (invert_transform(vflange2cam), invert_transform(vbase2tbase))
    for name, m in CV2_AXXB:
        R, t = cv2.calibrateHandEye([s.vflange2vbase[:3, :3] for s in cal],
                                    [s.vflange2vbase[:3, 3] for s in cal],
                                    [T[:3, :3] for T in tbase2cam], [T[:3, 3] for T in tbase2cam],
                                    method=m)
        X = transform_from(orthonormalize(R), np.ravel(t))
        # tbase2vbase_i = vflange2vbase_i X tbase2cam_i, averaged (chordal rotation mean)
        Ys = [s.vflange2vbase @ X @ T for s, T in zip(cal, tbase2cam)]
        Y = transform_from(orthonormalize(sum(y[:3, :3] for y in Ys)),
                           np.mean([y[:3, 3] for y in Ys], axis=0))
        out[f"cv2 {name} (AX=XB)"] = (X, Y)
    return out


def run_cell(preset: str, seed: int, image_level: str, render_options, workdir: Path) -> list[dict]:
    """All methods × reading levels on one rendered cell."""
    rows = []
    t0 = time.perf_counter()
    if isinstance(render_options, type):  # a renderer class: a fresh one per cell
        render_options = render_options()
    cell = simulate_cell(np.random.default_rng(seed), preset, render_options, seed=seed)
    out = workdir / f"{preset}_{image_level}_{seed}"
    write_session(cell, out)
    base = read_session(out / "session.yaml")
    poses = CachedPoses()
    t_sim = time.perf_counter() - t0
    for level, factor in READING_LEVELS.items():
        session = redraw_readings(base, cell, factor, np.random.default_rng(10_000 + seed))
        sols = {}
        timing = {}
        nees = {}
        excluded = {}
        for method in ("paper", "ml"):
            t = time.perf_counter()
            try:
                r = calibrate(session, method=method, pose_estimator=poses)
                sols[method] = (r.cam2vflange, r.tbase2vbase)
                nees[method] = (mahalanobis2(r.cam2vflange, cell.cam2vflange, r.cov_cam2vflange),
                                mahalanobis2(r.tbase2vbase, cell.tbase2vbase, r.cov_tbase2vbase))
                if r.excluded_shots:
                    excluded[method] = len(r.excluded_shots)
            except Exception as exc:  # a failure is a result of the benchmark, not a crash
                print(f"  {preset} seed {seed} {image_level} {level} {method}: {exc}",
                      file=sys.stderr)
                rows.append({"preset": preset, "seed": seed, "image": image_level,
                             "reading": level, "method": method, "failed": True})
            timing[method] = time.perf_counter() - t
        if preset == "free":
            try:
                sols.update(opencv_solutions(session, poses))
            except FlangecalError as exc:  # a shot's image failed: no OpenCV rows for this cell
                print(f"  {preset} seed {seed} {image_level} {level} OpenCV: {exc}",
                      file=sys.stderr)
        for name, (X, Y) in sols.items():
            rx, tx = transform_errors(X, cell.cam2vflange)
            ry, ty = transform_errors(Y, cell.tbase2vbase)
            nx, ny = nees.get(name, (float("nan"), float("nan")))
            rows.append({"preset": preset, "seed": seed, "image": image_level, "reading": level,
                         "method": name, "X_rot_deg": rx, "X_trans_mm": tx, "Y_rot_deg": ry,
                         "Y_trans_mm": ty, "X_nees": nx, "Y_nees": ny,
                         "excluded": excluded.get(name, 0),
                         "seconds": timing.get(name, float("nan"))})
    print(f"  {preset:5s} seed {seed} {image_level:8s}: simulate+write {t_sim:.1f} s, "
          f"total {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return rows


def mahalanobis2(est, truth, cov) -> float:
    """Squared Mahalanobis distance of the error (NEES; χ²(6) for an honest covariance), NaN
    without a usable covariance (a fixed base link has a zero one)."""
    cov = np.asarray(cov, dtype=np.float64)
    if not np.all(np.isfinite(cov)) or np.linalg.matrix_rank(cov) < 6:
        return float("nan")
    e = log_pose(truth, est)
    return float(e @ np.linalg.solve(cov, e))


def summarise(rows: list[dict]) -> str:
    """Markdown table: median / p95 of each error per preset, image level, reading level, method."""
    keys = []
    for r in rows:
        k = (r["preset"], r["image"], r["reading"], r["method"])
        if k not in keys:
            keys.append(k)
    lines = ["| preset | image noise | reading noise | method | n "
             "| cam2vflange rot (°) median / p95 "
             "| cam2vflange trans (mm) median / p95 | tbase2vbase rot (°) median / p95 "
             "| tbase2vbase trans (mm) median / p95 | NEES cam2vflange / tbase2vbase (median) "
             "| shots left out |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for k in keys:
        every = [r for r in rows if (r["preset"], r["image"], r["reading"], r["method"]) == k]
        sel = [r for r in every if not r.get("failed")]
        failed = len(every) - len(sel)

        def mp(field, nd):
            if not sel:
                return "—"
            v = np.array([r[field] for r in sel])
            return f"{np.median(v):.{nd}f} / {np.percentile(v, 95):.{nd}f}"
        n = f"{len(sel)}" + (f" ({failed} failed)" if failed else "")

        def nees(field):
            v = np.array([r.get(field, np.nan) for r in sel], dtype=float)
            v = v[np.isfinite(v)]
            return f"{np.median(v):.1f}" if v.size else "—"
        n_excl = sum(int(r.get("excluded", 0)) for r in sel)
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {n} | {mp('X_rot_deg', 4)} | "
                     f"{mp('X_trans_mm', 3)} | {mp('Y_rot_deg', 4)} | {mp('Y_trans_mm', 3)} | "
                     f"{nees('X_nees')} / {nees('Y_nees')} | {n_excl if k[3] == 'ml' else '—'} |")
    return "\n".join(lines)


def honest_median_range(n: int, level: float = 0.95, draws: int = 100_000) -> tuple[float, float]:
    """Central ``level`` range of the median of ``n`` χ²(6) values (what ``n`` honest NEES
    values give), by Monte Carlo with a fixed generator (``draws`` medians)."""
    rng = np.random.default_rng(20_240_501)
    medians = np.median(rng.chisquare(6, size=(draws, n)), axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(medians, [tail, 100.0 - tail])
    return float(lo), float(hi)


def write_doc(block: str) -> None:
    text = DOC.read_text(encoding="utf-8") if DOC.exists() else "# Calibration\n"
    if START in text and END in text:
        pre, rest = text.split(START, 1)
        post = rest.split(END, 1)[1]
        text = pre + START + "\n" + block + "\n" + END + post
    else:
        text = (text.rstrip("\n") + "\n\n## Benchmark: paper vs. ml vs. OpenCV over seeds and "
                "noise levels\n\n" + START + "\n" + block + "\n" + END + "\n")
    DOC.write_text(text, encoding="utf-8")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=4, help="cells per preset and image level")
    ap.add_argument("--presets", nargs="+", default=["paper", "free"], choices=["paper", "free"])
    ap.add_argument("--image-levels", nargs="+", default=["standard", "hard"],
                    choices=list(image_levels()))
    ap.add_argument("--no-docs", action="store_true", help="print only, do not edit docs/")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = []
    levels = image_levels()
    with tempfile.TemporaryDirectory(prefix="flangecal-bench-") as tmp:
        for preset in args.presets:
            for image_level in args.image_levels:
                for seed in range(args.seeds):
                    rows += run_cell(preset, seed, image_level, levels[image_level], Path(tmp))
    elapsed = time.perf_counter() - t0
    table = summarise(rows)
    noise = ReadingNoise()
    lo, hi = honest_median_range(args.seeds)
    block = (f"### Monte Carlo: paper method vs. joint ML vs. OpenCV "
             f"(`benchmarks/calibration_accuracy.py`)\n\n"
             f"Simulated cells (`flangecal.sim.cell`; images rendered with the render preset of "
             f"each image-noise level, flange poses from this project's vision), {args.seeds} "
             f"seeds per preset and image-noise level, errors against the truth. Reading noise "
             f"1× = {noise.pose_rot_deg}° and {noise.pose_trans_mm} mm (1σ per axis, left "
             f"perturbation in the robot base) on every robot reading, redrawn per level and "
             f"declared as drawn; `0 (1× declared)`: exact readings with the 1× declaration (a "
             f"session that copies the data sheet). `paper` is eq. (1) + the five-pose fusion "
             f"with the tracker (`paper` preset) and the closed-form A X = Y B (Shah) on the "
             f"paper method's poses (`free` preset); the OpenCV rows are "
             f"`cv2.calibrateRobotWorldHandEye` (Shah, Li; world = the target base) and "
             f"`cv2.calibrateHandEye` (Tsai, Park, Daniilidis; `tbase2vbase` then averaged over "
             f"the shots), fed with the refined flange poses. NEES: squared Mahalanobis distance "
             f"of the error under the reported covariance (median; 5.35 for an honest one, and "
             f"the median of {args.seeds} honest values lies in {lo:.1f}–{hi:.1f} (95 %); the "
             f"reading levels share their standard-normal draws, so their rows share that "
             f"luck). "
             f"Shots left out: total over the seeds (`ml`'s leave-one-out screening). Produced "
             f"by `python benchmarks/calibration_accuracy.py --seeds {args.seeds}` in "
             f"{elapsed / 60:.1f} min on 2 shared cores.\n\n" + table)
    print(table)
    if not args.no_docs and "raycast" not in args.image_levels:
        write_doc(block)
        print(f"written to {DOC}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
