"""Overlay drawing: the fitted flange, its axes, hole labels and the edge points on an image.

Convention
----------
``flange2cam`` maps flange-frame points (mm; face z = 0, z out of the face, x towards the pin)
into the OpenCV camera frame; projections go through :meth:`CameraModel.project` (distortion
included). Pixel (0, 0) is the centre of the top-left pixel. Colours are BGR: x axis red,
y green, z blue (the usual RGB ↔ xyz convention); accepted edge points green, rejected red,
left out beside a clipped (saturated) face magenta.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..camera import CameraModel
from ..flange import FlangeModel
from ..geometry.transforms import check_transform, transform_points

__all__ = ["draw_overlay", "to_bgr8"]

_SHIFT = 4                      # fixed-point bits for sub-pixel drawing
_SCALE = float(1 << _SHIFT)
RED, GREEN, BLUE = (40, 40, 255), (60, 220, 60), (255, 120, 40)
CLIPPED = (255, 60, 255)        # edge samples left out beside a clipped face: magenta
MODEL = (0, 215, 255)           # projected model contours: amber
DETECTED = (255, 255, 0)        # coarse detection ellipses: cyan
LABEL = (255, 255, 255)
AXIS_LENGTH_MM = 25.0


def to_bgr8(image) -> np.ndarray:
    """A BGR uint8 copy of a grey/BGR uint8, uint16 (scaled by its bit depth) or float image."""
    img = np.asarray(image)
    if img.dtype == np.uint16:
        top = float(img.max()) if img.size else 0.0
        bits = max(8, int(math.ceil(math.log2(top + 1.0)))) if top > 0 else 8
        img = np.clip(np.rint(img.astype(np.float64) * (255.0 / (2 ** bits - 1))), 0, 255)
    elif img.dtype != np.uint8:
        img = np.clip(np.rint(img.astype(np.float64)), 0, 255)
    img = img.astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.ndim == 3 and img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR)
    if img.ndim == 3 and img.shape[2] == 4:
        return np.ascontiguousarray(img[:, :, :3])
    if img.ndim == 3 and img.shape[2] == 3:
        return img.copy()
    raise ValueError(f"image has shape {img.shape}, expected (H, W), (H, W, 3) or (H, W, 4).")


def _fixed(pts: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(pts, dtype=np.float64) * _SCALE).astype(np.int32)


def _polyline(canvas, pts, color, thickness, closed=True) -> None:
    pts = np.asarray(pts, dtype=np.float64)
    ok = np.all(np.isfinite(pts), axis=1)
    if ok.sum() < 2:
        return
    cv2.polylines(canvas, [_fixed(pts[ok])], closed, color, thickness, cv2.LINE_AA, _SHIFT)


def _dots(canvas, pts, color, radius_px: float) -> None:
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    r = max(1, int(round(radius_px * _SCALE)))
    for p in _fixed(pts):
        cv2.circle(canvas, (int(p[0]), int(p[1])), r, color, -1, cv2.LINE_AA, _SHIFT)


def _split_edges(edges, rejected):
    """(accepted (N, 2), rejected (M, 2)) from arrays, lists, dicts or observation objects."""
    acc, rej = [], []

    def add(item):
        if item is None:
            return
        if hasattr(item, "contours"):            # FlangeObservation-like
            for c in item.contours:
                add(c)
        elif hasattr(item, "points_px"):         # ContourEdges-like
            pts = np.asarray(item.points_px, dtype=np.float64).reshape(-1, 2)
            inl = getattr(item, "inliers", None)
            inl = np.ones(len(pts), bool) if inl is None else np.asarray(inl, bool)
            acc.append(pts[inl])
            rej.append(pts[~inl])
        elif isinstance(item, dict):
            for v in item.values():
                add(v)
        elif isinstance(item, (list, tuple)) and item and not np.isscalar(item[0]) \
                and np.asarray(item[0]).ndim == 2:
            for v in item:
                add(v)
        else:
            acc.append(np.asarray(item, dtype=np.float64).reshape(-1, 2))

    add(edges)
    if rejected is not None:
        n_acc = len(acc)
        add(rejected)
        rej.extend(acc[n_acc:])
        del acc[n_acc:]
    cat = lambda lst: np.vstack(lst) if lst else np.empty((0, 2))  # noqa: E731
    return cat(acc), cat(rej)


def draw_overlay(image, camera: CameraModel, flange: FlangeModel, flange2cam=None,
                 detection=None, edges=None, rejected=None) -> np.ndarray:
    """A BGR uint8 copy of ``image`` with the fitted flange drawn on it.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3)
        Grey or BGR; uint8, uint16 or float (0–255).
    camera : CameraModel
        Projection (with distortion) of the model contours and axes.
    flange : FlangeModel
        Contours and hole names.
    flange2cam : ndarray, shape (4, 4), optional
        Fitted pose; draws the projected rim and holes (amber), hole labels (``pin``,
        ``bolt1``…) and the flange axes, 25 mm long (x red towards the pin, y green, z blue out
        of the face). None draws only what the other arguments give.
    detection : Detection, optional
        Coarse ellipses (cyan) with their labels; missing holes are listed in the corner.
    edges : ndarray (N, 2), list/dict of them, ContourEdges or FlangeObservation, optional
        Edge points, drawn as green dots; for ContourEdges/FlangeObservation the points outside
        ``inliers`` are drawn red, and the samples left out beside a clipped face
        (``ContourEdges.clipped_px``) magenta.
    rejected : same kinds as ``edges``, optional
        Edge points rejected by a fit, drawn as red dots.

    Returns
    -------
    overlay : ndarray, shape (H, W, 3), uint8

    Convention
    ----------
    Pixel (0, 0) is the centre of the top-left pixel; colours are BGR.
    """
    canvas = to_bgr8(image)
    h, w = canvas.shape[:2]
    thick = max(1, int(round(min(h, w) / 900)))
    font_scale = max(0.4, min(h, w) / 2000.0)
    dot_r = 0.9 if min(h, w) < 1500 else 1.3

    if detection is not None:
        from .detect import ellipse_points  # local import: detect imports edges, not overlay
        _polyline(canvas, ellipse_points(detection.outer, 360), DETECTED, 1)
        for name, ell in detection.holes.items():
            _polyline(canvas, ellipse_points(ell, 120), DETECTED, 1)
        if detection.missing:
            cv2.putText(canvas, "missing: " + ", ".join(detection.missing), (8, h - 10),
                        cv2.FONT_HERSHEY_SIMPLEX, font_scale, RED, thick, cv2.LINE_AA)

    if flange2cam is not None:
        T = check_transform(flange2cam, "flange2cam")
        ang = np.linspace(0, 2 * math.pi, 361)
        for name, center, radius in flange.circles():
            P = np.column_stack([center[0] + radius * np.cos(ang), center[1] + radius * np.sin(ang),
                                 np.zeros_like(ang)])
            _polyline(canvas, camera.project(transform_points(T, P)), MODEL, thick, closed=False)
        # hole labels just outside the rim, in line with their hole as seen from the centre:
        # unambiguous, and clear of the axes and the edge points on the face
        c_px = camera.project(transform_points(T, np.zeros((1, 3))))[0]
        for hole in flange.holes:
            ctr = np.array([hole.x, hole.y])
            rho = np.linalg.norm(ctr)
            radial = ctr / rho if rho > 1e-9 else np.array([0.0, 1.0])
            anchor = radial * (flange.outer_radius * 1.22)
            p = camera.project(transform_points(T, np.array([[anchor[0], anchor[1], 0.0]])))[0]
            if not np.all(np.isfinite(p)):
                continue
            (tw, th), _ = cv2.getTextSize(hole.name, cv2.FONT_HERSHEY_SIMPLEX, font_scale, thick)
            org = (int(round(p[0] - tw / 2)), int(round(p[1] + th / 2)))
            cv2.putText(canvas, hole.name, org, cv2.FONT_HERSHEY_SIMPLEX, font_scale, (0, 0, 0),
                        thick + 2, cv2.LINE_AA)
            cv2.putText(canvas, hole.name, org, cv2.FONT_HERSHEY_SIMPLEX, font_scale, LABEL,
                        thick, cv2.LINE_AA)
        # axes: z first so x and y stay on top
        L = AXIS_LENGTH_MM
        tips = camera.project(transform_points(T, np.array([[L, 0, 0], [0, L, 0], [0, 0, L]])))
        for k, color in ((2, BLUE), (1, GREEN), (0, RED)):
            if np.all(np.isfinite(tips[k])) and np.all(np.isfinite(c_px)):
                a, b = _fixed(c_px[None])[0], _fixed(tips[k][None])[0]
                cv2.arrowedLine(canvas, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), color,
                                thick + 1, cv2.LINE_AA, _SHIFT, 0.12)

    acc, rej = _split_edges(edges, rejected)
    _dots(canvas, acc, GREEN, dot_r)
    _dots(canvas, rej, RED, dot_r)
    clipped = [c.clipped_px for c in getattr(edges, "contours", ())
               if getattr(c, "clipped_px", None) is not None]
    if clipped:
        _dots(canvas, np.vstack(clipped), CLIPPED, dot_r)
    return canvas
