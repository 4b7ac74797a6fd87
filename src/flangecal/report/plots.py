"""Figures of the calibration report (matplotlib, headless); each plot function takes ``ax`` first.

Convention
----------
Lengths in mm, angles in degrees; pose covariances are 6×6 left-perturbation covariances
``[rotation vector (rad), translation (mm)]`` as in conventions.md.
"""

from __future__ import annotations

import base64
import io

import matplotlib

matplotlib.use("Agg")  # headless: reports are written on machines without a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..geometry.transforms import translation_cov_from_pose_cov  # noqa: E402

ROLE_COLORS = {"calibrate": "#2b6cb0", "validate": "#d97706"}
AXES = "xyz"

plt.rcParams.update({
    "font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "axes.spines.top": False,
    "axes.spines.right": False, "axes.grid": True, "grid.alpha": 0.3, "figure.dpi": 110,
    "font.family": "DejaVu Sans",
})


def figure_data_uri(fig, fmt: str = "png") -> str:
    """Render ``fig`` to a ``data:`` URI (base64 PNG or SVG) and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, bbox_inches="tight", dpi=130 if fmt == "png" else None)
    plt.close(fig)
    mime = "image/svg+xml" if fmt == "svg" else "image/png"
    return f"data:{mime};base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def image_data_uri(image: np.ndarray, max_width: int = 480) -> str:
    """A (grey or BGR) uint8 image as a base64 JPEG ``data:`` URI, downscaled to ``max_width``."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    if w > max_width:
        img = cv2.resize(img, (max_width, int(round(h * max_width / w))),
                         interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 88])
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 images
        raise RuntimeError("JPEG encoding of an overlay failed")
    return "data:image/jpeg;base64," + base64.b64encode(data.tobytes()).decode("ascii")


def ellipse_points(cov2, n_sigma: float = 1.0, n: int = 120) -> np.ndarray:
    """Points (n, 2) of the ``n_sigma`` ellipse of a 2×2 covariance, centred on 0."""
    vals, vecs = np.linalg.eigh(np.asarray(cov2, dtype=np.float64))
    vals = np.clip(vals, 0.0, None)
    t = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    return n_sigma * circle * np.sqrt(vals) @ vecs.T


def plot_translation_ellipses(ax, a2b, cov6, title: str, color: str = "#2b6cb0",
                              truth_offset_mm=None) -> None:
    """1σ/2σ/3σ ellipses of the translation in the xy, xz and yz planes (µm, one axes each).

    ``ax`` is a sequence of three axes. ``truth_offset_mm`` (3,), if given, is the error
    ``estimate − truth``, drawn as a cross.
    """
    cov_t = translation_cov_from_pose_cov(a2b, cov6) * 1e6  # mm² → µm²
    for k, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
        a = ax[k]
        sub = cov_t[np.ix_([i, j], [i, j])]
        for s, alpha in ((1, 0.9), (2, 0.5), (3, 0.25)):
            pts = ellipse_points(sub, s)
            a.plot(pts[:, 0], pts[:, 1], color=color, alpha=alpha, lw=1.4,
                   label=f"{s}σ" if k == 0 else None)
        a.plot(0, 0, "+", color=color, ms=8)
        if truth_offset_mm is not None:
            e = np.asarray(truth_offset_mm) * 1000.0
            a.plot(e[i], e[j], "x", color="#c53030", ms=8, mew=2,
                   label="estimate − truth" if k == 0 else None)
        a.set_xlabel(f"δ{AXES[i]} (µm)")
        a.set_ylabel(f"δ{AXES[j]} (µm)")
        a.set_aspect("equal", adjustable="datalim")
    ax[0].set_title(title, loc="left")
    handles, labels = ax[0].get_legend_handles_labels()
    # outside the axes, so it never hides an ellipse
    ax[-1].legend(handles, labels, loc="center left", bbox_to_anchor=(1.04, 0.5), fontsize=7,
                  frameon=False)


