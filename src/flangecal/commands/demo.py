"""``flangecal demo``: the paper's whole procedure on a simulated cell, against the truth.

Simulates the paper's cell (two IRB 1400s, the camera on the vision robot's flange, five coplanar
target shots and two validation shots, tracker sweeps of both robots), writes it as a session,
calibrates it with the paper's method (single image and five-pose fusion) and with the joint
maximum-likelihood estimate, and prints one table of errors against the simulation's truth with
the paper's published figures beside them.
"""

from __future__ import annotations

import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .._io import atomic_write_text, dumps_json, make_dirs, remove_dirs
from ..errors import InputError, file_system_error
from ..geometry.transforms import invert_transform, transform_errors

log = logging.getLogger(__name__)

#: The paper's published figures (Wei, Zhang & Zhang 2011, §3; see docs/demo.md).
PAPER = {
    "t_single_mm": (59.838, 1.173, 104.261),
    "t_fused_mm": (61.930, 0.995, 104.174),
    "validation_single_deg": (0.345, 0.410),
    "validation_fused_deg": (0.187, 0.229),
}


def _validation_errors(session, shot_result_flange2cam: dict, cam2vflange, tbase2vbase):
    """(normal, rotation, position) errors of every validate shot for one calibration."""
    from ..calib.validation import validate_shot

    out = []
    for s in session.shots:
        if s.role != "validate":
            continue
        v = validate_shot(s.image, shot_result_flange2cam[s.image], s.tflange2tbase,
                          s.vflange2vbase, cam2vflange, tbase2vbase)
        out.append((v.normal_error_deg, v.rotation_error_deg, v.position_error_mm))
    return out


def run_demo(seed: int = 1, out_dir: str | Path | None = None, force: bool = False,
             pose_estimator=None) -> dict:
    """Simulate, calibrate with both methods, compare with the truth.

    Parameters
    ----------
    seed : int
        Seed of the simulated cell.
    out_dir : path, optional
        Keep everything there: ``session/`` (the simulated session and truth.json), ``paper/``
        and ``ml/`` (result files, exports, report.html). Default: a temporary folder, removed.
    force : bool
        Allow a non-empty ``out_dir``.
    pose_estimator : callable, optional
        Passed to :func:`flangecal.calib.calibrate.calibrate` (default: the project's vision).

    Returns
    -------
    dict
        ``flangecal.demo/1`` document: ``rows`` (the table), ``truth``, ``results`` (the two
        ``flangecal.result/1`` documents), ``seconds`` (per stage and total).
    """
    from ..calib.calibrate import calibrate, result_document
    from ..calib.session import read_session
    from ..sim.cell import simulate_cell
    from ..sim.session_writer import check_output_dir, write_session

    t0 = time.perf_counter()
    seconds = {}
    made: list[Path] = []  # the folders this run created for --out (it and missing parents)
    if out_dir is not None:
        root = check_output_dir(out_dir, force)
        fresh = not root.is_dir() or not any(root.iterdir())  # whatever is in it then is ours
        try:
            make_dirs(Path(root).resolve(), made)
        except OSError as exc:
            remove_dirs(made)
            raise file_system_error(exc, "create the folder", exc.filename or root) from None
        cleanup = None
    else:
        root = Path(tempfile.mkdtemp(prefix="flangecal-demo-"))
        cleanup = root
        fresh = False
    try:
        cell = simulate_cell(np.random.default_rng(seed), "paper", seed=seed)
        write_session(cell, root / "session", force=force)
        seconds["simulate"] = time.perf_counter() - t0
        session = read_session(root / "session" / "session.yaml")

        poses = _PoseCache(pose_estimator)
        results = {}
        for method in ("paper", "ml"):
            t = time.perf_counter()
            results[method] = calibrate(session, method=method, pose_estimator=poses)
            seconds[method] = time.perf_counter() - t
        docs = {m: result_document(r) for m, r in results.items()}

        truth = cell.truth()
        X_true, Y_true = cell.cam2vflange, cell.tbase2vbase
        paper = results["paper"]
        # the paper's single-image result: eq. (1) of the central shot (its Fig. 7 position 1)
        single_X = paper.shots[0].cam2vflange_eq1
        columns = {}
        for key, res, X in (("paper_single", paper, single_X),
                            ("paper_fused", paper, paper.cam2vflange),
                            ("ml", results["ml"], results["ml"].cam2vflange)):
            f2c = {s.image: s.flange2cam for s in res.shots}
            rx, tx = transform_errors(X, X_true) if X is not None else (np.nan, np.nan)
            ry, ty = transform_errors(res.tbase2vbase, Y_true)
            val = _validation_errors(session, f2c, X, res.tbase2vbase) if X is not None else []
            columns[key] = {"cam2vflange_rotation_deg": rx, "cam2vflange_translation_mm": tx,
                            "tbase2vbase_rotation_deg": ry, "tbase2vbase_translation_mm": ty,
                            "validation": val, "cam2vflange_t_mm": None if X is None else X[:3, 3]}
        rows = _table_rows(columns, docs)
        seconds["total"] = time.perf_counter() - t0

        if out_dir is not None:
            _write_outputs(root, session, results, docs, truth, cell, poses)
            atomic_write_text(root / "demo.json",
                              dumps_json(_document(seed, rows, truth, docs, seconds)))
        return _document(seed, rows, truth, docs, seconds)
    except BaseException:
        if fresh:  # a failed run leaves no folder it made, nor a half-filled one it was given
            for child in list(root.iterdir()) if root.is_dir() else []:
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child, ignore_errors=True)
                else:
                    child.unlink(missing_ok=True)
            remove_dirs(made)
        raise
    finally:
        if cleanup is not None:
            shutil.rmtree(cleanup, ignore_errors=True)


