"""A self-contained HTML report of a calibration: results with 1σ, shots, validation, figures.

One file, no external resources: inline CSS, matplotlib figures and overlay thumbnails embedded
as base64 ``data:`` URIs, so it can be mailed, archived or opened on the robot cell's PC.

Convention
----------
Reads a ``flangecal.result/1`` document (formats.md): transforms are ``a2b`` 4×4 in mm,
covariances 6×6 ``[rotation vector (rad), translation (mm)]`` left perturbations; the report
shows mm, degrees and quaternions ``(w, x, y, z)``.
"""

from __future__ import annotations

import datetime as _dt
import html
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .. import __version__
from .._io import atomic_write_text
from ..geometry.transforms import (
    angle_between_deg,
    check_transform,
    euler_zyx_deg_from_matrix,
    pose_std,
    quaternion_from_matrix,
    rotvec_from_matrix,
    transform_errors,
)
from . import plots

#: Above this edge RMS a shot is flagged (sub-pixel edges of a sharp flange give ≈ 0.1–0.3 px).
RMS_WARN_PX = 1.0
#: Above this validation normal error the result is flagged (the paper reaches 0.187°).
NORMAL_WARN_DEG = 0.2

_CSS = """
:root { --ink:#1a202c; --muted:#4a5568; --line:#e2e8f0; --bg:#f7fafc; --accent:#2b6cb0;
        --warn-bg:#fffbeb; --warn:#b45309; --ok:#276749; --bad:#c53030; }
* { box-sizing: border-box; }
body { margin:0; font:14px/1.5 -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif;
       color:var(--ink); background:var(--bg); }
header { background:#1e3a5f; color:#fff; padding:22px 36px 18px; }
header h1 { margin:0; font-size:22px; font-weight:600; letter-spacing:.2px; }
header .meta { margin-top:6px; color:#cbd5e0; font-size:12.5px; }
main { max-width:1120px; margin:0 auto; padding:20px 28px 40px; }
section { background:#fff; border:1px solid var(--line); border-radius:8px; padding:16px 20px;
          margin:18px 0; }
h2 { font-size:16px; margin:0 0 10px; color:#1e3a5f; }
h3 { font-size:14px; margin:14px 0 6px; color:var(--muted); }
.cards { display:grid; grid-template-columns: repeat(auto-fit, minmax(320px, 1fr)); gap:16px; }
.card { border:1px solid var(--line); border-radius:8px; padding:12px 16px; background:#fff; }
.card h3 { margin:0 0 2px; color:var(--ink); font-size:15px; }
.card .sub { color:var(--muted); font-size:12px; margin-bottom:8px; }
.big { font-size:20px; font-variant-numeric: tabular-nums; font-weight:600; }
.sigma { color:var(--muted); font-size:12.5px; }
table { border-collapse:collapse; width:100%; font-variant-numeric: tabular-nums; }
th, td { padding:5px 8px; border-bottom:1px solid var(--line); text-align:right; }
th { color:var(--muted); font-weight:600; font-size:12.5px; background:#f8fafc; }
td:first-child, th:first-child { text-align:left; }
td.l, th.l { text-align:left; }
pre.matrix { font:12px/1.45 "DejaVu Sans Mono", Menlo, Consolas, monospace; background:#f8fafc;
             border:1px solid var(--line); border-radius:6px; padding:8px 10px; margin:8px 0 0;
             overflow-x:auto; }
.warn { background:var(--warn-bg); border:1px solid #f6ad55; border-left:5px solid var(--warn);
        border-radius:6px; padding:10px 16px; margin:18px 0; }
.warn h2 { color:var(--warn); margin-bottom:4px; }
.warn ul { margin:4px 0 0 18px; padding:0; }
.okbox { background:#f0fff4; border:1px solid #9ae6b4; border-left:5px solid var(--ok);
         border-radius:6px; padding:10px 16px; margin:18px 0; color:var(--ok); }
.good { color:var(--ok); font-weight:600; } .bad { color:var(--bad); font-weight:600; }
.pill { display:inline-block; padding:1px 8px; border-radius:10px; font-size:11.5px;
        color:#fff; }
.pill.calibrate { background:#2b6cb0; } .pill.validate { background:#d97706; }
figure { margin:10px 0; text-align:center; } figure img { max-width:100%; }
figcaption { color:var(--muted); font-size:12px; }
.thumbs { display:grid; grid-template-columns: repeat(auto-fill, minmax(240px, 1fr)); gap:12px; }
.thumbs figure { margin:0; border:1px solid var(--line); border-radius:6px; padding:6px;
                 background:#fafafa; }
.note { color:var(--muted); font-size:12.5px; }
footer { color:var(--muted); font-size:12px; text-align:center; padding:10px 0 30px; }
"""


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _f(x: Any, nd: int = 3, unit: str = "") -> str:
    if x is None:
        return "—"
    try:
        v = float(x)
    except (TypeError, ValueError):
        return _esc(x)
    if not math.isfinite(v):
        return "—"
    return f"{v:.{nd}f}{unit}"


