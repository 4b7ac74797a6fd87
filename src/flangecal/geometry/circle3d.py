"""Circles in 3-D space from noisy points: SVD plane, Hyper algebraic fit, geometric refinement.

Convention
----------
Points are rows ``(N, 3)`` in mm, in one frame (e.g. the laser tracker's). A circle is its
centre ``c`` (mm), unit normal ``n`` and radius ``r`` (mm). The normal is oriented so that the
points, **in the order given**, turn positively (right-handed) about it: for a single-joint sweep
recorded with increasing reading it is the joint's axis direction.

The geometric residual of a point ``p`` is the 2-vector ``(rho - r, h)`` with ``h = (p - c)·n``
(distance to the plane) and ``rho = |p - c - h n|`` (distance to the axis); its norm is the
exact Euclidean distance from ``p`` to the circle, so the refinement is the maximum-likelihood
fit for isotropic Gaussian point noise.

Covariance parameters are ``[δc (3, mm), δn (2, rad, along the in-plane basis u, v), δr (mm)]``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..errors import DegenerateError

log = logging.getLogger(__name__)

#: Below this arc span (deg) a circle is reported with a warning.
SHORT_ARC_DEG = 20.0
#: Minimum number of points per circle.
MIN_POINTS = 5


@dataclass(frozen=True, eq=False)
class Circle3D:
    """A fitted 3-D circle.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Centre (mm).
    normal : ndarray, shape (3,)
        Unit normal, oriented with the point order (module docstring).
    radius : float
        Radius (mm).
    arc_deg : float
        Angular span covered by the points (360 minus the largest gap), degrees.
    rms_mm : float
        RMS Euclidean distance of the points to the circle (mm).
    n_points : int
    cov : ndarray, shape (6, 6)
        Covariance of ``[δc, δn_u, δn_v, δr]`` (mm, rad); a priori from the given point sigmas,
        or scaled by the residuals when no sigma was given.
    basis : ndarray, shape (3, 2)
        In-plane unit vectors ``u, v`` (columns) defining ``δn``; ``u × v = normal``.
    """

    center: np.ndarray
    normal: np.ndarray
    radius: float
    arc_deg: float
    rms_mm: float
    n_points: int
    cov: np.ndarray
    basis: np.ndarray

    @property
    def center_std_mm(self) -> float:
        """RMS 1σ of the centre position (sqrt of the trace of its covariance), mm."""
        return float(np.sqrt(np.trace(self.cov[:3, :3])))

    @property
    def normal_std_deg(self) -> float:
        """RMS 1σ tilt of the normal, degrees."""
        return float(np.degrees(np.sqrt(np.trace(self.cov[3:5, 3:5]))))

    @property
    def radius_std_mm(self) -> float:
        return float(np.sqrt(self.cov[5, 5]))

    @property
    def normal_cov(self) -> np.ndarray:
        """Covariance (3, 3) of the normal vector itself (rank 2)."""
        return self.basis @ self.cov[3:5, 3:5] @ self.basis.T

    def to_dict(self) -> dict:
        return {"center": self.center.tolist(), "normal": self.normal.tolist(),
                "radius": float(self.radius), "arc_deg": float(self.arc_deg),
                "rms_mm": float(self.rms_mm), "n_points": int(self.n_points),
                "std": {"center_mm": self.center_std_mm, "normal_deg": self.normal_std_deg,
                        "radius_mm": self.radius_std_mm}}


# --------------------------------------------------------------------------------------------
def fit_circle_hyper_2d(xy) -> tuple[np.ndarray, float]:
    """Hyper algebraic circle fit (Al-Sharadqah & Chernov 2009) of 2-D points.

    Unlike the Kåsa fit it has no essential bias, so it stays usable on short arcs.

    Parameters
    ----------
    xy : array_like, shape (N, 2)

    Returns
    -------
    center : ndarray, shape (2,)
    radius : float

    Raises
    ------
    DegenerateError
        If the points are collinear (no finite circle).
    """
    xy = np.asarray(xy, dtype=np.float64)
    mean = xy.mean(axis=0)
    d = xy - mean
    scale = np.sqrt((d ** 2).sum(axis=1).mean())
    if not np.isfinite(scale) or scale == 0:
        raise DegenerateError("the points coincide; no circle is defined.")
    d = d / scale
    z = (d ** 2).sum(axis=1)
    Z = np.column_stack([z, d, np.ones(len(d))])
    M = Z.T @ Z / len(d)
    zbar = z.mean()
    # Hyper constraint matrix for centred data (x̄ = ȳ = 0).
    Nmat = np.array([[8 * zbar, 0, 0, 2], [0, 1, 0, 0], [0, 0, 1, 0], [2, 0, 0, 0]], float)
    eta, vecs = scipy.linalg.eig(M, Nmat)
    best = None
    for k in range(4):
        if not np.isfinite(eta[k]) or abs(eta[k].imag) > 1e-9 * (1 + abs(eta[k].real)):
            continue
        A = vecs[:, k].real
        if A @ Nmat @ A <= 0:
            continue
        if best is None or eta[k].real < best[0]:
            best = (eta[k].real, A)
    if best is None:
        raise DegenerateError("the Hyper circle fit has no admissible solution.")
    A = best[1]
    if abs(A[0]) < 1e-12 * np.abs(A).max():
        raise DegenerateError("the points are collinear; no finite circle is defined.")
    c = -A[1:3] / (2 * A[0])
    r2 = (A[1] ** 2 + A[2] ** 2 - 4 * A[0] * A[3]) / (4 * A[0] ** 2)
    if r2 <= 0:
        raise DegenerateError("the Hyper circle fit gives no real radius.")
    return mean + scale * c, float(scale * np.sqrt(r2))


def _basis_for(normal: np.ndarray, hint: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal in-plane basis (3, 2) with ``u × v = normal``; ``u`` near ``hint``."""
    if hint is None or np.linalg.norm(hint - normal * (hint @ normal)) < 1e-6:
        hint = np.eye(3)[np.argmin(np.abs(normal))]
    u = hint - normal * (hint @ normal)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    return np.column_stack([u, v])