def _document(seed, rows, truth, docs, seconds) -> dict:
    return {"format": "flangecal.demo/1", "seed": seed, "rows": rows, "paper_published": PAPER,
            "truth": truth, "results": docs, "seconds": seconds}


def _table_rows(columns: dict, docs: dict) -> list[dict]:
    """The table: one dict per quantity with the three flangecal values and the paper's."""
    def col(key, fn):
        return float(fn(columns[key]))

    def val(c, i, j):
        return c["validation"][i][j] if len(c["validation"]) > i else float("nan")

    t_s, t_f = np.array(PAPER["t_single_mm"]), np.array(PAPER["t_fused_mm"])
    rows = []

    def add(name, unit, fn, published=""):
        rows.append({"quantity": name, "unit": unit,
                     "paper_single": col("paper_single", fn), "paper_fused": col("paper_fused", fn),
                     "ml": col("ml", fn), "paper_published": published})

    add("cam2vflange rotation error", "deg", lambda c: c["cam2vflange_rotation_deg"],
        "no truth in the paper")
    add("cam2vflange translation error", "mm", lambda c: c["cam2vflange_translation_mm"],
        f"1 image vs fused differ by {np.linalg.norm(t_s - t_f):.2f} mm")
    add("tbase2vbase rotation error", "deg", lambda c: c["tbase2vbase_rotation_deg"], "—")
    add("tbase2vbase translation error", "mm", lambda c: c["tbase2vbase_translation_mm"], "—")
    add("validation 1 normal error (40°)", "deg", lambda c: val(c, 0, 0),
        f"{PAPER['validation_single_deg'][0]:.3f} / {PAPER['validation_fused_deg'][0]:.3f}")
    add("validation 2 normal error (45°)", "deg", lambda c: val(c, 1, 0),
        f"{PAPER['validation_single_deg'][1]:.3f} / {PAPER['validation_fused_deg'][1]:.3f}")
    add("validation rotation error (worst)", "deg",
        lambda c: max((v[1] for v in c["validation"]), default=float("nan")), "not reported")
    add("validation position error (worst)", "mm",
        lambda c: max((v[2] for v in c["validation"]), default=float("nan")), "not reported")
    std_p, std_m = docs["paper"]["std"]["cam2vflange"], docs["ml"]["std"]["cam2vflange"]
    rows.append({"quantity": "cam2vflange 1σ rotation (reported)", "unit": "deg",
                 "paper_single": float("nan"), "paper_fused": std_p["rotation_deg"],
                 "ml": std_m["rotation_deg"], "paper_published": "not reported"})
    rows.append({"quantity": "cam2vflange 1σ translation (reported)", "unit": "mm",
                 "paper_single": float("nan"), "paper_fused": std_p["translation_mm"],
                 "ml": std_m["translation_mm"], "paper_published": "not reported"})
    return rows


def format_table(doc: dict) -> str:
    """The demo's one table, as fixed-width text."""
    head = ("quantity", "paper 1 image", "paper fused", "ml (joint)",
            "paper published 1 image / fused")
    w = (40, 14, 13, 12, 34)

    def num(x, unit):
        if x is None or not np.isfinite(x):
            return "—"
        return f"{x:.4f}" if unit == "deg" else f"{x:.3f}"

    lines = ["  ".join(h.ljust(n) if i == 0 else h.rjust(n) if i < 4 else h.ljust(n)
                       for i, (h, n) in enumerate(zip(head, w))).rstrip(),
             "  ".join("-" * n for n in w)]
    for r in doc["rows"]:
        name = f"{r['quantity']} ({r['unit']})"
        cells = [name.ljust(w[0]), num(r["paper_single"], r["unit"]).rjust(w[1]),
                 num(r["paper_fused"], r["unit"]).rjust(w[2]), num(r["ml"], r["unit"]).rjust(w[3]),
                 str(r["paper_published"])]
        lines.append("  ".join(cells).rstrip())
    s = doc["seconds"]
    lines.append("")
    lines.append(f"simulated paper cell, seed {doc['seed']}: errors against the simulation's "
                 f"truth; "
                 f"the paper's figures are from its own (real) cell.")
    lines.append(f"time: simulate {s['simulate']:.1f} s, paper {s['paper']:.1f} s, "
                 f"ml {s['ml']:.1f} s, total {s['total']:.1f} s")
    return "\n".join(lines) + "\n"