def _matrix_text(T: np.ndarray) -> str:
    rows = [" ".join(f"{v:12.6f}" if c < 3 else f"{v:12.4f}" for c, v in enumerate(r)) for r in T]
    return "\n".join(rows)


def _transform_card(name: str, meaning: str, T: np.ndarray, cov6, std: Mapping | None) -> str:
    t = T[:3, 3]
    q = quaternion_from_matrix(T[:3, :3])
    rv = rotvec_from_matrix(T[:3, :3])
    angle = math.degrees(np.linalg.norm(rv))
    axis = rv / np.linalg.norm(rv) if np.linalg.norm(rv) > 0 else np.array([0.0, 0.0, 1.0])
    abc = euler_zyx_deg_from_matrix(T[:3, :3])
    s = dict(std or {})
    if cov6 is not None and ("rotation_deg" not in s or "translation_mm" not in s):
        s.update(pose_std(T, cov6))
    sig = ""
    if s.get("rotation_deg") is not None:
        sig = (f"1σ: rotation {_f(s.get('rotation_deg'), 4)}°, "
               f"translation {_f(s.get('translation_mm'), 3)} mm")
    per_axis = ""
    if cov6 is not None:
        ps = pose_std(T, cov6)
        per_axis = ("<div class='sigma'>per axis 1σ: t (" + ", ".join(_f(v, 3) for v in
                    ps["translation_mm_xyz"]) + ") mm, rot (" + ", ".join(
                        _f(v, 4) for v in ps["rotation_deg_xyz"]) + ")°</div>")
    return f"""
<div class="card">
  <h3><code>{_esc(name)}</code></h3>
  <div class="sub">{_esc(meaning)}</div>
  <div class="big">t = ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) mm</div>
  <div>rotation {angle:.4f}° about ({axis[0]:.4f}, {axis[1]:.4f}, {axis[2]:.4f})</div>
  <div class="sigma">quaternion (w, x, y, z) = ({q[0]:.6f}, {q[1]:.6f}, {q[2]:.6f}, {q[3]:.6f})
    · KUKA A, B, C = ({abc[0]:.4f}, {abc[1]:.4f}, {abc[2]:.4f})°</div>
  <div class="sigma">{sig}</div>
  {per_axis}
  <pre class="matrix">{_matrix_text(T)}</pre>
</div>"""


def _auto_warnings(doc: dict) -> list[str]:
    out = []
    shots = doc.get("shots") or []
    bad = [s for s in shots if s.get("rms_px") is not None and float(s["rms_px"]) > RMS_WARN_PX]
    for s in bad:
        out.append(f"Shot {s.get('image')} has an edge RMS of {float(s['rms_px']):.2f} px "
                   f"(> {RMS_WARN_PX} px): blur, glare or a mis-detected contour; check its "
                   f"overlay.")
    if not doc.get("validation"):
        out.append("No validation shots: the result has not been checked on poses it was not "
                   "fitted to. Add two or more shots with role 'validate'.")
    for v in doc.get("validation") or []:
        e = v.get("normal_error_deg")
        if e is not None and float(e) > NORMAL_WARN_DEG:
            out.append(f"Validation shot {v.get('image')}: normal error {float(e):.3f}° "
                       f"(> {NORMAL_WARN_DEG}°).")
    return out


def _truth_rows(doc: dict, truth: Mapping) -> str:
    rows = []
    for key in ("cam2vflange", "tbase2vbase"):
        if truth.get(key) is None or doc.get(key) is None:
            continue
        est = np.asarray(doc[key], dtype=np.float64)
        tru = np.asarray(truth[key], dtype=np.float64)
        rot, pos = transform_errors(est, tru)
        std = (doc.get("std") or {}).get(key) or {}
        rows.append(f"<tr><td><code>{key}</code></td><td>{rot:.4f}</td><td>"
                    f"{_f(std.get('rotation_deg'), 4)}</td><td>{pos:.3f}</td><td>"
                    f"{_f(std.get('translation_mm'), 3)}</td></tr>")
    if not rows:
        return ""
    return ("<h3>Against the ground truth (simulation)</h3><table><tr><th>transform</th>"
            "<th>rotation error (°)</th><th>1σ (°)</th><th>position error (mm)</th>"
            "<th>1σ (mm)</th></tr>" + "".join(rows) + "</table>")