def plot_rotation_sigmas(ax, cov6_by_name: dict, colors: dict | None = None) -> None:
    """Per-axis 1σ of the rotation of each transform, in millidegrees."""
    names = list(cov6_by_name)
    width = 0.8 / max(len(names), 1)
    for k, name in enumerate(names):
        sig = np.degrees(np.sqrt(np.clip(np.diag(np.asarray(cov6_by_name[name])[:3, :3]), 0, None)))
        x = np.arange(3) + (k - (len(names) - 1) / 2) * width
        ax.bar(x, sig * 1000.0, width * 0.95, label=name,
               color=(colors or {}).get(name, None))
    ax.set_xticks(range(3), [f"about {a}" for a in AXES])
    ax.set_ylabel("1σ rotation (mdeg)")
    ax.set_title("Rotation uncertainty per axis", loc="left")
    ax.legend(frameon=False, fontsize=8)


def plot_shot_rms(ax, shots: list[dict]) -> None:
    """Bar chart of each shot's edge-reprojection RMS (px), coloured by role."""
    labels = [str(s.get("image", f"#{i}")).rsplit("/", 1)[-1].rsplit(".", 1)[0]
              for i, s in enumerate(shots)]
    rms = [float(s["rms_px"]) if s.get("rms_px") is not None else np.nan for s in shots]
    colors = [ROLE_COLORS.get(s.get("role", "calibrate"), "#718096") for s in shots]
    ax.bar(range(len(shots)), rms, color=colors)
    ax.set_xticks(range(len(shots)), labels, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("edge RMS (px)")
    ax.set_title("Reprojection RMS of every shot", loc="left")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in ROLE_COLORS.values()]
    ax.legend(handles, list(ROLE_COLORS), frameon=False, fontsize=8)


def plot_residuals(ax, residuals_px, title: str) -> None:
    """Edge residuals of one shot (px) along the contour index, with ±RMS lines."""
    r = np.asarray(residuals_px, dtype=np.float64).reshape(-1)
    ax.plot(r, ".", ms=1.5, color="#2b6cb0", alpha=0.6)
    rms = float(np.sqrt(np.mean(r ** 2))) if r.size else 0.0
    ax.axhline(rms, color="#c53030", lw=0.8)
    ax.axhline(-rms, color="#c53030", lw=0.8)
    ax.set_title(f"{title}  (RMS {rms:.3f} px)", loc="left", fontsize=8)
    ax.set_xlabel("edge point")
    ax.set_ylabel("px")


def plot_validation(ax, validation: list[dict], paper_deg: tuple[float, ...] = ()) -> None:
    """Validation normal errors (deg) per shot; the paper's published values as markers."""
    labels = [str(v.get("image", f"#{i}")).rsplit("/", 1)[-1].rsplit(".", 1)[0]
              for i, v in enumerate(validation)]
    errs = [float(v.get("normal_error_deg", np.nan) or np.nan) for v in validation]
    x = np.arange(len(validation))
    bars = ax.bar(x, errs, 0.4, color=ROLE_COLORS["validate"], label="flangecal")
    ax.bar_label(bars, [f"{e:.3f}°" for e in errs], fontsize=7, padding=2)
    for k, p in enumerate(paper_deg[:len(validation)]):
        ax.plot(k, p, "_", ms=18, mew=2, color="#4a5568", label="paper (fused)" if k == 0 else None)
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_xlim(-0.7, max(len(validation), 2) - 0.3)
    ax.set_ylabel("normal error (deg)")
    ax.set_title("Validation: flange normal error", loc="left")
    if paper_deg:
        ax.legend(frameon=False, fontsize=8)


def new_figure(ncols: int = 1, width: float = 7.0, height: float = 2.6):
    """A figure with ``ncols`` axes side by side (constrained layout)."""
    fig, ax = plt.subplots(1, ncols, figsize=(width, height), layout="constrained")
    return fig, ax
