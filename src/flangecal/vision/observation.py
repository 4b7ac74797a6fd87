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

from dataclasses import dataclass, replace

import numpy as np

from ..camera import CameraModel

#: Number of foot-point iterations in :func:`edge_residuals`; the first is the Sampson distance,
#: the second brings the error from O(d²/r) down to O(d³/r²) (≪ 1e-3 px within ±3 px).
_FOOT_ITERATIONS = 2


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

    @property
    def n_points(self) -> int:
        return int(self.points_px.shape[0])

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
    """

    image: str
    contours: tuple[ContourEdges, ...]
    sigma_px: float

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
                       bright_inside: bool) -> ContourEdges:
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

    Returns
    -------
    ContourEdges
    """
    px = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    px = px[np.all(np.isfinite(px), axis=1)]
    norm = camera.undistort(px) if px.shape[0] else np.empty((0, 2))
    ok = np.all(np.isfinite(norm), axis=1)
    px, norm = px[ok], norm[ok]
    jac = camera.distort_jacobian(norm) if px.shape[0] else np.empty((0, 2, 2))
    return ContourEdges(name=str(name), center_xy=np.asarray(center_xy, dtype=np.float64).reshape(2),
                        radius=float(radius), points_px=px, points_norm=norm,
                        jac_px_from_norm=jac, bright_inside=bool(bright_inside),
                        inliers=np.ones(px.shape[0], dtype=bool))


# --------------------------------------------------------------------------------------------
def plane_homography(flange2cam) -> np.ndarray:
    """``H`` (3, 3) mapping flange-plane points ``(x, y, 1)`` (mm) to homogeneous normalised
    image points: ``[r1 r2 t]`` of ``flange2cam``."""
    T = np.asarray(flange2cam, dtype=np.float64)
    return np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]])


def circle_conic_normalised(flange2cam, center_xy, radius: float) -> np.ndarray:
    """Image conic ``C`` (3, 3) in normalised coordinates of the circle (centre, radius) in the
    flange plane z = 0, with the sign fixed so that ``xᵀ C x > 0`` outside the circle.

    ``C = H⁻ᵀ Q H⁻¹`` with ``Q`` the plane conic ``|p − c|² − r²``; a homogeneous image point
    ``x = H p / s`` gives ``xᵀ C x = (pᵀ Q p) / s²``, so the sign of the plane conic survives.
    Scaled to unit Frobenius norm (a positive factor) for conditioning.
    """
    cx, cy = np.asarray(center_xy, dtype=np.float64).reshape(2)
    Q = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [-cx, -cy, cx * cx + cy * cy - radius * radius]])
    Hinv = np.linalg.inv(plane_homography(flange2cam))
    C = Hinv.T @ Q @ Hinv
    C = 0.5 * (C + C.T)
    return C / np.linalg.norm(C)


def signed_pixel_distance(C, points_norm, jac_px_from_norm,
                          iterations: int = _FOOT_ITERATIONS) -> np.ndarray:
    """Signed pixel distance (N,) of points to a conic given in normalised coordinates.

    The first iteration is the Sampson (first-order) distance measured in the pixel metric
    ``Jᵀ J`` of the lens at each point; each further iteration re-linearises the conic at the
    current foot point (Newton projection), so the result is the geometric distance to the
    distorted image of the conic up to the lens's second-order variation over a few pixels.

    Parameters
    ----------
    C : ndarray, shape (3, 3)
        Conic in normalised coordinates; the sign is positive on the side where ``xᵀ C x > 0``.
    points_norm : ndarray, shape (N, 2)
        Undistorted normalised points.
    jac_px_from_norm : ndarray, shape (N, 2, 2)
        d pixel / d normalised at each point.

    Returns
    -------
    ndarray, shape (N,)
        Signed distance in pixels.
    """
    x = np.asarray(points_norm, dtype=np.float64)
    J = np.asarray(jac_px_from_norm, dtype=np.float64)
    if x.shape[0] == 0:
        return np.empty(0)
    # A = J⁻¹ (closed form 2×2 inverse); the pixel metric's inverse is A Aᵀ.
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    A = np.empty_like(J)
    A[:, 0, 0] = J[:, 1, 1] / det
    A[:, 1, 1] = J[:, 0, 0] / det
    A[:, 0, 1] = -J[:, 0, 1] / det
    A[:, 1, 0] = -J[:, 1, 0] / det
    a, b, c = C[0, 0], C[0, 1], C[1, 1]
    d, e, f = C[0, 2], C[1, 2], C[2, 2]
    y = x
    dist = np.zeros(x.shape[0])
    for _ in range(max(1, int(iterations))):
        u, v = y[:, 0], y[:, 1]
        fy = a * u * u + 2 * b * u * v + c * v * v + 2 * d * u + 2 * e * v + f
        gx = 2 * (a * u + b * v + d)
        gy = 2 * (b * u + c * v + e)
        num = fy + gx * (x[:, 0] - u) + gy * (x[:, 1] - v)
        # Aᵀ g: the gradient expressed in pixels.
        hx = A[:, 0, 0] * gx + A[:, 1, 0] * gy
        hy = A[:, 0, 1] * gx + A[:, 1, 1] * gy
        denom = hx * hx + hy * hy
        scale = num / denom
        # Foot point: x − (A Aᵀ g) · num / |Aᵀ g|².
        step_x = A[:, 0, 0] * hx + A[:, 0, 1] * hy
        step_y = A[:, 1, 0] * hx + A[:, 1, 1] * hy
        y = np.column_stack([x[:, 0] - step_x * scale, x[:, 1] - step_y * scale])
        dist = num / np.sqrt(denom)
    return dist


def edge_residuals(flange2cam, observation: FlangeObservation, edge_offset_px: float = 0.0,
                   inliers_only: bool = True) -> np.ndarray:
    """Signed image distance (px) of every edge point to its projected model circle.

    For each contour, the distance of its edge points to ``C = conic of the model circle`` in
    normalised coordinates is measured in pixels through ``jac_px_from_norm`` (Sampson distance,
    refined by one Newton foot-point step), signed positive on the dark side of the edge, minus
    ``edge_offset_px``.  The offset is a common edge shift towards the dark side caused by blur
    and gamma (a bright face looks larger): it moves the outer rim out and shrinks the holes, so
    it is separable from the flange distance.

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
    T = np.asarray(flange2cam, dtype=np.float64)
    out = []
    for ce in observation.contours:
        if inliers_only:
            pts, jac = ce.points_norm[ce.inliers], ce.jac_px_from_norm[ce.inliers]
        else:
            pts, jac = ce.points_norm, ce.jac_px_from_norm
        C = circle_conic_normalised(T, ce.center_xy, ce.radius)
        dist = signed_pixel_distance(C, pts, jac)
        # xᵀCx > 0 outside the circle: that is the dark side for the rim, the bright for holes.
        side = 1.0 if ce.bright_inside else -1.0
        out.append(side * dist - edge_offset_px)
    return np.concatenate(out) if out else np.empty(0)