_BASE_LINK = {"tracker": "laser tracker (both robots' sweeps), refined within its covariance by ml",
              "matrix": "given matrix", "estimate": "estimated from the shots (A X = Y B)"}


def _fit_facts(doc: dict) -> str:
    """A short line of how the result was obtained (method, base link, fit statistics)."""
    facts = [f"method <b>{_esc(doc.get('method', '?'))}</b>"]
    if doc.get("base_link"):
        facts.append("base link: " + _esc(_BASE_LINK.get(doc["base_link"], doc["base_link"])))
    joint = doc.get("joint") or {}
    if joint.get("n_points"):
        facts.append(f"{int(joint['n_points'])} edge points")
    if joint.get("variance_factor") is not None:
        facts.append(f"variance factor {float(joint['variance_factor']):.2f}")
    if doc.get("seconds") is not None:
        facts.append(f"{float(doc['seconds']):.1f} s")
    return "<p class='note'>" + " · ".join(facts) + "</p>"


def _shot_geometry(shot: dict) -> tuple[str, str]:
    T = shot.get("flange2cam")
    if T is None:
        return "—", "—"
    T = np.asarray(T, dtype=np.float64)
    dist = float(np.linalg.norm(T[:3, 3]))
    # the face's normal line against the viewing ray (0° = seen face-on)
    tilt = angle_between_deg(T[:3, 2], T[:3, 3])
    tilt = min(tilt, 180.0 - tilt)
    return f"{dist:.1f}", f"{tilt:.1f}"