class _PoseCache:
    """The calibration's pose estimator, remembering each shot's flange pose (and its edges)."""

    def __init__(self, estimator=None):
        from ..calib.calibrate import default_pose_estimator

        self.estimator = estimator or default_pose_estimator
        self.poses: dict = {}

    def __call__(self, shot, session, method):
        key = (shot.image, method)
        if key not in self.poses:
            self.poses[key] = self.estimator(shot, session, method)
        return self.poses[key]


def _residuals(session, result, poses: _PoseCache, method: str) -> dict:
    """Edge residuals (px) of every shot under the calibrated chain (readings → model pose)."""
    from ..calib.validation import model_tflange2cam
    from ..vision.observation import edge_residuals

    out = {}
    for shot, res in zip(session.shots, result.shots):
        pose = poses.poses.get((shot.image, method))
        obs = getattr(pose, "observation", None)
        if obs is None:
            continue
        model = model_tflange2cam(result.cam2vflange, result.tbase2vbase, shot.tflange2tbase,
                                  shot.vflange2vbase)
        offset = res.edge_offset_px if np.isfinite(res.edge_offset_px) else 0.0
        out[shot.image] = edge_residuals(model, obs, offset)
    return out


def _write_outputs(root: Path, session, results: dict, docs: dict, truth: dict, cell,
                   poses: _PoseCache) -> None:
    """Result files, exports and a report (with the truth, residuals, overlays) per method."""
    from ..report.html import write_report
    from .calibrate import write_outputs

    overlays = _overlays(cell, results["ml"])
    for method, res in results.items():
        out = root / method
        write_outputs(res, docs[method], out)
        write_report(docs[method], out / "report.html", session=res.session_path, truth=truth,
                     overlays=overlays, title=f"flangecal demo — method {method}",
                     residuals=_residuals(session, res, poses, method),
                     paper_validation_deg=PAPER["validation_fused_deg"],
                     overlay_caption="The flange contours predicted by the ml calibration "
                                     "through both robots' readings (not fitted to the image), "
                                     "with the flange axes: x red (to the pin), y green, z blue.")


def _overlays(cell, result) -> dict:
    """Each shot, cropped to the flange, with the contours the calibrated chain predicts
    (``inv(X) inv(vflange2vbase) Y tflange2tbase`` from the robots' readings) drawn over it."""
    from ..vision.overlay import draw_overlay

    out = {}
    X, Y = result.cam2vflange, result.tbase2vbase
    ang = np.linspace(0.0, 2.0 * np.pi, 90, endpoint=False)
    r = cell.flange.outer_radius
    rim = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(ang), np.ones_like(ang)])
    for s in cell.shots:
        model = (invert_transform(X) @ invert_transform(s.vflange2vbase_reading) @ Y
                 @ s.tflange2tbase_reading)
        img = draw_overlay(s.image, cell.camera, cell.flange, model)
        px = cell.camera.project((model @ rim.T).T[:, :3])
        lo, hi = px.min(axis=0), px.max(axis=0)
        pad = 0.35 * (hi - lo).max()
        x0, y0 = np.maximum(np.floor(lo - pad), 0).astype(int)
        x1, y1 = np.minimum(np.ceil(hi + pad), [cell.camera.width, cell.camera.height]).astype(int)
        out[s.name] = img[y0:y1, x0:x1]
    return out


def run(args) -> int:
    if args.seed < 0:
        raise InputError(f"--seed is {args.seed}, expected a non-negative integer.")
    doc = run_demo(seed=args.seed, out_dir=args.out, force=args.force)
    if args.json:
        sys.stdout.write(dumps_json(doc))
    else:
        sys.stdout.write(format_table(doc))
        if args.out:
            sys.stdout.write(f"session, results, exports and reports written to {args.out}\n")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="the paper's procedure on a simulated cell, errors against the truth",
        description="Simulate the paper's dual-robot cell, calibrate it with the paper's method "
                    "and the joint ML estimate, and print the errors against the truth beside "
                    "the paper's published figures.")
    p.add_argument("--out", metavar="DIR", help="keep the session, results, exports and reports")
    p.add_argument("--seed", type=int, default=1, help="seed of the simulated cell (default 1)")
    p.add_argument("--json", action="store_true", help="print the flangecal.demo/1 document")
    p.add_argument("--force", action="store_true", help="allow a non-empty --out DIR")
    p.set_defaults(func=run)