def _residuals_and_jacobian(P, c, n, B, r, w):
    W = P - c
    h = W @ n
    Q = W - h[:, None] * n
    rho = np.linalg.norm(Q, axis=1)
    rho_safe = np.where(rho > 0, rho, 1.0)
    E = Q / rho_safe[:, None]
    N = len(P)
    res = np.empty(2 * N)
    res[0::2] = (rho - r) * w
    res[1::2] = h * w
    J = np.zeros((2 * N, 6))
    # radial: d rho/dc = -e_rho, d rho/dn_k = -h e_rho·b_k, d/dr = -1
    J[0::2, :3] = -E * w[:, None]
    J[0::2, 3:5] = (-h[:, None] * (E @ B)) * w[:, None]
    J[0::2, 5] = -w
    # axial: d h/dc = -n, d h/dn_k = w·b_k
    J[1::2, :3] = -n[None, :] * w[:, None]
    J[1::2, 3:5] = (W @ B) * w[:, None]
    return res, J, rho, h


def fit_circle_3d(points, sigma=None, label: str = "points",
                  max_iter: int = 50) -> tuple[Circle3D, list[str]]:
    """Fit a circle to 3-D points; returns the circle and warnings (list of sentences).

    Steps: plane by SVD, Hyper algebraic fit in that plane, then Gauss-Newton on the exact
    Euclidean point-to-circle distances in 3-D, weighted by ``1/sigma``.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Points in mm, in sweep order (this orients the normal).
    sigma : float or array_like shape (N,), optional
        1σ per coordinate of each point (mm). Given: the covariance is a priori; omitted: it is
        scaled by the fit residuals.
    label : str
        Names the point set in warnings and errors (e.g. "sweep 'j1'").

    Returns
    -------
    circle : Circle3D
    warnings : list of str

    Raises
    ------
    DegenerateError
        Too few points, points that hardly move (too short), or points on a line within the
        noise (too flat) — the message names ``label``.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    N = len(P)
    warnings: list[str] = []
    if N < MIN_POINTS:
        raise DegenerateError(f"{label}: {N} points, at least {MIN_POINTS} are needed to fit a "
                              f"circle.")
    if not np.all(np.isfinite(P)):
        raise DegenerateError(f"{label}: points contain NaN or infinite values.")
    if sigma is None:
        w = np.ones(N)
        a_priori = False
    else:
        s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (N,))
        if np.any(~np.isfinite(s)) or np.any(s <= 0):
            raise DegenerateError(f"{label}: point sigmas must be positive and finite.")
        w = 1.0 / s
        a_priori = True
    mean = P.mean(axis=0)
    _, sv, Vt = np.linalg.svd(P - mean, full_matrices=False)
    rms_axes = sv / np.sqrt(N)
    noise = float(np.median(1.0 / w)) if a_priori else float(rms_axes[2])
    if rms_axes[0] <= max(5.0 * noise, 1e-9 * (1 + np.abs(mean).max())):
        raise DegenerateError(f"{label} is too short to define a circle: its points spread only "
                              f"{rms_axes[0]:.3g} mm RMS (noise {noise:.3g} mm).")
    if rms_axes[1] <= max(5.0 * noise, 1e-9 * rms_axes[0]):
        raise DegenerateError(f"{label} is too short or too flat to define a circle: its {N} "
                              f"points lie on a line ({rms_axes[0]:.3g} mm RMS along it, "
                              f"{rms_axes[1]:.3g} mm across, noise {noise:.3g} mm); sweep a "
                              f"longer arc or move the target further from the axis.")
    n = Vt[2]
    B = _basis_for(n, Vt[0])
    xy = (P - mean) @ B
    try:
        c2, r = fit_circle_hyper_2d(xy)
    except DegenerateError as exc:
        raise DegenerateError(f"{label} is too flat to define a circle: {exc}") from None
    c = mean + B @ c2

    # Gauss-Newton with Levenberg damping on the exact 3-D distances.
    res, J, _, _ = _residuals_and_jacobian(P, c, n, B, r, w)
    cost = res @ res
    lam = 1e-6
    converged = False
    for _ in range(max_iter):
        H = J.T @ J
        g = J.T @ res
        try:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
        except np.linalg.LinAlgError:
            break
        n_new = n + B @ step[3:5]
        n_new /= np.linalg.norm(n_new)
        c_new = c + step[:3]
        r_new = r + step[5]
        B_new = _basis_for(n_new, B[:, 0])
        res_new, J_new, _, _ = _residuals_and_jacobian(P, c_new, n_new, B_new, r_new, w)
        cost_new = res_new @ res_new
        if cost_new <= cost:
            small = (np.abs(step[:3]).max() < 1e-10 * (1 + r) and np.abs(step[3:5]).max() < 1e-12
                     and abs(step[5]) < 1e-10 * (1 + r))
            decrease = cost - cost_new
            c, n, B, r, res, J, cost = c_new, n_new, B_new, r_new, res_new, J_new, cost_new
            lam = max(lam / 10, 1e-12)
            if small or decrease < 1e-14 * (1 + cost):
                converged = True
                break
        else:
            lam *= 10
            if lam > 1e8:
                converged = True  # no further descent possible: at the minimum to precision
                break
    if not converged:
        log.debug("%s: circle refinement stopped after %d iterations", label, max_iter)
    if r < 0:
        r = -r
    # Orient the normal with the point order (sum of consecutive cross products).
    W = P - c
    turn = np.cross(W[:-1], W[1:]).sum(axis=0) @ n
    if turn < 0:
        n = -n
        B = np.column_stack([B[:, 1], B[:, 0]])  # keeps u × v = n
    res, J, rho, h = _residuals_and_jacobian(P, c, n, B, r, w)
    dof = 2 * N - 6
    try:
        cov = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        raise DegenerateError(f"{label} is too flat to define a circle (singular fit).") from None
    if not a_priori:
        cov = cov * (res @ res / max(dof, 1))
    dist = np.hypot(rho - r, h)
    rms = float(np.sqrt(np.mean(dist ** 2)))

    ang = np.sort(np.arctan2(W @ B[:, 1], W @ B[:, 0]))
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    arc_deg = float(np.degrees(2 * np.pi - gaps.max()))

    circle = Circle3D(center=c, normal=n, radius=float(r), arc_deg=arc_deg, rms_mm=rms,
                      n_points=N, cov=cov, basis=B)
    if not np.all(np.isfinite(cov)) or circle.radius_std_mm > 0.1 * r \
            or circle.normal_std_deg > 2.0:
        raise DegenerateError(
            f"{label} is too short or too flat to define a circle: radius {r:.3g} ± "
            f"{circle.radius_std_mm:.2g} mm, normal ± {circle.normal_std_deg:.2g}° over a "
            f"{arc_deg:.1f}° arc.")
    if arc_deg < SHORT_ARC_DEG:
        warnings.append(f"{label}: the arc spans only {arc_deg:.1f}° (< {SHORT_ARC_DEG:g}°); its "
                        f"centre (± {circle.center_std_mm:.3g} mm) and normal "
                        f"(± {circle.normal_std_deg:.3g}°) are weakly determined.")
    if a_priori and dof > 0:
        chi2 = float(res @ res / dof)
        if chi2 > 4.0:
            warnings.append(f"{label}: residuals are {np.sqrt(chi2):.1f}× the expected noise "
                            f"(RMS {rms:.3g} mm); the motion may not be a pure rotation.")
    return circle, warnings