def write_report(result_doc: dict, path: str | os.PathLike, session: Any = None,
                 truth: Mapping | None = None, overlays: Mapping[str, np.ndarray] | None = None,
                 residuals: Mapping[str, np.ndarray] | None = None,
                 title: str = "flangecal calibration report",
                 paper_validation_deg: tuple[float, ...] = (),
                 overlay_caption: str = "Fitted model contours drawn over each image.") -> Path:
    """Write a self-contained HTML report of a calibration (atomically).

    Parameters
    ----------
    result_doc : dict
        ``flangecal.result/1`` document; optional extra keys used when present: ``warnings``
        (list of str), ``uncertainty`` (str or {"method": str}), ``session`` (str).
    path : path
        Output file (``report.html``).
    session : object, optional
        The calibration session; its ``path``/``source`` attribute (or a str) is shown.
    truth : mapping, optional
        Ground truth (``cam2vflange``, ``tbase2vbase`` 4×4) of a simulated cell: adds an error
        table and the error marks in the ellipse plots.
    overlays : mapping image name → ndarray (H, W[, 3]) uint8, optional
        Detection overlays, shown as thumbnails.
    residuals : mapping image name → ndarray (N,), optional
        Edge residuals (px) per shot, plotted per shot. Also read from a shot's
        ``residuals_px`` key.
    title : str
    paper_validation_deg : tuple of float
        Published validation errors to draw beside ours (e.g. the paper's ``(0.187, 0.229)``).
    overlay_caption : str
        What the overlays show.

    Returns
    -------
    Path
        The written file.
    """
    doc = dict(result_doc)
    T_cam = check_transform(doc["cam2vflange"], "result document field 'cam2vflange'")
    T_base = (check_transform(doc["tbase2vbase"], "result document field 'tbase2vbase'")
              if doc.get("tbase2vbase") is not None else None)
    cov = doc.get("cov") or {}
    std = doc.get("std") or {}
    shots = list(doc.get("shots") or [])
    validation = list(doc.get("validation") or [])
    residuals = dict(residuals or {})
    for s in shots:
        if s.get("residuals_px") is not None and s.get("image") not in residuals:
            residuals[s["image"]] = np.asarray(s["residuals_px"], dtype=np.float64)

    session_name = doc.get("session")
    if session is not None:
        session_name = (str(session) if isinstance(session, (str, os.PathLike))
                        else getattr(session, "path", None) or getattr(session, "source", None)
                        or session_name)
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    method = doc.get("method", "?")
    meta = [f"method <b>{_esc(method)}</b>", f"{len(shots)} shots "
            f"({sum(1 for s in shots if s.get('role', 'calibrate') == 'calibrate')} calibrate, "
            f"{sum(1 for s in shots if s.get('role') == 'validate')} validate)",
            f"flangecal {__version__}", now]
    if session_name:
        meta.insert(0, f"session <code>{_esc(session_name)}</code>")

    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
             f"<meta name='viewport' content='width=device-width, initial-scale=1'>"
             f"<title>{_esc(title)}</title><style>{_CSS}</style></head><body>",
             f"<header><h1>{_esc(title)}</h1><div class='meta'>{' · '.join(meta)}</div></header>",
             "<main>"]

    warnings = [str(w) for w in (doc.get("warnings") or [])] + _auto_warnings(doc)
    if warnings:
        parts.append("<div class='warn'><h2>⚠ Warnings</h2><ul>"
                     + "".join(f"<li>{_esc(w)}</li>" for w in warnings) + "</ul></div>")
    else:
        parts.append("<div class='okbox'>No warnings: every shot's edge fit is tight and the "
                     "validation shots agree.</div>")

    # ---- results ---------------------------------------------------------------------------
    parts.append("<section><h2>Result</h2><div class='cards'>")
    parts.append(_transform_card("cam2vflange", "camera (OpenCV optical frame) in the vision "
                                 "robot's flange frame — the hand-eye transform", T_cam,
                                 cov.get("cam2vflange"), std.get("cam2vflange")))
    if T_base is not None:
        parts.append(_transform_card("tbase2vbase", "target robot's base in the vision robot's "
                                     "base — the base link", T_base, cov.get("tbase2vbase"),
                                     std.get("tbase2vbase")))
    parts.append("</div>")
    if truth:
        parts.append(_truth_rows(doc, truth))
    parts.append(_fit_facts(doc))
    parts.append("</section>")

    # ---- validation ------------------------------------------------------------------------
    if validation:
        rows = "".join(
            f"<tr><td>{_esc(v.get('image'))}</td><td>{_f(v.get('normal_error_deg'), 4)}</td>"
            f"<td>{_f(v.get('rotation_error_deg'), 4)}</td>"
            f"<td>{_f(v.get('position_error_mm'), 3)}</td></tr>" for v in validation)
        fig, ax = plots.new_figure(1, 4.2, 2.2)
        plots.plot_validation(ax, validation, paper_validation_deg)
        parts.append(
            "<section><h2>Validation (paper §3.3)</h2><table><tr><th>shot</th>"
            "<th>normal error (°)</th><th>rotation error (°)</th><th>position error (mm)</th>"
            "</tr>" + rows + "</table><p class='note'>The target flange's pose predicted through "
            "the calibrated chain (camera → vision flange → vision base → target base) compared "
            "with the target robot's own reading. The normal error is the paper's metric; the "
            "rotation and position errors also check the spin about the normal and the "
            "translation, which the paper does not.</p>"
            f"<figure><img src='{plots.figure_data_uri(fig)}' alt='validation errors'></figure>"
            "</section>")

    # ---- shots -----------------------------------------------------------------------------
    if shots:
        rows = []
        single = any(s.get("rms_px_single") is not None for s in shots)
        weighted = any(s.get("weight") is not None for s in shots)
        for s in shots:
            role = s.get("role", "calibrate")
            dist, tilt = _shot_geometry(s)
            rms = s.get("rms_px")
            cls = "bad" if rms is not None and float(rms) > RMS_WARN_PX else ""
            extra = f"<td>{_f(s.get('rms_px_single'), 3)}</td>" if single else ""
            if weighted:
                extra += f"<td>{_f(s.get('weight'), 4)}</td>"
            rows.append(f"<tr><td>{_esc(s.get('image'))}</td><td class='l'><span class='pill "
                        f"{_esc(role)}'>{_esc(role)}</span></td><td class='{cls}'>"
                        f"{_f(rms, 3)}</td>{extra}<td>{dist}</td><td>{tilt}</td></tr>")
        fig, ax = plots.new_figure(1, 7.0, 2.5)
        plots.plot_shot_rms(ax, shots)
        parts.append("<section><h2>Shots</h2><table><tr><th>image</th><th class='l'>role</th>"
                     "<th>edge RMS (px)</th>"
                     + ("<th>single-image RMS (px)</th>" if single else "")
                     + ("<th>fusion weight</th>" if weighted else "")
                     + "<th>distance (mm)</th><th>tilt (°)</th></tr>"
                     + "".join(rows) + "</table>"
                     f"<figure><img src='{plots.figure_data_uri(fig)}' alt='RMS per shot'>"
                     "</figure><p class='note'>Edge RMS: the image distance between each "
                     "sub-pixel edge point and the model circles projected with the pose the "
                     "calibration predicts from the robots' readings (so it includes the "
                     "readings' noise)"
                     + ("; single-image RMS: the same for the pose fitted to that image alone"
                        if single else "")
                     + ("; fusion weight: the paper's Gaussian weight of the image position "
                        "(§2.2.4)" if weighted else "")
                     + ". Distance: camera to flange centre; tilt: flange normal against the "
                     "viewing ray.</p></section>")

    if residuals:
        names = list(residuals)
        ncols = 3
        nrows = int(math.ceil(len(names) / ncols))
        import matplotlib.pyplot as plt

        fig, axs = plt.subplots(nrows, ncols, figsize=(8.0, 1.6 * nrows + 0.3), squeeze=False,
                                layout="constrained", sharey=True)
        for k, name in enumerate(names):
            plots.plot_residuals(axs[k // ncols][k % ncols], residuals[name],
                                 str(name).rsplit("/", 1)[-1])
        for k in range(len(names), nrows * ncols):
            axs[k // ncols][k % ncols].set_visible(False)
        parts.append("<section><h2>Edge residuals per shot</h2><p class='note'>Signed distance "
                     "of every edge point (outer rim first, then the holes) to its model circle "
                     "under the calibrated chain; a smooth wave along a contour is a pose "
                     "offset, not noise.</p>"
                     f"<figure><img src='{plots.figure_data_uri(fig)}' alt='edge residuals'>"
                     "</figure></section>")

    if overlays:
        thumbs = "".join(
            f"<figure><img src='{plots.image_data_uri(img)}' alt='{_esc(name)}'>"
            f"<figcaption>{_esc(name)}</figcaption></figure>" for name, img in overlays.items())
        parts.append("<section><h2>Detections</h2><div class='thumbs'>" + thumbs
                     + f"</div><p class='note'>{_esc(overlay_caption)}</p>"
                     "</section>")

    # ---- uncertainty -----------------------------------------------------------------------
    covs = {k: np.asarray(cov[k], dtype=np.float64) for k in ("cam2vflange", "tbase2vbase")
            if cov.get(k) is not None and doc.get(k) is not None}
    how = doc.get("uncertainty")
    if isinstance(how, Mapping):
        how = how.get("method")
    how = how or ("Linearised covariance of the estimate (first-order propagation of the "
                  "measurement noise through the fit), reported as a 6×6 left-perturbation "
                  "covariance [rotation vector rad, translation mm].")
    if covs:
        parts.append("<section><h2>Uncertainty</h2>"
                     f"<p class='note'>How it was obtained: {_esc(how.rstrip('. '))}. "
                     "1σ values are the RMS "
                     "over the three axes. Ellipses: 1σ, 2σ, 3σ of the translation.</p>")
        for k, C in covs.items():
            T = np.asarray(doc[k], dtype=np.float64)
            off = None
            if truth and truth.get(k) is not None:
                off = T[:3, 3] - np.asarray(truth[k], dtype=np.float64)[:3, 3]
            fig, ax = plots.new_figure(3, 7.6, 2.6)
            plots.plot_translation_ellipses(ax, T, C, f"{k}: translation uncertainty",
                                            truth_offset_mm=off)
            parts.append(f"<figure><img src='{plots.figure_data_uri(fig)}' alt='{k} ellipses'>"
                         "</figure>")
        fig, ax = plots.new_figure(1, 4.2, 2.2)
        plots.plot_rotation_sigmas(ax, covs, {"cam2vflange": "#2b6cb0", "tbase2vbase": "#805ad5"})
        parts.append(f"<figure><img src='{plots.figure_data_uri(fig)}' alt='rotation sigmas'>"
                     "</figure></section>")

    parts.append("<section><h2>Conventions</h2><p class='note'>A transform <code>a2b</code> "
                 "maps point coordinates from frame <code>a</code> into frame <code>b</code> "
                 "(the pose of <code>a</code> in <code>b</code>); lengths in mm, angles in "
                 "degrees, quaternions (w, x, y, z) scalar first. The camera frame is OpenCV's "
                 "(x right, y down, z forward). Exports for ROS, ABB, KUKA and UR sit beside "
                 "this report (docs/exports.md).</p></section>")
    parts.append(f"</main><footer>flangecal {__version__} · Wei, Zhang &amp; Zhang, "
                 "<i>Rapid hand-eye calibration of dual robot system</i> (2011), and a "
                 "maximum-likelihood refinement</footer></body></html>\n")
    out = Path(path)
    atomic_write_text(out, "".join(parts))
    return out


__all__ = ["write_report"]
