"""Maximum-likelihood flange pose from sub-pixel edge points of all contours of one image.

Minimises, over the 6-DoF pose ``flange2cam`` (left perturbation around the start) and a common
edge offset δ (px), the robust sum of squared pixel distances of every edge point to its
projected model circle (:func:`flangecal.vision.observation.edge_residuals`).  Outliers are
rejected iteratively at ``reject_sigma`` times a MAD scale; the final estimate is the plain
least-squares fit of the inliers, so its linearised covariance ``σ² (JᵀJ)⁻¹`` describes it —
inflated by the measured serial correlation of the residuals along each contour (neighbouring
edge points share noise through the blur and the edge filter; on rendered images the variance
factor is 3–4).  With ``noise_model="class"`` the outer rim, the holes and the side wall's back
rim each get their own σ and correlation factor κ, the points are weighted by ``1 / (σ² κ)``
of their class, and the covariance is the sandwich of that weighted fit (measured on rendered
images it does not improve the poses, so one common σ is the default; see docs/pose.md).

Every fit is a Levenberg–Marquardt iteration on the manifold (Gauss–Newton steps of the left
perturbation, damped only when a step fails to lower the cost), on the residuals mapped so that
their squares are the robust loss, with the analytic Jacobian of
:class:`~flangecal.vision.observation.PreparedEdges`.  It stops when the Gauss–Newton step left
(or the last step's χ² gain) is below a fraction of the estimate's own standard deviation
(Mahalanobis length): 10⁻³ σ for the final fit, 10⁻² σ for the rejection rounds (by default;
``round_tol_sigma``) and 1 σ for the warm-up, which only sets the scale of the first Huber fit
and brings the pose into its basin (the Huber loss is convex: that fit reaches the same optimum
from anywhere near it).
All points are evaluated at every
step, so the last evaluation of a fit also gives the residuals for the next rejection step and
the start of the next fit.

Convention
----------
``flange2cam`` maps flange-frame points (mm) into the OpenCV camera frame.  The covariance is
that of the left perturbation ``flange2cam_true = exp_pose(δ) @ flange2cam_est`` with
``δ = [rotation vector (rad), translation (mm)]`` in the camera frame, δ marginalised over the
edge offset.  Residuals and σ in pixels.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from ..errors import DegenerateError
from .observation import FlangeObservation, PreparedEdges

logger = logging.getLogger(__name__)

#: 1.4826 · MAD is σ for Gaussian data.
MAD_TO_SIGMA = 1.4826
#: Convergence of the fits: they stop when the Gauss–Newton step left is below this many
#: standard deviations of the estimate (Mahalanobis length).  The warm-up and rejection rounds
#: only set the inlier set and the start of the next fit; the final fit, which is the estimate,
#: is converged far below its own noise.
_WARMUP_TOL_SIGMA = 1.0
_ROUND_TOL_SIGMA = 1e-2
_FINAL_TOL_SIGMA = 1e-3
#: Strength (in edge points) of the pooled noise level as a prior on each noise class's own:
#: a class of n inliers gets ``(n · own + n₀ · pooled) / (n + n₀)`` for σ² and κ.  The classes
#: of a real image have 100–600 points (the side wall's back rim ≥ 40), so n₀ = 30 moves them
#: little while a class reduced to a handful of points keeps near the pooled weight.
_NOISE_PRIOR_POINTS = 30.0
_NOISE_MODELS = ("common", "class")
#: Fewest tip points (``ContourEdges.tip``) for which ``tip_edge_offset`` fits their offset.
MIN_TIP_POINTS = 12


class FitAbandoned(Exception):
    """Raised by :func:`refine_flange_pose` when its warm-up score exceeds ``abandon_score``.

    Attributes
    ----------
    score : float
        The warm-up score (px): robust σ × all points / points within ``reject_sigma`` σ.
    """

    def __init__(self, score: float):
        super().__init__(f"warm-up score {score:.4g} px above the abandon threshold")
        self.score = float(score)


@dataclass(frozen=True)
class RefinedPose:
    """Result of :func:`refine_flange_pose`.

    Attributes
    ----------
    flange2cam : ndarray, shape (4, 4)
        Refined pose, mm.
    cov6 : ndarray, shape (6, 6)
        Covariance of the left perturbation ``[rotvec (rad), translation (mm)]`` of
        ``flange2cam`` (camera frame), ``noise_correlation · σ² (JᵀJ)⁻¹`` at the optimum, edge
        offset marginalised.
    edge_offset_px : float
        Common edge shift towards the dark side (px); the held value when not fitted.
    edge_offset_std_px : float
        Its 1σ (px); when not fitted, the held value's stated 1σ (``edge_offset_std_px``).
    hole_edge_offset_px, hole_edge_offset_std_px : float
        With ``hole_edge_offset``: the holes' own further shift towards their dark side (px),
        beyond ``edge_offset_px``, and its 1σ; 0 otherwise.
    tip_edge_offset_px, tip_edge_offset_std_px : float
        With ``tip_edge_offset``: the holes' tip points' own further shift (px) and its 1σ; 0
        otherwise.
    rms_px : float
        RMS residual of the inliers (px).
    sigma_px : float
        Edge-noise 1σ used for the covariance: ``sqrt(Σ r² / (n − p))`` over the inliers.
    observation : FlangeObservation
        The input with the final inlier masks and ``sigma_px``.
    n_points, n_inliers : int
        Edge points in the observation, and those kept.
    rounds : int
        Rejection rounds run.
    noise_correlation : float
        Variance inflation ``1 + 2 Σ ρ_k`` applied to the covariance for the correlation of the
        residuals of neighbouring edge points along each contour (blur and the edge filter make
        neighbours share noise); 1 for independent noise.  Pooled over all contours.
    contour_sigma_px, contour_noise_correlation : tuple of float
        Per contour of ``observation``: the edge-noise σ (px) and correlation factor κ of its
        noise class at the optimum (see :func:`refine_flange_pose`'s ``noise_model``; all
        contours alike with the "common" model); the fit weighted its points by ``1 / (σ² κ)``.
    """

    flange2cam: np.ndarray
    cov6: np.ndarray
    edge_offset_px: float
    edge_offset_std_px: float
    rms_px: float
    sigma_px: float
    observation: FlangeObservation
    n_points: int
    n_inliers: int
    rounds: int
    noise_correlation: float = 1.0
    contour_sigma_px: tuple = ()
    contour_noise_correlation: tuple = ()
    hole_edge_offset_px: float = 0.0
    hole_edge_offset_std_px: float = 0.0
    tip_edge_offset_px: float = 0.0
    tip_edge_offset_std_px: float = 0.0


def noise_correlation_factor(residuals_by_contour, max_lag: int = 10) -> float:
    """Variance inflation of a mean of serially correlated residuals, pooled over contours.

    For each contour's residual sequence (in order along the contour) the autocorrelations
    ``ρ_k`` are summed up to the first non-positive one (Geyer's initial positive sequence, at
    most ``max_lag``); the factor ``1 + 2 Σ ρ_k`` is averaged with the contours' point counts as
    weights.  Independent residuals give ≈ 1.

    Parameters
    ----------
    residuals_by_contour : sequence of ndarray, shape (N_i,)

    Returns
    -------
    float
        ≥ 1.
    """
    counts, factors = _contour_correlations(residuals_by_contour, max_lag)
    den = float(np.sum(counts))
    return max(float(counts @ factors) / den, 1.0) if den else 1.0


def _contour_correlations(residuals_by_contour, max_lag: int = 10
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Per contour, the point count and ``1 + 2 Σ ρ_k`` of :func:`noise_correlation_factor`
    (count 0 for contours of fewer than 8 points or no variance beyond rounding), all contours
    at once."""
    parts = [np.asarray(r, dtype=np.float64).reshape(-1) for r in residuals_by_contour]
    sizes = np.array([p.size for p in parts], dtype=np.intp)
    k_count = len(parts)
    factors = np.ones(k_count)
    used = sizes >= 8
    if not used.any():
        return np.zeros(k_count), factors
    n = sizes[used]
    r = np.concatenate([p for p, u in zip(parts, used) if u])
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    end = start + n
    # per-contour means and variances exact (bincount); the lagged sums from one cumulative
    # sum per lag, differenced over each contour's index range
    owner = np.repeat(np.arange(n.size), n)
    # a constant sequence has no variance even where rounding leaves some
    size = np.maximum.reduceat(np.abs(r), start)
    r = r - np.repeat(np.bincount(owner, weights=r, minlength=n.size) / n, n)
    var = np.bincount(owner, weights=r * r, minlength=n.size) / n
    ok = var > (1e-12 * size) ** 2
    lags = min(max_lag, int(n.max()) // 4)
    rho = np.zeros((n.size, max(lags, 0)))
    for k in range(1, lags + 1):
        # products of points k apart within each contour: pairs (i, i + k), start ≤ i < end − k
        cprod = np.concatenate([[0.0], np.cumsum(r[:-k] * r[k:])])
        stop = np.clip(end - k, 0, r.size - k)
        begin = np.minimum(start, stop)
        mean = (cprod[stop] - cprod[begin]) / np.maximum(n - k, 1)
        rho[:, k - 1] = np.where(ok, mean / np.where(ok, var, 1.0), 0.0)
    # each contour sums its lags up to min(max_lag, n // 4) and to the first ρ ≤ 0
    allowed = np.arange(1, lags + 1)[None, :] <= (n // 4)[:, None]
    positive = np.cumprod((rho > 0) & allowed, axis=1).astype(bool)
    factors[used] = 1.0 + 2.0 * np.sum(np.where(positive, rho, 0.0), axis=1)
    counts = np.zeros(k_count)
    counts[np.flatnonzero(used)[ok]] = n[ok]
    return counts, factors


def robust_sigma(residuals) -> float:
    """``1.4826 · median |r − median r|`` (px): σ of the Gaussian bulk, robust to outliers."""
    r = np.asarray(residuals, dtype=np.float64)
    r = r[np.isfinite(r)]
    if r.size == 0:
        return float("nan")
    return float(MAD_TO_SIGMA * np.median(np.abs(r - np.median(r))))


def _robust_residuals(res: np.ndarray, loss: str, f_scale: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Residuals ``z`` (N,) with ``z² = c² ρ(r²/c²)`` (scipy's loss convention) and ``dz/dr``."""
    c = float(f_scale)
    s = (res / c) ** 2
    if loss == "huber":
        rho = np.where(s <= 1.0, s, 2.0 * np.sqrt(s) - 1.0)
        drho = np.where(s <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(s, 1.0)))
    elif loss == "cauchy":
        rho, drho = np.log1p(s), 1.0 / (1.0 + s)
    elif loss == "soft_l1":
        rho, drho = 2.0 * (np.sqrt(1.0 + s) - 1.0), 1.0 / np.sqrt(1.0 + s)
    elif loss == "arctan":
        rho, drho = np.arctan(s), 1.0 / (1.0 + s * s)
    else:
        raise ValueError(f"loss '{loss}' is unknown, expected 'linear', 'huber', 'cauchy', "
                         f"'soft_l1' or 'arctan'.")
    # z = sign(r) c √ρ, dz/dr = ρ'(s) (|r|/c) / √ρ → 1 as r → 0 (ρ ≈ s there)
    small = s < 1e-12
    root = np.sqrt(np.where(small, 1.0, rho))
    z = np.where(small, res, np.sign(res) * c * root)
    dz = np.where(small, 1.0, drho * np.sqrt(s) / root)
    return z, dz


def _objective(res: np.ndarray, jac: np.ndarray, mask: np.ndarray, loss: str, f_scale: float,
               row_scale: np.ndarray | None = None, row_root_weight: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust cost terms on the rows of ``mask``: mapped residuals ``z`` (M,) with ``½ Σ z²``
    the cost (scipy's loss convention, scale ``f_scale``), their Jacobian ``dz/dr · J`` (M, p)
    and the IRLS-weighted Jacobian ``√ρ'(s) · J`` (M, p).  Both Jacobians give the cost's
    gradient ``Σ ρ'(s) r J``; their ``JᵀJ`` are two models of its Hessian (the first is the
    faster near the optimum, the second majorises the cost of a concave loss).

    With ``row_scale`` (M,), ``1/σᵢ`` of the rows of ``mask``, each residual is first
    standardised by its noise σ (so ``f_scale`` is in units of it), and with
    ``row_root_weight`` (M,), ``√wᵢ``, each term of the cost is multiplied by ``wᵢ``:
    ``½ Σ wᵢ ρ((rᵢ/σᵢ)²)``."""
    r, J = res[mask], jac[mask]
    if row_scale is not None:
        r = r * row_scale
    # one row factor per Jacobian: the standardisation, the loss and the weight together
    root = row_root_weight
    if loss == "linear":
        z = r if root is None else r * root
        factor = row_scale if root is None else (root if row_scale is None else row_scale * root)
        Jz = J if factor is None else J * factor[:, None]
        return z, Jz, Jz
    z, dz = _robust_residuals(r, loss, f_scale)
    # ρ'(s) = z dz / r (1 at r = 0)
    safe_r = np.where(r == 0, 1.0, r)
    irls = np.sqrt(np.where(r == 0, 1.0, z * dz / safe_r))
    if row_scale is not None:
        dz, irls = dz * row_scale, irls * row_scale
    if root is not None:
        z, dz, irls = z * root, dz * root, irls * root
    return z, J * dz[:, None], J * irls[:, None]


def _exp_pose_small(delta) -> np.ndarray:
    """:func:`~flangecal.geometry.transforms.exp_pose` of one step ``[w, v]`` (6,), written out
    (Rodrigues' formula on scalars; the same matrix to rounding, without the general
    rotation-object machinery that costs more than a whole step's arithmetic here)."""
    wx, wy, wz, vx, vy, vz = (float(x) for x in delta)
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-16:  # series of sin θ / θ and (1 − cos θ) / θ², exact to rounding here
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    xx, yy, zz = wx * wx, wy * wy, wz * wz
    xy, xz, yz = wx * wy, wx * wz, wy * wz
    return np.array([[1.0 - b * (yy + zz), b * xy - a * wz, b * xz + a * wy, vx],
                     [b * xy + a * wz, 1.0 - b * (xx + zz), b * yz - a * wx, vy],
                     [b * xz - a * wy, b * yz + a * wx, 1.0 - b * (xx + yy), vz],
                     [0.0, 0.0, 0.0, 1.0]])


def _fit(evaluate, mask: np.ndarray, T: np.ndarray, extra: np.ndarray, res: np.ndarray,
         jac: np.ndarray, loss: str, f_scale: float, max_nfev: int,
         tol_sigma: float, point_sigma: np.ndarray | None = None,
         point_weight: np.ndarray | None = None
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg–Marquardt fit of the pose and further parameters to the rows ``mask`` of all
    points.

    ``evaluate(T, extra)`` returns the residuals (N,) and Jacobian (N, 6 + E) of all points for
    a pose and the E further parameters ``extra`` (the edge offset; they are updated additively;
    the pose columns are the left perturbation at ``T``: each accepted step moves
    ``T ← exp_pose(δ) T`` and the problem is linearised afresh there); ``res, jac`` are its
    values at the start.  Stops when the Gauss–Newton step left is below ``tol_sigma`` standard
    deviations of the estimate (Mahalanobis length ``√(δᵀ JᵀJ δ) / s``, ``s²`` the residual
    variance of the fitted rows): the returned pose is then that close to the optimum, which
    costs no further evaluation.  Returns ``(T, extra, res, jac)`` at the result.

    Steps are Gauss–Newton steps of the mapped residuals (fast near the optimum).  When one
    fails to lower a robust cost, the next try uses the IRLS model (weights ρ'(s)), which for
    the concave losses used here majorises the cost and so rarely overshoots; only when that
    fails too is the step damped (λ, Marquardt scaling, Nielsen's update).

    ``point_sigma`` and ``point_weight`` (N,), optional: each point's noise σ and weight (see
    :func:`_objective`); without them the residuals enter as they are, with ``f_scale`` in px.
    """
    n_par = jac.shape[1]
    # the per-point noise levels and weights of the fitted rows, once for all evaluations
    row_scale = None if point_sigma is None else 1.0 / point_sigma[mask]
    row_root = None if point_weight is None else np.sqrt(point_weight[mask])
    z, Jz, Jw = _objective(res, jac, mask, loss, f_scale, row_scale, row_root)
    cost = 0.5 * float(z @ z)
    dof = max(z.size - n_par, 1)
    # λ = 0 is the plain Gauss–Newton step: the pose is strongly correlated (tilt against
    # lateral shift), so any fixed damping would shorten its weak directions and slow
    # convergence; damping starts only when a step fails to lower the cost
    lam, nu = 0.0, 2.0
    irls = False
    nfev = 0
    new_point = True
    while nfev < max_nfev:
        if new_point:
            g = Jz.T @ z
        J_model = Jw if irls else Jz
        A = J_model.T @ J_model
        diag = np.maximum(np.diag(A), 1e-12 * max(float(np.max(np.diag(A))), 1e-300))
        if new_point:
            try:
                gn = np.linalg.solve(A + 1e-12 * np.diag(diag), -g)
            except np.linalg.LinAlgError:
                gn = np.linalg.lstsq(A, -g, rcond=None)[0]
            # Mahalanobis length² of the remaining Gauss–Newton step (δᵀAδ = −gᵀδ), in units
            # of the residual variance: the estimate's own uncertainty
            var = max(2.0 * cost / dof, 1e-300)
            if -float(g @ gn) < tol_sigma ** 2 * var:
                break
        step = np.linalg.solve(A + lam * np.diag(diag), -g) if (lam > 0 or irls) else gn
        T_new = _exp_pose_small(step[:6]) @ T
        extra_new = extra + step[6:]
        res_new, jac_new = evaluate(T_new, extra_new)
        nfev += 1
        z_new, Jz_new, Jw_new = _objective(res_new, jac_new, mask, loss, f_scale, row_scale,
                                           row_root)
        cost_new = 0.5 * float(z_new @ z_new)
        if np.isfinite(cost_new) and cost_new < cost:
            predicted = -(float(g @ step) + 0.5 * float(step @ A @ step))
            ratio = (cost - cost_new) / predicted if predicted > 0 else 0.0
            # the step improved χ² by less than tol²: converged as far as the noise goes
            # (with a robust loss far from the optimum, Gauss–Newton creeps: stop there)
            settled = 2.0 * (cost - cost_new) < tol_sigma ** 2 * var
            # Nielsen's damping update: shrink λ by up to 3× on a good model fit, back to
            # Gauss–Newton once it is negligible
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
            lam = 0.0 if lam < 1e-6 else lam
            nu, irls, new_point = 2.0, False, True
            T, extra, res, jac, z, Jz, Jw, cost = (T_new, extra_new, res_new, jac_new, z_new,
                                                   Jz_new, Jw_new, cost_new)
            if settled:
                break
            continue
        new_point = False
        if not irls and loss != "linear":
            irls = True  # retry from the same point on the majorising model
            continue
        lam = max(lam * nu, 1e-3)
        nu *= 2.0
        if lam > 1e12:  # no descent left at any damping: at the optimum to rounding
            break
    return T, extra, res, jac


def noise_classes(observation: FlangeObservation) -> np.ndarray:
    """Noise class (K,) int of each contour: contours of the same edge kind share one.

    The kind is the contour's polarity and plane (``bright_inside``, ``plane_z_mm``): the
    outer rim (bright face inside, the background outside), the holes (dark bore inside) and
    the side wall's back rim (another plane, wall against background) each have their own
    contrast and neighbourhood, hence their own edge noise.  The holes are pooled: with ≈ 50
    serially correlated points a single hole's scale is only known to ≈ 30 %, about the spread
    measured between the holes of one image, so separate hole weights would add noise.
    Classes are numbered in order of first appearance.
    """
    keys: list = []
    out = np.empty(len(observation.contours), dtype=np.intp)
    for i, c in enumerate(observation.contours):
        key = (bool(c.bright_inside), float(c.plane_z_mm))
        if key not in keys:
            keys.append(key)
        out[i] = keys.index(key)
    return out


@dataclass(frozen=True)
class _ClassNoise:
    """Edge noise per noise class: σ (px) and serial-correlation factor κ, each shrunk towards
    the pooled value of all classes with ``_NOISE_PRIOR_POINTS`` pseudo-points."""

    sigma: np.ndarray  # (G,)
    correlation: np.ndarray  # (G,)
    pooled_correlation: float = 1.0  # κ of all contours together

    def per_point(self, point_class: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(σ (N,), 1/κ (N,)) of every point from its class."""
        return self.sigma[point_class], 1.0 / self.correlation[point_class]


def _class_noise(res: np.ndarray, mask: np.ndarray, bounds: np.ndarray, contour_class: np.ndarray,
                 n_classes: int, min_sigma_px: float, correlation: bool, dof_share: float = 0.0,
                 robust: bool = True) -> _ClassNoise:
    """Noise σ and κ per class from the residuals ``res[mask]`` of its contours.

    ``bounds`` (K + 1,) are the contours' row offsets in ``res``.  σ is the MAD scale
    (``robust``) or the root mean square with the fit's degrees of freedom shared out in
    proportion to the points (``dof_share = n_params / n_inliers``).  κ is
    :func:`noise_correlation_factor` of the class's contours (1 when not ``correlation``).
    A class's estimate from n points is combined with the pooled one (the MAD scale of all
    inliers, robust to a minority of noisier points, and the κ of all contours) as
    ``(n · own + n₀ · pooled) / (n + n₀)`` (a conjugate prior worth n₀ points): a small class
    cannot get a weight its few points do not support (one class is the pool itself).
    """
    parts = [res[a:b][mask[a:b]] for a, b in zip(bounds[:-1], bounds[1:])]

    def scale_sq(r):
        if r.size == 0:
            return np.nan
        if robust:
            return robust_sigma(r) ** 2
        return float(np.sum(r * r)) / max(r.size * (1.0 - dof_share), 1.0)

    # the prior's level is the typical point's (MAD of all inliers): the mean square of all
    # would be dominated by the noisiest class and pull the others up
    inliers = res[mask]
    pooled_sq = (max(robust_sigma(inliers) ** 2 if inliers.size else 0.0, min_sigma_px ** 2)
                 if n_classes > 1 else np.nan)
    pooled_corr = 1.0
    if correlation:
        # per-contour factors once; a class's κ is their point-weighted mean, as in
        # noise_correlation_factor (contours of < 8 points do not count)
        corr_counts, corr_factors = _contour_correlations(parts)
        total = float(np.sum(corr_counts))
        pooled_corr = max(float(corr_counts @ corr_factors) / total, 1.0) if total else 1.0
    sigma = np.empty(n_classes)
    corr = np.empty(n_classes)
    for g in range(n_classes):
        own = [p for p, c in zip(parts, contour_class) if c == g]
        n = float(sum(p.size for p in own))
        own_sq = (scale_sq(np.concatenate(own)) if n > 0
                  else pooled_sq if n_classes > 1 else min_sigma_px ** 2)
        # a single class is the pool itself
        var = own_sq if n_classes == 1 else ((n * own_sq + _NOISE_PRIOR_POINTS * pooled_sq)
                                             / (n + _NOISE_PRIOR_POINTS))
        sigma[g] = max(np.sqrt(var), min_sigma_px)
        if correlation:
            in_class = contour_class == g
            n_corr = float(np.sum(corr_counts[in_class]))
            own_corr = (max(float(corr_counts[in_class] @ corr_factors[in_class]) / n_corr, 1.0)
                        if n_corr > 0 else pooled_corr)
            corr[g] = own_corr if n_classes == 1 else ((n_corr * own_corr + _NOISE_PRIOR_POINTS
                                                        * pooled_corr)
                                                       / (n_corr + _NOISE_PRIOR_POINTS))
        else:
            corr[g] = 1.0
    return _ClassNoise(sigma, corr, pooled_corr)


def refine_flange_pose(observation: FlangeObservation, init_flange2cam, *,
                       init_edge_offset_px: float = 0.0, fit_edge_offset: bool = True,
                       loss: str = "huber", huber_k: float = 1.5, reject_sigma: float = 3.5,
                       max_rounds: int = 6, min_sigma_px: float = 0.01, max_nfev: int = 30,
                       max_warmup: int = 6, account_correlation: bool = True,
                       round_tol_sigma: float = _ROUND_TOL_SIGMA,
                       noise_model: str = "common",
                       abandon_score: float = math.inf,
                       hole_edge_offset: bool = False,
                       edge_offset_std_px: float = 0.0,
                       tip_edge_offset: bool = False) -> RefinedPose:
    """Robust maximum-likelihood flange pose from the edge points of one image.

    Parameters
    ----------
    observation : FlangeObservation
        Edge points of the contours; their current inlier masks are the starting set.
    init_flange2cam : ndarray, shape (4, 4)
        Start pose (e.g. the paper method's), mm; within a few pixels of the truth.
    init_edge_offset_px : float
        Start (or fixed, when ``fit_edge_offset`` is False) edge offset (px).
    fit_edge_offset : bool
        Estimate the common edge offset δ with the pose; False holds it at
        ``init_edge_offset_px``.
    loss : {"huber", "cauchy", "soft_l1", "arctan"}
        Robust loss of the rejection rounds (``scipy.optimize.least_squares`` names and
        convention), scale ``huber_k · σ``.
    huber_k : float
        Robust-loss scale in units of the MAD σ.
    reject_sigma : float
        Points with ``|r| > reject_sigma · σ`` are outliers (σ re-estimated each round).
    max_rounds : int
        Maximum rejection rounds; stops earlier when the inlier set no longer changes.
    min_sigma_px : float
        Floor of σ for the rejection threshold (noise-free synthetic data).
    max_nfev : int
        Function evaluations per least-squares fit.
    max_warmup : int
        Maximum graduated-scale Cauchy fits before the rejection rounds.
    account_correlation : bool
        Inflate the covariance by :func:`noise_correlation_factor` of the inlier residuals
        (which must then be stored in order along each contour, as the pipeline does).
    round_tol_sigma : float
        Convergence of each rejection round's fit (standard deviations of the estimate): the
        rounds only set the inlier set and the start of the next fit, and the final fit
        converges to 10⁻³ σ from wherever they stop.  From a start that is already a robust
        fit to the image's edges (a second pass), a looser value (e.g. 0.1) selects the same
        inliers but for the rare point at the threshold, in fewer steps.
    noise_model : {"common", "class"}
        Edge-noise model.  "common" (default): one σ for all points.  "class": a σ (and κ
        with ``account_correlation``) per noise class of contours (:func:`noise_classes`:
        outer rim, holes, side-wall back rim), each estimated from its own inlier residuals
        every round; each point is weighted by ``1 / (σ² κ)`` of its class and rejected at
        ``reject_sigma`` of its class's σ.  On rendered images the classes' σ differ by
        1.1–1.3× (the back rim ≈ 2×) and the weighting leaves the pose errors unchanged
        within their scatter (docs/pose.md), so it is not the default.
    hole_edge_offset : bool
        A further offset, for the holes' contours (dark inside) only, on top of the common one
        (fitted or held).  The holes' sizes then no longer fix the common offset against the
        distance (only the rim's perspective and the holes' pattern do, far more weakly), so
        the distance is less precise; it is meant for holes whose edges do not behave like the
        rim's (a lit bore: :data:`flangecal.vision.flange_pose.LIT_HOLES_RATIO`).
    tip_edge_offset : bool
        A further offset for the holes' tip points (``ContourEdges.tip``) only, on top of the
        others, fitted and stored in their contours' ``tip_offset_px`` (ignored when the
        observation has fewer than ``MIN_TIP_POINTS`` tip points).
    edge_offset_std_px : float
        With ``fit_edge_offset`` False: the 1σ of the held offset (px), carried into the
        covariance along the pose's sensitivity to it, ``std² (dθ/dδ)(dθ/dδ)ᵀ``; it is also
        the returned ``edge_offset_std_px``.  0 (default): the held offset is taken as exact.
    abandon_score : float
        Give up after the warm-up (when it accepted at least one fit) when its score — the
        robust σ of the residuals times all points over the points within ``reject_sigma`` σ
        (px), the warm-up's estimate of the result's ``sigma_px · n_points / n_inliers`` —
        exceeds this (default: never).  A caller comparing several starts stops one whose
        result cannot win.

    Returns
    -------
    RefinedPose

    Raises
    ------
    DegenerateError
        Fewer than 12 edge points, or the normal equations are singular.
    FitAbandoned
        The warm-up's score exceeds ``abandon_score``.

    Convention
    ----------
    See the module docstring: ``flange2cam`` maps flange-frame mm to the camera frame; ``cov6``
    is the camera-frame left-perturbation covariance ``[rotvec rad, mm]``.
    """
    if noise_model not in _NOISE_MODELS:
        raise ValueError(f"noise_model '{noise_model}' is unknown, expected one of "
                         f"{', '.join(_NOISE_MODELS)}.")
    fit_edge_offset, hole_edge_offset = bool(fit_edge_offset), bool(hole_edge_offset)
    if not (math.isfinite(edge_offset_std_px) and edge_offset_std_px >= 0):
        raise ValueError(f"edge_offset_std_px is {edge_offset_std_px!r}, expected a finite "
                         f"number >= 0.")
    # One packing of all points serves every fit: each fit works on the rows of its inlier
    # mask, and its last evaluation (all points, at its result) gives the residuals for the
    # next rejection step and the start of the next fit, so no pose is evaluated twice.
    all_points = PreparedEdges(observation, inliers_only=False)
    tip_edge_offset = bool(tip_edge_offset) and int(all_points.tip.sum()) >= MIN_TIP_POINTS
    n_params = 6 + int(fit_edge_offset) + int(hole_edge_offset) + int(tip_edge_offset)
    if all_points.n < 2 * n_params:
        raise DegenerateError(f"image '{observation.image}': {all_points.n} edge points, expected "
                              f"at least {2 * n_params} for a pose fit.")
    # d residual / d offset: the common offset's column, and the holes' own offset's
    common_column = -all_points.offset_weight
    in_hole = np.repeat([not c.bright_inside for c in observation.contours], all_points.counts)
    hole_column = common_column * in_hole
    tip_column = common_column * all_points.tip if tip_edge_offset else None
    offset_columns = np.column_stack([common_column] * fit_edge_offset
                                     + [hole_column] * hole_edge_offset
                                     + [tip_column] * tip_edge_offset
                                     + [np.empty((all_points.n, 0))])
    # positions in ``extra`` of the holes' and the tips' own offsets
    hole_at = int(fit_edge_offset)
    tip_at = hole_at + int(hole_edge_offset)

    offset0 = float(init_edge_offset_px)

    def evaluate(T, extra):
        # extra: the free offsets, [common offset when fitted (, the holes' further offset)];
        # a common offset that is not fitted stays at its start
        res, J6 = all_points.residuals_and_jacobian(T, extra[0] if fit_edge_offset else offset0)
        if hole_edge_offset:
            res = res + hole_column * extra[hole_at]  # the common offset is in res already
        if tip_edge_offset:
            res = res + tip_column * extra[tip_at]
        return res, np.hstack([J6, offset_columns])

    extra = np.array([offset0] * fit_edge_offset + [0.0] * hole_edge_offset
                     + [0.0] * tip_edge_offset)
    T = np.asarray(init_flange2cam, dtype=np.float64).copy()
    res, jac = evaluate(T, extra)
    mask = np.concatenate([c.inliers for c in observation.contours])
    # Graduated warm-up: Cauchy fits (redescending influence, so a one-sided cluster such as
    # the side wall's silhouette cannot drag the pose) at the MAD scale of the current residuals,
    # re-estimated after each fit until it stops shrinking.  The start's own model error
    # inflates the first scale; a Huber fit at that scale would be nearly least squares.
    sigma = max(robust_sigma(res[mask]), min_sigma_px)
    warmed = False
    for _ in range(max_warmup):
        fit = _fit(evaluate, mask, T, extra, res, jac, "cauchy", sigma, max_nfev,
                   _WARMUP_TOL_SIGMA)
        sigma_new = max(robust_sigma(fit[2][mask]), min_sigma_px)
        if not sigma_new < sigma:
            break
        (T, extra, res, jac), shrink = fit, sigma_new / sigma
        sigma = sigma_new
        warmed = True
        if shrink > 0.9:
            break
    if warmed and math.isfinite(abandon_score):
        # the rejection rounds and the final fit would follow; their score is rarely much
        # better than the warm-up's (the caller allows for that in its threshold).  Without an
        # accepted warm-up fit the score would be the start's, whose model error the rounds
        # may still remove: no early stop then.
        n_within = np.count_nonzero(np.abs(res) < reject_sigma * sigma)
        warm_score = sigma * all_points.n / max(int(n_within), 1)
        if warm_score > abandon_score:
            raise FitAbandoned(warm_score)
    # Noise classes (outer rim, holes, side-wall back rim): each has its own σ and κ, and the
    # fits weight every point by 1 / (σ² κ) of its class (the maximum-likelihood weights of
    # unequal, serially correlated edge noise); one class for all with the "common" model.
    bounds = np.concatenate([[0], np.cumsum(all_points.counts)]).astype(np.intp)
    contour_class = (noise_classes(observation) if noise_model != "common"
                     else np.zeros(len(observation.contours), dtype=np.intp))
    n_classes = int(contour_class.max()) + 1 if contour_class.size else 1
    point_class = np.repeat(contour_class, all_points.counts)

    def class_noise(res_now, mask_now):
        """(σ (N,), weights 1/κ (N,) or None): one σ for the common model."""
        sel = mask_now if mask_now.any() else np.ones_like(mask_now)
        if n_classes == 1:
            return np.full(res_now.size, max(robust_sigma(res_now[sel]), min_sigma_px)), None
        noise = _class_noise(res_now, sel, bounds, contour_class, n_classes, min_sigma_px,
                             account_correlation)
        return noise.per_point(point_class)

    def fit_noise(point_sigma, point_weight):
        """``_fit``'s noise arguments: a scalar loss scale for one class, else per point."""
        if n_classes == 1:
            return {"f_scale": huber_k * float(point_sigma[0])}
        return {"f_scale": huber_k, "point_sigma": point_sigma, "point_weight": point_weight}

    point_sigma, point_weight = (np.full(all_points.n, sigma), None) if n_classes == 1 \
        else class_noise(res, mask)
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        if np.count_nonzero(mask) < 2 * n_params:
            raise DegenerateError(f"image '{observation.image}': only {np.count_nonzero(mask)} "
                                  f"edge points left after outlier rejection.")
        T, extra, res, jac = _fit(evaluate, mask, T, extra, res, jac, loss,
                                  max_nfev=max_nfev, tol_sigma=round_tol_sigma,
                                  **fit_noise(point_sigma, point_weight))
        # each class's σ from its own residuals; the rejection threshold is in its units
        point_sigma, point_weight = class_noise(res, mask)
        new = np.abs(res) < reject_sigma * point_sigma
        changed = not np.array_equal(new, mask)
        mask = new
        logger.debug("round %d: sigma %s px, %d/%d inliers", rounds,
                     np.unique(np.round(point_sigma, 4)), int(new.sum()), all_points.n)
        if not changed:
            break
    # Final: plain weighted least squares of the inliers (weights of the last round), so that
    # its linearised covariance describes it.
    n_inliers = int(np.count_nonzero(mask))
    if n_inliers < 2 * n_params:
        raise DegenerateError(f"image '{observation.image}': only {n_inliers} edge points left "
                              f"after outlier rejection.")
    final_noise = fit_noise(point_sigma, point_weight) | {"f_scale": 1.0}
    T, extra, res_all, jac_all = _fit(evaluate, mask, T, extra, res, jac, "linear",
                                      max_nfev=max_nfev, tol_sigma=_FINAL_TOL_SIGMA,
                                      **final_noise)
    offset = float(extra[0]) if fit_edge_offset else offset0
    res, J = res_all[mask], jac_all[mask]
    dof = max(res.size - n_params, 1)
    sigma_ls = float(np.sqrt(np.sum(res ** 2) / dof))
    # The noise of each class as the final residuals show it (least-squares scale, the fit's
    # degrees of freedom shared out by points): the covariance of the weighted estimate is
    # the sandwich A⁻¹ B A⁻¹, A = Σ wᵢ JᵢJᵢᵀ, B = Σ wᵢ² σ_c² κ_c JᵢJᵢᵀ, which is A⁻¹ when
    # the weights are those levels.
    final = _class_noise(res_all, mask, bounds, contour_class, n_classes, 0.0,
                         account_correlation, dof_share=n_params / res.size, robust=False)
    final_sigma, final_inv_corr = final.per_point(point_class)
    fit_weight = ((1.0 if point_weight is None else point_weight) / point_sigma ** 2)[mask]
    noise_var = (final_sigma ** 2 / final_inv_corr)[mask]
    Jw = J * fit_weight[:, None]
    normal = J.T @ Jw
    try:
        cond = np.linalg.cond(normal)
        if not np.isfinite(cond) or cond > 1e14:
            raise np.linalg.LinAlgError
        normal_inv = np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        raise DegenerateError(f"image '{observation.image}': the edge points do not constrain the "
                              f"flange pose (singular normal equations).") from None
    meat = Jw.T @ (Jw * noise_var[:, None])
    cov = normal_inv @ meat @ normal_inv
    if not fit_edge_offset and edge_offset_std_px > 0:
        # the held offset's own uncertainty: the estimate moves by dθ/dδ = −A⁻¹ Σ wᵢ Jᵢ ∂rᵢ/∂δ
        # per pixel of it
        moved = -normal_inv @ (Jw.T @ common_column[mask])
        cov = cov + float(edge_offset_std_px) ** 2 * np.outer(moved, moved)
    cov = 0.5 * (cov + cov.T)
    masks = np.split(mask, bounds[1:-1])
    # pooled over all contours, as a single number for the checks that use one
    corr = final.pooled_correlation
    final_obs = observation.with_inliers(masks, sigma_px=sigma_ls)
    if hole_edge_offset:
        # the holes' own offset goes with their points, so that any later evaluation with the
        # common offset alone (edge_residuals, the joint calibration) reproduces this fit
        final_obs = replace(final_obs, contours=tuple(
            c if c.bright_inside else replace(c, extra_offset_px=c.extra_offset_px
                                              + extra[hole_at])
            for c in final_obs.contours))
    if tip_edge_offset:
        final_obs = replace(final_obs, contours=tuple(
            replace(c, tip_offset_px=c.tip_offset_px + extra[tip_at]) if c.tip is not None
            else c for c in final_obs.contours))
    return RefinedPose(flange2cam=T, cov6=cov[:6, :6],
                       edge_offset_px=offset if fit_edge_offset else float(init_edge_offset_px),
                       edge_offset_std_px=(float(np.sqrt(cov[6, 6])) if fit_edge_offset
                                           else float(edge_offset_std_px)),
                       rms_px=float(np.sqrt(np.mean(res ** 2))), sigma_px=sigma_ls,
                       observation=final_obs, n_points=all_points.n,
                       n_inliers=n_inliers, rounds=rounds, noise_correlation=corr,
                       contour_sigma_px=tuple(float(v) for v in final.sigma[contour_class]),
                       contour_noise_correlation=tuple(float(v) for v in
                                                       final.correlation[contour_class]),
                       hole_edge_offset_px=float(extra[hole_at]) if hole_edge_offset else 0.0,
                       hole_edge_offset_std_px=(float(np.sqrt(cov[6 + hole_at, 6 + hole_at]))
                                                if hole_edge_offset else 0.0),
                       tip_edge_offset_px=float(extra[tip_at]) if tip_edge_offset else 0.0,
                       tip_edge_offset_std_px=(float(np.sqrt(cov[6 + tip_at, 6 + tip_at]))
                                               if tip_edge_offset else 0.0))
