"""Accuracy of flangecal's hand-eye solvers against OpenCV's classical closed forms.

Two protocols, both on the eye-in-hand problem (camera on the gripper, X = ``cam2gripper``):

1. **Synthetic** (the literature's protocol): random cells with 15 poses, Gaussian noise on
   every robot and camera pose (per axis, rotation 0.05-1°, translation 0.05-1 mm), ≥ 100
   trials per level; errors of the estimated ``cam2gripper`` against the truth, medians.
   One more level adds 20 % gross outlier poses.
2. **Published data**: Tabb & Ahmad Yousef's robot-world/hand-eye Dataset 1 (88 poses,
   ``benchmarks/data/handeye/tabb2017_dataset1``, see the README there). There is no ground
   truth, so every method is scored by 4-fold cross-validation: fit on 3/4 of the poses,
   predict the held-out camera poses ``target2cam_k = inv(X) @ inv(gripper2base_k) @
   target2base`` (``target2base`` from the training poses, the same way for every method) and
   compare with the measured ones. The distance to the authors' own reprojection-error estimate
   is shown for reference.

Run ``python benchmarks/handeye_accuracy.py`` (``--trials``, ``--seed``, ``--no-docs``); the
tables are printed and written into ``docs/handeye.md`` between the ``handeye_accuracy``
markers.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from flangecal.calib.handeye import handeye_motions, solve_axxb, solve_axyb
from flangecal.geometry.transforms import (
    exp_pose,
    invert_transform,
    matrix_from_rotvec,
    orthonormalize,
    random_rotation,
    random_transform,
    transform_errors,
    transform_from,
)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "benchmarks" / "data" / "handeye" / "tabb2017_dataset1"
DOC = ROOT / "docs" / "handeye.md"
START, END = "<!-- handeye_accuracy:start -->", "<!-- handeye_accuracy:end -->"

NOISE_LEVELS = [(0.05, 0.05), (0.1, 0.1), (0.25, 0.25), (0.5, 0.5), (1.0, 1.0)]
N_POSES = 15
CV2_AXXB = [("Tsai", cv2.CALIB_HAND_EYE_TSAI), ("Park", cv2.CALIB_HAND_EYE_PARK),
            ("Horaud", cv2.CALIB_HAND_EYE_HORAUD), ("Andreff", cv2.CALIB_HAND_EYE_ANDREFF),
            ("Daniilidis", cv2.CALIB_HAND_EYE_DANIILIDIS)]
CV2_AXYB = [("Shah", cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH),
            ("Li", cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI)]
OURS = ["ours AX=XB park+refine", "ours AX=XB robust+refine",
        "ours AX=YB shah+refine", "ours AX=YB robust+refine"]
CLASSICAL = [f"cv2 {m}" for m, _ in CV2_AXXB + CV2_AXYB]


# --------------------------------------------------------------------------------------------
# solvers under test, all returning cam2gripper from absolute poses
def solve_all(gripper2base, target2cam, rng):
    out = {}
    G, C = gripper2base, target2cam
    for name, flag in CV2_AXXB:
        try:
            R, t = cv2.calibrateHandEye(G[:, :3, :3], G[:, :3, 3], C[:, :3, :3], C[:, :3, 3],
                                        method=flag)
        except cv2.error:
            R = t = None
        ok = R is not None and np.all(np.isfinite(R)) and np.all(np.isfinite(t))
        # a non-finite result counts as a failure (infinite error), not a crash
        out[f"cv2 {name}"] = transform_from(orthonormalize(R), t.ravel()) if ok else None
    base2gripper = invert_transform(G)
    for name, flag in CV2_AXYB:
        _, _, R, t = cv2.calibrateRobotWorldHandEye(
            list(C[:, :3, :3]), list(C[:, :3, 3:]), list(base2gripper[:, :3, :3]),
            list(base2gripper[:, :3, 3:]), method=flag)
        out[f"cv2 {name}"] = invert_transform(transform_from(R, t.ravel()))
    A, B = handeye_motions(G, C, pairs="all")  # the same motions OpenCV forms
    out[OURS[0]] = solve_axxb(A, B)
    out[OURS[1]] = solve_axxb(A, B, robust=True, rng=rng)
    out[OURS[2]] = invert_transform(solve_axyb(C, base2gripper)[1])
    out[OURS[3]] = invert_transform(solve_axyb(C, base2gripper, robust=True, rng=rng)[1])
    return out


# --------------------------------------------------------------------------------------------
# synthetic protocol
def perturb(T, sigma_rot_deg, sigma_trans_mm, rng):
    noise = [exp_pose(np.concatenate([rng.normal(scale=np.radians(sigma_rot_deg), size=3),
                                      rng.normal(scale=sigma_trans_mm, size=3)]))
             for _ in range(T.shape[0])]
    return np.array(noise) @ T


def random_cell(rng, sigma_rot_deg, sigma_trans_mm, n_outliers=0):
    """A camera on a gripper looking at a fixed target ~0.8 m away; 15 noisy poses."""
    cam2gripper = random_transform(rng, 80.0)
    target2base = transform_from(random_rotation(rng), [800.0, 0.0, 0.0])
    gripper2base = np.array([
        transform_from(random_rotation(rng, np.radians(40.0)),
                       rng.normal(scale=150.0, size=3) + [500.0, 0.0, 400.0])
        for _ in range(N_POSES)])
    target2cam = (invert_transform(cam2gripper)[None] @ invert_transform(gripper2base)
                  @ target2base[None])
    gripper2base = perturb(gripper2base, sigma_rot_deg, sigma_trans_mm, rng)
    target2cam = perturb(target2cam, sigma_rot_deg, sigma_trans_mm, rng)
    for k in rng.choice(N_POSES, size=n_outliers, replace=False):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        gross = transform_from(matrix_from_rotvec(axis * np.radians(rng.uniform(5, 30))),
                               rng.normal(scale=80.0, size=3))
        target2cam[k] = gross @ target2cam[k]
    return cam2gripper, gripper2base, target2cam


def synthetic(trials, seed):
    rng = np.random.default_rng(seed)
    levels = [(sr, st, 0) for sr, st in NOISE_LEVELS] + [(0.1, 0.1, 3)]
    results = []
    for sr, st, n_out in levels:
        errors = {}
        for _ in range(trials):
            X, G, C = random_cell(rng, sr, st, n_out)
            for name, est in solve_all(G, C, rng).items():
                err = (np.inf, np.inf) if est is None else transform_errors(est, X)
                errors.setdefault(name, []).append(err)
        med = {k: np.median(np.array(v), axis=0) for k, v in errors.items()}
        results.append(((sr, st, n_out), med))
    return results


# --------------------------------------------------------------------------------------------
# published data: Tabb & Ahmad Yousef 2017, dataset 1
def read_tabb():
    """``(gripper2base, target2cam, gripper2cam_reference)`` of the published dataset."""
    tokens = (DATA / "robot_cali.txt").read_text().split()
    n = int(tokens[0])
    base2gripper = np.array(tokens[1:1 + 16 * n], dtype=np.float64).reshape(n, 4, 4)
    rows = [line.split() for line in (DATA / "cali.txt").read_text().splitlines()[1:]
            if line.strip()]
    # per line: image name, K (9), R (9, row-major), t (3, mm), distortion (8)
    target2cam = np.array([transform_from(orthonormalize(np.array(r[10:19], float)
                                                         .reshape(3, 3)),
                                          np.array(r[19:22], float)) for r in rows])
    base2gripper[:, :3, :3] = [orthonormalize(R) for R in base2gripper[:, :3, :3]]
    lines = (DATA / "rwhe_AA_RPI_transformations.txt").read_text().splitlines()
    z = lines.index("Z 0")
    reference = np.array([line.split() for line in lines[z + 1:z + 5]], dtype=np.float64)
    reference[:3, :3] = orthonormalize(reference[:3, :3])
    return invert_transform(base2gripper), target2cam, reference


def mean_transform(T):
    """Chordal mean rotation and mean translation of a stack of transforms."""
    return transform_from(orthonormalize(T[:, :3, :3].sum(0)), T[:, :3, 3].mean(0))


def tabb(seed, folds=4):
    gripper2base, target2cam, reference = read_tabb()
    n = gripper2base.shape[0]
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    pred_err = {}
    for f in range(folds):
        test = order[f::folds]
        train = np.setdiff1d(order, test)
        for name, H in solve_all(gripper2base[train], target2cam[train], rng).items():
            if H is None:
                pred_err.setdefault(name, []).extend([(np.inf, np.inf)] * len(test))
                continue
            target2base = mean_transform(gripper2base[train] @ H[None] @ target2cam[train])
            for k in test:
                pred = invert_transform(H) @ invert_transform(gripper2base[k]) @ target2base
                pred_err.setdefault(name, []).append(transform_errors(pred, target2cam[k]))
    full = solve_all(gripper2base, target2cam, rng)
    rows = {}
    for name, errs in pred_err.items():
        e = np.array(errs)
        H = full[name]
        ref = (np.inf, np.inf) if H is None else transform_errors(invert_transform(H), reference)
        rows[name] = (np.median(e[:, 0]), np.median(e[:, 1]), ref[0], ref[1])
    return n, rows


# --------------------------------------------------------------------------------------------
# reporting
def fmt(v, digits):
    return "fails" if not np.isfinite(v) else f"{v:.{digits}f}"


def synthetic_markdown(results, trials):
    names = CLASSICAL + OURS
    head = ["method"] + [f"{sr:g}° / {st:g} mm" + (" + 20 % outliers" if n else "")
                         for (sr, st, n), _ in results]
    lines = [f"Synthetic eye-in-hand cells, {N_POSES} poses, noise on every robot and camera "
             f"pose; median error of `cam2gripper` over {trials} trials, **rotation ° / "
             "translation mm**; per-axis noise σ in the header.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in names:
        cells = []
        for _, med in results:
            r, t = med[name]
            cells.append(f"{fmt(r, 3)} / {fmt(t, 2)}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    verdict = []
    for (sr, st, n), med in results:
        if n:
            continue
        best_r = min(med[c][0] for c in CLASSICAL)
        best_t = min(med[c][1] for c in CLASSICAL)
        ours_r = min(med[o][0] for o in OURS[::2])
        ours_t = min(med[o][1] for o in OURS[::2])
        verdict.append(f"{sr:g}°/{st:g} mm: ours {ours_r:.3f}°/{ours_t:.2f} mm vs best "
                       f"classical {best_r:.3f}°/{best_t:.2f} mm "
                       f"({'≤' if ours_r <= best_r and ours_t <= best_t else 'NOT ≤'})")
    lines += ["", "Best of ours (non-robust) against the best classical method per level: "
              + "; ".join(verdict) + "."]
    return lines


def tabb_markdown(n, rows):
    lines = [f"Tabb & Ahmad Yousef, Dataset 1 ({n} poses, real robot and camera): 4-fold "
             "cross-validation, median error of the **predicted held-out camera pose** "
             "(rotation ° / translation mm, target ~2 m from the camera), and the distance of "
             "`cam2gripper` fitted on all poses to the authors' reprojection-error estimate "
             "(`rwhe_AA_RPI`, a reference, not ground truth).", "",
             "| method | held-out pose ° | held-out pose mm | vs reference ° | vs reference mm |",
             "|---|---|---|---|---|"]
    for name in CLASSICAL + OURS:
        pr, pt, rr, rt = rows[name]
        lines.append(f"| {name} | {fmt(pr, 3)} | {fmt(pt, 2)} | {fmt(rr, 3)} | {fmt(rt, 1)} |")
    return lines


def write_doc(block):
    text = DOC.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"{DOC} lacks the {START} / {END} markers")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    DOC.write_text(head + START + "\n" + block + "\n" + END + tail)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-docs", action="store_true", help="do not update docs/handeye.md")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    results = synthetic(args.trials, args.seed)
    n, rows = tabb(args.seed)
    lines = synthetic_markdown(results, args.trials) + [""] + tabb_markdown(n, rows)
    lines += ["", f"_Generated by `benchmarks/handeye_accuracy.py --trials {args.trials} "
                  f"--seed {args.seed}` (OpenCV {cv2.__version__}, "
                  f"{time.perf_counter() - t0:.0f} s)._"]
    block = "\n".join(lines)
    print(block)
    if not args.no_docs:
        write_doc(block)
    return 0


if __name__ == "__main__":
    sys.exit(main())
