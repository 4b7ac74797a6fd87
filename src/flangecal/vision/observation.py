"""Edge observations of the flange contours and their image residuals for a flange pose.

A :class:`FlangeObservation` holds, for one image, the sub-pixel edge points of every flange
contour found (outer rim and holes), already undistorted, with the local pixel/normalised
Jacobian of the lens model at each point.  :func:`edge_residuals` turns a candidate
``flange2cam`` into the signed pixel distance of every edge point to its projected model circle.
It is the one measurement model shared by the single-image pose refinement
(:mod:`flangecal.vision.refine`) and the joint multi-shot calibration.

Convention
----------
``flange2cam`` maps flange-frame points (mm; the face is the plane z = 0, see
:mod:`flangecal.flange`) into the OpenCV camera frame.  Pixel coordinates have the centre of the
top-left pixel at (0, 0); "normalised" coordinates are the undistorted pinhole ``(X/Z, Y/Z)``.
Residuals are in pixels and signed positive on the dark side of the edge (bright → dark:
outwards for the outer rim whose face is inside, towards the hole centre for a hole).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..camera import CameraModel

#: Newton steps for the foot point in :func:`signed_pixel_distance` (the Sampson distance alone
#: is off by O(d²/r): 0.1–0.4 px at 3 px from the image of a Ø6 hole).
_FOOT_ITERATIONS = 6


@dataclass(frozen=True)
class ContourEdges:
    """Edge points of one flange contour (outer rim or one hole) in one image.

    Parameters
    ----------
    name : str
        ``"outer"`` or the hole's name in the flange model.
    center_xy : ndarray, shape (2,)
        Model circle centre in the flange frame, mm.
    radius : float
        Model circle radius, mm.
    points_px : ndarray, shape (N, 2)
        Distorted pixel coordinates of the edge points.
    points_norm : ndarray, shape (N, 2)
        The same points undistorted to normalised coordinates (``camera.undistort``).
    jac_px_from_norm : ndarray, shape (N, 2, 2)
        ``d pixel / d normalised`` of the lens model at each point (``camera.distort_jacobian``).
    bright_inside : bool
        True for the outer rim (the bright face is inside the circle), False for holes.
    inliers : ndarray, shape (N,), bool
        Points kept by the fit.
    offset_weight : ndarray, shape (N,), optional
        Relative size of the edge offset at each point (default: all 1): the observed edge of
        point ``i`` is shifted by ``edge_offset_px · offset_weight[i]`` towards the dark side.
        Blur followed by a gamma curve shifts an edge by an amount that grows with its contrast,
        so the pipeline sets it from the intensities measured on both sides of each edge.
    plane_z_mm : float
        Flange-frame z of the circle's plane (default 0: the face).  The back rim of the side
        wall (z = −thickness), where it forms the flange's silhouette beside the face, is
        observed as a contour of its own.
    extra_offset_px : float
        A known further edge offset of this contour (px, default 0): its points are shifted by
        ``(edge_offset_px + extra_offset_px) · offset_weight[i]`` towards the dark side.  The
        single-image fit of lit bores measures the holes' own offset and stores it here, so
        that every later evaluation (the joint calibration, validation) uses it.
    clipped_left_out, clipped_kept : int
        Edge samples of this contour whose bright side was clipped (a saturated face): left
        out of ``points_px`` (their positions are biased by an unknown amount), or — when they
        were nearly all of the contour's samples — kept in it.
    clipped_px : ndarray, shape (clipped_left_out, 2), optional
        Distorted pixel positions of the left-out ones (for the overlay).
    tip : ndarray, shape (N,), bool, optional
        A hole's points at its edge-on tips, where a lit inner wall's shading moves the edge
        outward by an amount of its own (``flange_pose.LIT_TIPS_RATIO``); None: no such points.
    tip_offset_px : float
        The tips' known further edge offset (px, default 0), on top of ``extra_offset_px``: a
        tip point is shifted by ``(edge_offset_px + extra_offset_px + tip_offset_px) ·
        offset_weight[i]`` towards the dark side.  The single-image fit measures it and stores
        it here, so that every later evaluation uses it.

    Convention
    ----------
    Pixel origin at the centre of the top-left pixel; flange-frame lengths in mm.
    """

    name: str
    center_xy: np.ndarray
    radius: float
    points_px: np.ndarray
    points_norm: np.ndarray
    jac_px_from_norm: np.ndarray
    bright_inside: bool
    inliers: np.ndarray
    offset_weight: np.ndarray | None = None
    plane_z_mm: float = 0.0
    extra_offset_px: float = 0.0
    clipped_left_out: int = 0
    clipped_kept: int = 0
    clipped_px: np.ndarray | None = None
    tip: np.ndarray | None = None
    tip_offset_px: float = 0.0

    @property
    def n_points(self) -> int:
        return int(self.points_px.shape[0])

    @property
    def offset_weights(self) -> np.ndarray:
        """``offset_weight`` (N,), ones when not set."""
        if self.offset_weight is None:
            return np.ones(self.n_points)
        return np.asarray(self.offset_weight, dtype=np.float64)

    @property
    def tips(self) -> np.ndarray:
        """``tip`` (N,) bool, all False when not set."""
        if self.tip is None:
            return np.zeros(self.n_points, dtype=bool)
        return np.asarray(self.tip, dtype=bool)

    def with_inliers(self, inliers) -> "ContourEdges":
        """A copy with another inlier mask (N,) bool."""
        mask = np.asarray(inliers, dtype=bool).reshape(-1)
        if mask.shape[0] != self.n_points:
            raise ValueError(f"contour '{self.name}': inlier mask has {mask.shape[0]} entries, "
                             f"expected {self.n_points}.")
        return replace(self, inliers=mask.copy())


@dataclass(frozen=True)
class FlangeObservation:
    """Everything the pose fit (and the joint calibration) needs from one image.

    Parameters
    ----------
    image : str
        Image name (file name or label).
    contours : tuple of ContourEdges
        One entry per contour observed, the outer rim first when present.
    sigma_px : float
        Edge noise 1σ in pixels as estimated by the single-image fit (NaN before any fit).
    blur_sigma_px : float
        The image's edge blur before the edge filter (optics and pixel area; px, 1σ of a
        Gaussian), from the edge width measured at the rim's samples (the edge finder pools
        the width over all samples searched at one filter scale, holes' included; NaN when
        unknown).
    offset_shape_scale : float
        The edge shift, in units of that blur σ, which an ``offset_weight`` of 1 stands for:
        ``blur_sigma_px · offset_shape_scale`` is the edge offset (px) that the blur and the
        gamma model predict, independently of the contours' positions (NaN when unknown).
    """

    image: str
    contours: tuple[ContourEdges, ...]
    sigma_px: float
    blur_sigma_px: float = math.nan
    offset_shape_scale: float = math.nan

    @property
    def n_points(self) -> int:
        return int(sum(c.n_points for c in self.contours))

    @property
    def n_inliers(self) -> int:
        return int(sum(int(np.count_nonzero(c.inliers)) for c in self.contours))

    def contour(self, name: str) -> ContourEdges:
        """The contour called ``name``; KeyError if it was not observed."""
        for c in self.contours:
            if c.name == name:
                return c
        raise KeyError(name)

    def inlier_masks(self) -> list[np.ndarray]:
        return [c.inliers for c in self.contours]

    def with_inliers(self, masks, sigma_px: float | None = None) -> "FlangeObservation":
        """A copy with new per-contour inlier masks (list of (N_i,) bool) and optionally σ."""
        masks = list(masks)
        if len(masks) != len(self.contours):
            raise ValueError(f"{len(masks)} inlier masks for {len(self.contours)} contours.")
        contours = tuple(c.with_inliers(m) for c, m in zip(self.contours, masks))
        return replace(self, contours=contours,
                       sigma_px=self.sigma_px if sigma_px is None else float(sigma_px))


def make_contour_edges(camera: CameraModel, name: str, center_xy, radius: float, points_px,
                       bright_inside: bool, offset_weight=None, points_norm=None,
                       jac_px_from_norm=None, plane_z_mm: float = 0.0,
                       tip=None) -> ContourEdges:
    """Build a :class:`ContourEdges` from distorted edge pixels (undistorts, adds Jacobians).

    Rows of ``points_px`` that are not finite (``subpixel_edges`` marks missed edges with NaN) or
    that the lens model cannot undistort are dropped; all remaining points start as inliers.

    Parameters
    ----------
    camera : CameraModel
        Intrinsics and distortion of the image.
    name : str
        ``"outer"`` or a hole name.
    center_xy : array_like, shape (2,)
        Model circle centre in the flange frame, mm.
    radius : float
        Model circle radius, mm.
    points_px : array_like, shape (N, 2)
        Edge points, distorted pixels.
    bright_inside : bool
        True for the outer rim, False for holes.
    offset_weight : array_like, shape (N,), optional
        Relative edge-offset size per point (see :class:`ContourEdges`); rows dropped with the
        points.
    points_norm, jac_px_from_norm : array_like, shapes (N, 2) and (N, 2, 2), optional
        ``camera.undistort(points_px)`` and ``camera.distort_jacobian`` of it when the caller
        has already computed them (for many contours at once); rows dropped with the points.
    plane_z_mm : float
        Flange-frame z of the circle's plane (0: the face; see :class:`ContourEdges`).
    tip : array_like, shape (N,), bool, optional
        The points at a hole's edge-on tips (see :class:`ContourEdges`); rows dropped with the
        points.

    Returns
    -------
    ContourEdges
    """
    px = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    n = px.shape[0]
    weight = None if offset_weight is None else np.asarray(offset_weight, np.float64).reshape(-1)
    if weight is not None and weight.shape[0] != n:
        raise ValueError(f"contour '{name}': {weight.shape[0]} offset weights for {n} points.")
    norm = None if points_norm is None else np.asarray(points_norm, np.float64).reshape(-1, 2)
    jac = None if jac_px_from_norm is None else np.asarray(jac_px_from_norm,
                                                           np.float64).reshape(-1, 2, 2)
    if (norm is not None and norm.shape[0] != n) or (jac is not None and jac.shape[0] != n):
        raise ValueError(f"contour '{name}': points_norm / jac_px_from_norm rows differ from "
                         f"the {n} points.")
    keep = np.all(np.isfinite(px), axis=1)
    if weight is not None:
        keep &= np.isfinite(weight)
    if norm is None:
        norm = np.full((n, 2), np.nan)
        if keep.any():
            norm[keep] = camera.undistort(px[keep])
    keep &= np.all(np.isfinite(norm), axis=1)
    px, norm = px[keep], norm[keep]
    weight = None if weight is None else weight[keep]
    if tip is not None:
        tip = np.asarray(tip, dtype=bool).reshape(-1)
        if tip.shape[0] != n:
            raise ValueError(f"contour '{name}': {tip.shape[0]} tip flags for {n} points.")
        tip = tip[keep] if tip[keep].any() else None
    if jac is None:
        jac = camera.distort_jacobian(norm) if px.shape[0] else np.empty((0, 2, 2))
    else:
        jac = jac[keep]
    center = np.asarray(center_xy, dtype=np.float64).reshape(2)
    return ContourEdges(name=str(name), center_xy=center,
                        radius=float(radius), points_px=px, points_norm=norm,
                        jac_px_from_norm=jac, bright_inside=bool(bright_inside),
                        inliers=np.ones(px.shape[0], dtype=bool), offset_weight=weight,
                        plane_z_mm=float(plane_z_mm), tip=tip)


# --------------------------------------------------------------------------------------------
def plane_homography(flange2cam, z_mm: float = 0.0) -> np.ndarray:
    """``H`` (3, 3) mapping points ``(x, y, 1)`` (mm) of the flange-frame plane ``z = z_mm``
    to homogeneous normalised image points: ``[r1 r2 t + z_mm r3]`` of ``flange2cam``.

    Under a left perturbation ``[w, v]`` of ``flange2cam`` it moves as
    ``dH = [w]× H + v e₃ᵀ`` for every ``z_mm``."""
    T = np.asarray(flange2cam, dtype=np.float64)
    return np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3] + z_mm * T[:3, 2]])


def _plane_conic(center_xy, radius: float) -> np.ndarray:
    cx, cy = np.asarray(center_xy, dtype=np.float64).reshape(2)
    return np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy],
                     [-cx, -cy, cx * cx + cy * cy - radius * radius]])


def circle_conic_normalised(flange2cam, center_xy, radius: float,
                            z_mm: float = 0.0) -> np.ndarray:
    """Image conic ``C`` (3, 3) in normalised coordinates of the circle (centre, radius) in the
    flange-frame plane z = ``z_mm`` (0: the face), with the sign fixed so that ``xᵀ C x > 0``
    outside the circle.

    ``C = H⁻ᵀ Q H⁻¹`` with ``Q`` the plane conic ``|p − c|² − r²``; a homogeneous image point
    ``x = H p / s`` gives ``xᵀ C x = (pᵀ Q p) / s²``, so the sign of the plane conic survives.
    Scaled to unit Frobenius norm (a positive factor) for conditioning.
    """
    Hinv = np.linalg.inv(plane_homography(flange2cam, z_mm))
    C = Hinv.T @ _plane_conic(center_xy, radius) @ Hinv
    C = 0.5 * (C + C.T)
    return C / np.linalg.norm(C)


def _ellipse_distance(conics, owner, u, v, jac, n_iter, t_start=None, counts=None):
    """Vectorised core of the signed pixel distance for points of several ellipses.

    ``conics`` (K, 3, 3) symmetric, ``owner`` (N,) the conic index of each point, ``u, v`` (N,)
    normalised coordinates, ``jac`` = (j00, j01, j10, j11, a00, a01, a10, a11) per-point
    components of J = d pixel / d normalised and of J⁻¹.  ``t_start`` (N,), optional: a start
    for each point's root ``t`` below, e.g. from an evaluation at a nearby pose (any start
    converges to the same root; a good one in fewer steps).  ``counts`` (K,), optional: the
    number of consecutive points of each conic when ``owner`` runs through them in order (the
    per-point gather is then a repeat, twice as fast).

    Returns ``(signed distance (N,), foot point u (N,), foot point v (N,), t (N,) or None,
    coefficients (6, N))`` in normalised coordinates, the coefficients being the entries
    ``C₀₀, C₀₁, C₁₁, C₀₂, C₁₂, C₂₂`` of each point's conic.  Points of conics that are not real
    ellipses (a wild pose during an optimisation) get the Sampson distance and themselves as
    foot point.
    """
    j00, j01, j10, j11, a00, a01, a10, a11 = jac
    # per-conic quantities first (K values each), then one gather of all of them per point
    ca_k, cb_k, cc_k = conics[:, 0, 0], conics[:, 0, 1], conics[:, 1, 1]
    lu_k, lv_k, c22_k = conics[:, 0, 2], conics[:, 1, 2], conics[:, 2, 2]
    det_c = ca_k * cc_k - cb_k * cb_k
    with np.errstate(divide="ignore", invalid="ignore"):
        xc_k = -(cc_k * lu_k - cb_k * lv_k) / det_c
        yc_k = -(ca_k * lv_k - cb_k * lu_k) / det_c
        kc = c22_k + lu_k * xc_k + lv_k * yc_k
        # f > 0 outside and a bounded inside: C₂ positive definite and k < 0
        ellipse_k = (det_c > 0) & (ca_k > 0) & (kc < 0) & np.isfinite(xc_k) & np.isfinite(yc_k)
        rows = np.stack([ca_k, cb_k, cc_k, lu_k, lv_k, c22_k, np.where(ellipse_k, xc_k, 0.0),
                         np.where(ellipse_k, yc_k, 0.0), np.where(ellipse_k, -1.0 / kc, 1.0),
                         ellipse_k.astype(np.float64)])
    per_point = (np.take(rows, owner, axis=1) if counts is None
                 else np.repeat(rows, counts, axis=1))
    ca, cb, cc, lu, lv, c22, xc, yc, inv_k, ellipse = per_point
    coefficients = per_point[:6]
    # f and ½∇f from the conic directly (valid for any conic)
    gx = ca * u + cb * v + lu
    gy = cb * u + cc * v + lv
    f_val = u * (gx + lu) + v * (gy + lv) + c22
    hx = a00 * gx + a10 * gy  # ½ Aᵀ ∇f: half the gradient in pixels
    hy = a01 * gx + a11 * gy
    sampson = f_val / (2.0 * np.sqrt(hx * hx + hy * hy))
    if n_iter == 0 or not ellipse_k.any():
        return sampson, u, v, None, coefficients
    du = u - xc
    dv = v - yc
    # pixel-scaled coordinates w = J Δ; the ellipse is wᵀ S w = 1, S = Aᵀ C₂ A / (−k)
    w0 = j00 * du + j01 * dv
    w1 = j10 * du + j11 * dv
    t00 = ca * a00 + cb * a10
    t01 = ca * a01 + cb * a11
    t10 = cb * a00 + cc * a10
    t11 = cb * a01 + cc * a11
    s00 = (a00 * t00 + a10 * t10) * inv_k
    s01 = (a00 * t01 + a10 * t11) * inv_k
    s11 = (a01 * t01 + a11 * t11) * inv_k
    half_tr = 0.5 * (s00 + s11)
    half_diff = 0.5 * (s00 - s11)
    rad = np.sqrt(half_diff * half_diff + s01 * s01)
    s_small, s_large = half_tr - rad, half_tr + rad
    # Squared components along the minor (large eigenvalue) and major axes without trig:
    # z1² = wᵀ(S − s_small I)w / (2 rad); its cancellation error is harmless when the ellipse is
    # nearly a circle because the split then hardly changes F.
    ww = w0 * w0 + w1 * w1
    wsw = s00 * w0 * w0 + 2 * s01 * w0 * w1 + s11 * w1 * w1
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        z1sq = np.where(rad > 0, (wsw - s_small * ww) / (2 * rad), 0.0)
        z1sq = np.clip(z1sq, 0.0, ww)
        z0sq = ww - z1sq
        z0 = np.sqrt(z0sq)
        z1 = np.sqrt(z1sq)
        a2, b2 = 1.0 / s_small, 1.0 / s_large
        az0sq, bz1sq = a2 * z0sq, b2 * z1sq
        # Eberly: foot y_i = a_i² z_i / (t + a_i²), t the root of the convex decreasing
        # F(t) = Σ (a_i z_i / (t + a_i²))² − 1 on (−b², ∞).  Start at the first-order root
        # t ≈ d / |S z| (d the Sampson distance), or at ``t_start``, kept above a lower bound of
        # the root (F ≥ 0 there); Newton from the right of the root lands on its left, then
        # climbs monotonically.
        lower = np.maximum(-b2 + np.sqrt(b2) * z1, -a2 + np.sqrt(a2) * z0)
        t = sampson / np.sqrt(s_small * s_small * z0sq + s_large * s_large * z1sq)
        t = np.where(np.isfinite(t) & (t > lower), t, lower)
        if t_start is not None:
            # per point, the given start where it lies left of the root or just right of it
            # (F ≥ −1e-3: Newton climbs monotonically from the left; from far right a step may
            # land near the pole −b² and crawl) and nearer to it than the first-order start
            t_warm = np.where(np.isfinite(t_start) & (t_start > lower), t_start, lower)
            f_first = az0sq / (t + a2) ** 2 + bz1sq / (t + b2) ** 2 - 1.0
            f_warm = az0sq / (t_warm + a2) ** 2 + bz1sq / (t_warm + b2) ** 2 - 1.0
            t = np.where((f_warm >= -1e-3) & (np.abs(f_warm) < np.abs(f_first)), t_warm, t)
        for _ in range(n_iter):
            ia = 1.0 / (t + a2)
            ib = 1.0 / (t + b2)
            qa = az0sq * ia * ia
            qb = bz1sq * ib * ib
            F = qa + qb - 1.0
            # Newton step with F' = −2 (qa / (t + a²) + qb / (t + b²))
            t_new = t + 0.5 * F / (qa * ia + qb * ib)
            t = np.where(np.isfinite(t_new), np.maximum(t_new, lower), t)
            if not np.abs(F).max() > 1e-12:
                break  # converged everywhere (F is dimensionless)
        r0 = z0 * t / (t + a2)
        r1 = z1 * t / (t + b2)
        dist = np.copysign(np.sqrt(r0 * r0 + r1 * r1), f_val)
        # Foot point: w = (I + t S) y, so y = (I + t S)⁻¹ w; back to normalised x_c + J⁻¹ y.
        m00, m01, m11 = 1 + t * s00, t * s01, 1 + t * s11
        inv_det = 1.0 / (m00 * m11 - m01 * m01)
        y0 = (m11 * w0 - m01 * w1) * inv_det
        y1 = (m00 * w1 - m01 * w0) * inv_det
        foot_u = xc + a00 * y0 + a01 * y1
        foot_v = yc + a10 * y0 + a11 * y1
    good = (ellipse > 0) & np.isfinite(dist) & np.isfinite(foot_u) & np.isfinite(foot_v)
    return (np.where(good, dist, sampson), np.where(good, foot_u, u), np.where(good, foot_v, v),
            t, coefficients)


def signed_pixel_distance(C, points_norm, jac_px_from_norm,
                          iterations: int | None = None) -> np.ndarray:
    """Signed pixel distance (N,) of points to an ellipse given as a conic in normalised coords.

    The distance is measured in the local pixel metric of the lens at each point: with
    ``w = J (x − x_c)`` (``x_c`` the conic's centre) the ellipse becomes, per point, an ellipse in
    pixel-scaled coordinates, and the nearest point on it is found as in Eberly's "distance from
    a point to an ellipse": in the ellipse's axis frame the foot is ``y_i = a_i² z_i / (t + a_i²)``
    with ``t`` the root of the convex, decreasing ``F(t) = Σ (a_i z_i / (t + a_i²))² − 1``, solved
    by safeguarded Newton steps started at the Sampson solution.  What is left is the lens's
    second-order variation over the distance itself (< 1e-3 px within ±3 px for usual lenses).

    Parameters
    ----------
    C : ndarray, shape (3, 3)
        Symmetric conic of a real ellipse in normalised coordinates (either overall sign); the
        distance is positive where ``xᵀ C x > 0``.
    points_norm : ndarray, shape (N, 2)
        Undistorted normalised points.
    jac_px_from_norm : ndarray, shape (N, 2, 2)
        d pixel / d normalised at each point.
    iterations : int, optional
        Newton steps (default ``_FOOT_ITERATIONS``); 0 returns the Sampson distance.

    Returns
    -------
    ndarray, shape (N,)
        Signed distance in pixels.
    """
    x = np.asarray(points_norm, dtype=np.float64).reshape(-1, 2)
    J = np.asarray(jac_px_from_norm, dtype=np.float64).reshape(-1, 2, 2)
    if x.shape[0] == 0:
        return np.empty(0)
    C = np.asarray(C, dtype=np.float64)
    flip = -1.0 if C[0, 0] + C[1, 1] < 0 else 1.0
    n_iter = _FOOT_ITERATIONS if iterations is None else max(0, int(iterations))
    jac = _jacobian_components(J)
    dist = _ellipse_distance((flip * C)[None], np.zeros(x.shape[0], dtype=np.intp),
                             np.ascontiguousarray(x[:, 0]), np.ascontiguousarray(x[:, 1]),
                             jac, n_iter)[0]
    return flip * dist


def _jacobian_components(J):
    j00, j01 = np.ascontiguousarray(J[:, 0, 0]), np.ascontiguousarray(J[:, 0, 1])
    j10, j11 = np.ascontiguousarray(J[:, 1, 0]), np.ascontiguousarray(J[:, 1, 1])
    det = j00 * j11 - j01 * j10
    return (j00, j01, j10, j11, j11 / det, -j01 / det, -j10 / det, j00 / det)


class PreparedEdges:
    """The edge points of an observation packed for fast repeated residual evaluation.

    Build once per inlier set, then call :meth:`residuals` / :meth:`residuals_and_jacobian` for
    many candidate poses (a pose fit, or the joint multi-shot calibration).

    Parameters
    ----------
    observation : FlangeObservation
    inliers_only : bool
        Pack only each contour's inliers (True) or all points.

    Convention
    ----------
    Residuals in px, positive on the dark side, as :func:`edge_residuals`; Jacobian columns are
    the left perturbation ``[rotvec (rad), translation (mm)]`` of ``flange2cam``
    (``exp_pose(δ) @ flange2cam``), in the camera frame.
    """

    def __init__(self, observation: FlangeObservation, inliers_only: bool = True):
        u, v, jacs, owner, counts, weights, fixed, tips = [], [], [], [], [], [], [], []
        for i, ce in enumerate(observation.contours):
            sel = ce.inliers if inliers_only else np.ones(ce.n_points, dtype=bool)
            weights.append(ce.offset_weights[sel])
            tips.append(ce.tips[sel])
            fixed.append((float(ce.extra_offset_px) + float(ce.tip_offset_px) * tips[-1])
                         * weights[-1])
            u.append(ce.points_norm[sel, 0])
            v.append(ce.points_norm[sel, 1])
            jacs.append(ce.jac_px_from_norm[sel])
            owner.append(np.full(int(np.count_nonzero(sel)), i, dtype=np.intp))
            counts.append(int(np.count_nonzero(sel)))
        self.counts = tuple(counts)
        self._counts = np.array(counts, dtype=np.intp)  # owner runs through the contours
        k = len(observation.contours)
        self.owner = np.concatenate(owner) if k else np.empty(0, dtype=np.intp)
        self.u = np.concatenate(u) if k else np.empty(0)
        self.v = np.concatenate(v) if k else np.empty(0)
        J = np.concatenate(jacs) if k else np.empty((0, 2, 2))
        self.jac = _jacobian_components(J)
        #: per-point edge-offset weights (N,): the derivative of a residual w.r.t. the offset
        #: is ``−offset_weight``
        self.offset_weight = np.concatenate(weights) if k else np.empty(0)
        #: per-point flag (N,) of the holes' tip points (ContourEdges.tip)
        self.tip = np.concatenate(tips) if k else np.empty(0, dtype=bool)
        #: per-point known shift (N,) px of the contours' ``extra_offset_px``; None when all 0
        self.fixed_shift = np.concatenate(fixed) if k else np.empty(0)
        if not np.any(self.fixed_shift):
            self.fixed_shift = None
        self.side = np.array([1.0 if ce.bright_inside else -1.0 for ce in observation.contours])
        self.plane_conics = np.array([_plane_conic(ce.center_xy, ce.radius)
                                      for ce in observation.contours]).reshape(k, 3, 3)
        #: flange-frame z of each contour's plane (K,); all 0 unless a side-wall back rim
        #: is observed, which then needs one plane homography per contour
        self.plane_z = np.array([ce.plane_z_mm for ce in observation.contours], dtype=np.float64)
        self._multi_plane = bool(np.any(self.plane_z != 0.0))
        self.n = int(self.u.size)
        self._side = self.side[self.owner]
        #: each point's root of the foot-point equation at the last evaluated pose: the start
        #: of the next evaluation (a fit's poses are close, so the Newton steps converge in one
        #: or two steps instead of four to six; the root itself does not depend on the start)
        self._t_last = None

    def _conics(self, flange2cam):
        """``(H⁻¹, normalised image conics (K, 3, 3))`` of the contours for ``flange2cam``,
        each scaled to unit Frobenius norm (a positive factor: the sign convention survives).
        ``H⁻¹`` is (3, 3), or (K, 3, 3) for one plane homography per contour (the rest of the
        evaluation takes either)."""
        if self._multi_plane:
            # one homography per contour plane: [r1 r2 t + z r3]
            T = np.asarray(flange2cam, dtype=np.float64)
            H = np.repeat(plane_homography(T)[None], len(self.plane_z), axis=0)
            H[:, :, 2] += self.plane_z[:, None] * T[:3, 2][None, :]
            Hinv = np.linalg.inv(H)
        else:
            Hinv = np.linalg.inv(plane_homography(flange2cam))
        C = np.swapaxes(Hinv, -1, -2) @ self.plane_conics @ Hinv
        C = 0.5 * (C + np.transpose(C, (0, 2, 1)))
        return Hinv, C / np.sqrt(np.sum(C * C, axis=(1, 2)))[:, None, None]

    def _distance(self, flange2cam, iterations):
        Hinv, C = self._conics(flange2cam)
        n_iter = _FOOT_ITERATIONS if iterations is None else max(0, int(iterations))
        warm = self._t_last if n_iter == _FOOT_ITERATIONS else None
        dist, foot_u, foot_v, t, coef = _ellipse_distance(C, self.owner, self.u, self.v,
                                                          self.jac, n_iter, warm,
                                                          counts=self._counts)
        if n_iter == _FOOT_ITERATIONS and t is not None:
            self._t_last = t
        return Hinv, dist, foot_u, foot_v, coef

    def residuals(self, flange2cam, edge_offset_px: float = 0.0,
                  iterations: int | None = None) -> np.ndarray:
        """Residuals (N,) px of the packed points for ``flange2cam``."""
        if self.n == 0:
            return np.empty(0)
        dist = self._distance(flange2cam, iterations)[1]
        res = self._side * dist - edge_offset_px * self.offset_weight
        return res if self.fixed_shift is None else res - self.fixed_shift

    def residuals_and_jacobian(self, flange2cam, edge_offset_px: float = 0.0,
                               iterations: int | None = None):
        """Residuals (N,) px and their Jacobian (N, 6) w.r.t. the left pose perturbation.

        The Jacobian is that of the geometric distance in the local pixel metric:
        ``∂f/∂δ / |∇f|_px`` evaluated at each point's foot on the conic (exact for the model
        of :meth:`residuals`).  The derivative w.r.t. ``edge_offset_px`` is ``−offset_weight``.
        """
        if self.n == 0:
            return np.empty(0), np.empty((0, 6))
        T = np.asarray(flange2cam, dtype=np.float64)
        Hinv, dist, foot_u, foot_v, coef = self._distance(T, iterations)
        res = self._side * dist - edge_offset_px * self.offset_weight
        if self.fixed_shift is not None:
            res -= self.fixed_shift
        # f = pᵀ Q p with p = H⁻¹ x̃; for dH = [w]× H + v e₃ᵀ: ∂f/∂w = 2 (q × x̃), ∂f/∂v = −2 p₃ q,
        # q = H⁻ᵀ Q p = C x̃ (so ∇f = 2 q[:2]); all at the foot point, conic scaled as above.
        ca, cb, cc, lu, lv, c22 = coef
        q0 = ca * foot_u + cb * foot_v + lu
        q1 = cb * foot_u + cc * foot_v + lv
        q2 = lu * foot_u + lv * foot_v + c22
        h2 = Hinv[..., 2, :]  # third row of H⁻¹: p₃ = h₂ · x̃ (per contour when (K, 3))
        if h2.ndim == 2:
            h2 = np.take(h2.T, self.owner, axis=1)
        p2 = h2[0] * foot_u + h2[1] * foot_v + h2[2]
        _, _, _, _, a00, a01, a10, a11 = self.jac
        hx = a00 * q0 + a10 * q1  # ½ |∇f|_px components
        hy = a01 * q0 + a11 * q1
        scale = self._side / np.sqrt(hx * hx + hy * hy)
        # columns ∂f/∂δ / |∇f|_px, the common factor 2 cancelled; q × x̃ written out
        jac = np.empty((6, self.n))
        np.multiply(q1 - q2 * foot_v, scale, out=jac[0])
        np.multiply(q2 * foot_u - q0, scale, out=jac[1])
        np.multiply(q0 * foot_v - q1 * foot_u, scale, out=jac[2])
        p2 = -p2 * scale
        np.multiply(p2, q0, out=jac[3])
        np.multiply(p2, q1, out=jac[4])
        np.multiply(p2, q2, out=jac[5])
        return res, jac.T


def edge_residuals(flange2cam, observation: FlangeObservation, edge_offset_px: float = 0.0,
                   inliers_only: bool = True) -> np.ndarray:
    """Signed image distance (px) of every edge point to its projected model circle.

    For each contour, the distance of its edge points to the image conic of the model circle
    (normalised coordinates) is measured in pixels through ``jac_px_from_norm``: the Sampson
    (first-order) distance, refined to the geometric foot-point distance in the local pixel
    metric (:func:`signed_pixel_distance`).  It is signed positive on the dark side of the edge,
    minus ``edge_offset_px`` (times each point's ``offset_weight``, 1 by default): a common edge
    shift towards the dark side caused by blur and gamma (a bright face looks larger), which
    moves the outer rim out and shrinks the holes, so it is separable from the flange distance.
    For many evaluations on the same points, build a :class:`PreparedEdges` once.

    Parameters
    ----------
    flange2cam : ndarray, shape (4, 4)
        Candidate pose of the flange in the camera frame (mm).
    observation : FlangeObservation
        Edge points of the contours.
    edge_offset_px : float
        Common edge shift δ (px) towards the dark side.
    inliers_only : bool
        Only the inlier points of each contour (True) or all points (False).

    Returns
    -------
    ndarray, shape (M,)
        Residuals concatenated contour by contour in ``observation.contours`` order, each
        contour's points in their stored order (inliers only when ``inliers_only``).

    Convention
    ----------
    ``flange2cam`` maps flange-frame points (mm) to the OpenCV camera frame; residuals in px.
    """
    return PreparedEdges(observation, inliers_only).residuals(flange2cam, edge_offset_px)
