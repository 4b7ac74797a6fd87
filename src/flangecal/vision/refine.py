"""Maximum-likelihood flange pose from sub-pixel edge points of all contours of one image.

Minimises, over the 6-DoF pose ``flange2cam`` (left perturbation around the start) and a common
edge offset δ (px), the robust sum of squared pixel distances of every edge point to its
projected model circle (:func:`flangecal.vision.observation.edge_residuals`).  Outliers are
rejected iteratively at ``reject_sigma`` times a MAD scale; the final estimate is the plain
least-squares fit of the inliers, so its linearised covariance ``σ² (JᵀJ)⁻¹`` describes it —
inflated by the measured serial correlation of the residuals along each contour (neighbouring
edge points share noise through the blur and the edge filter; on rendered images the variance
factor is 3–4).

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
from dataclasses import dataclass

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
        Common edge shift towards the dark side (px); 0 when not fitted.
    edge_offset_std_px : float
        Its 1σ (px); 0 when not fitted.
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
        neighbours share noise); 1 for independent noise.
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
    num, den = 0.0, 0
    for r in residuals_by_contour:
        r = np.asarray(r, dtype=np.float64)
        n = r.size
        if n < 8:
            continue
        r = r - r.mean()
        var = float(np.mean(r * r))
        if var <= 0:
            continue
        total = 0.0
        for k in range(1, min(max_lag, n // 4) + 1):
            rho = float(np.mean(r[:-k] * r[k:])) / var
            if rho <= 0:
                break
            total += rho
        num += n * (1.0 + 2.0 * total)
        den += n
    return max(num / den, 1.0) if den else 1.0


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


def _objective(res: np.ndarray, jac: np.ndarray, mask: np.ndarray, loss: str, f_scale: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust cost terms on the rows of ``mask``: mapped residuals ``z`` (M,) with ``½ Σ z²``
    the cost (scipy's loss convention, scale ``f_scale``), their Jacobian ``dz/dr · J`` (M, p)
    and the IRLS-weighted Jacobian ``√ρ'(s) · J`` (M, p).  Both Jacobians give the cost's
    gradient ``Σ ρ'(s) r J``; their ``JᵀJ`` are two models of its Hessian (the first is the
    faster near the optimum, the second majorises the cost of a concave loss)."""
    r, J = res[mask], jac[mask]
    if loss == "linear":
        return r, J, J
    z, dz = _robust_residuals(r, loss, f_scale)
    # ρ'(s) = z dz / r (1 at r = 0)
    safe_r = np.where(r == 0, 1.0, r)
    weight = np.where(r == 0, 1.0, z * dz / safe_r)
    return z, J * dz[:, None], J * np.sqrt(weight)[:, None]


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
         tol_sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
    """
    n_par = jac.shape[1]
    z, Jz, Jw = _objective(res, jac, mask, loss, f_scale)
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
        z_new, Jz_new, Jw_new = _objective(res_new, jac_new, mask, loss, f_scale)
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


def refine_flange_pose(observation: FlangeObservation, init_flange2cam, *,
                       init_edge_offset_px: float = 0.0, fit_edge_offset: bool = True,
                       loss: str = "huber", huber_k: float = 1.5, reject_sigma: float = 3.5,
                       max_rounds: int = 6, min_sigma_px: float = 0.01, max_nfev: int = 30,
                       max_warmup: int = 6, account_correlation: bool = True,
                       round_tol_sigma: float = _ROUND_TOL_SIGMA) -> RefinedPose:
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
        Estimate the common edge offset δ with the pose.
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

    Returns
    -------
    RefinedPose

    Raises
    ------
    DegenerateError
        Fewer than 12 edge points, or the normal equations are singular.

    Convention
    ----------
    See the module docstring: ``flange2cam`` maps flange-frame mm to the camera frame; ``cov6``
    is the camera-frame left-perturbation covariance ``[rotvec rad, mm]``.
    """
    n_params = 7 if fit_edge_offset else 6
    # One packing of all points serves every fit: each fit works on the rows of its inlier
    # mask, and its last evaluation (all points, at its result) gives the residuals for the
    # next rejection step and the start of the next fit, so no pose is evaluated twice.
    all_points = PreparedEdges(observation, inliers_only=False)
    if all_points.n < 2 * n_params:
        raise DegenerateError(f"image '{observation.image}': {all_points.n} edge points, expected "
                              f"at least {2 * n_params} for a pose fit.")
    offset_column = -all_points.offset_weight[:, None]

    offset0 = float(init_edge_offset_px)

    def evaluate(T, extra):
        # extra: [edge offset] when it is fitted, else empty (the offset stays at its start)
        res, J6 = all_points.residuals_and_jacobian(T, extra[0] if fit_edge_offset else offset0)
        return res, (np.hstack([J6, offset_column]) if fit_edge_offset else J6)

    extra = np.array([offset0]) if fit_edge_offset else np.empty(0)
    T = np.asarray(init_flange2cam, dtype=np.float64).copy()
    res, jac = evaluate(T, extra)
    mask = np.concatenate([c.inliers for c in observation.contours])
    # Graduated warm-up: Cauchy fits (redescending influence, so a one-sided cluster such as
    # the side wall's silhouette cannot drag the pose) at the MAD scale of the current residuals,
    # re-estimated after each fit until it stops shrinking.  The start's own model error
    # inflates the first scale; a Huber fit at that scale would be nearly least squares.
    sigma = max(robust_sigma(res[mask]), min_sigma_px)
    for _ in range(max_warmup):
        fit = _fit(evaluate, mask, T, extra, res, jac, "cauchy", sigma, max_nfev,
                   _WARMUP_TOL_SIGMA)
        sigma_new = max(robust_sigma(fit[2][mask]), min_sigma_px)
        if not sigma_new < sigma:
            break
        (T, extra, res, jac), shrink = fit, sigma_new / sigma
        sigma = sigma_new
        if shrink > 0.9:
            break
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        if np.count_nonzero(mask) < 2 * n_params:
            raise DegenerateError(f"image '{observation.image}': only {np.count_nonzero(mask)} "
                                  f"edge points left after outlier rejection.")
        T, extra, res, jac = _fit(evaluate, mask, T, extra, res, jac, loss, huber_k * sigma,
                                  max_nfev, round_tol_sigma)
        sigma = max(robust_sigma(res[mask]) if mask.any() else robust_sigma(res), min_sigma_px)
        new = np.abs(res) < reject_sigma * sigma
        changed = not np.array_equal(new, mask)
        mask = new
        logger.debug("round %d: sigma %.4f px, %d/%d inliers", rounds, sigma, int(new.sum()),
                     all_points.n)
        if not changed:
            break
    # Final: plain least squares of the inliers, so that σ²(JᵀJ)⁻¹ is its covariance.
    n_inliers = int(np.count_nonzero(mask))
    if n_inliers < 2 * n_params:
        raise DegenerateError(f"image '{observation.image}': only {n_inliers} edge points left "
                              f"after outlier rejection.")
    T, extra, res_all, jac_all = _fit(evaluate, mask, T, extra, res, jac, "linear", 1.0,
                                      max_nfev, _FINAL_TOL_SIGMA)
    offset = float(extra[0]) if fit_edge_offset else offset0
    res, J = res_all[mask], jac_all[mask]
    dof = max(res.size - n_params, 1)
    sigma_ls = float(np.sqrt(np.sum(res ** 2) / dof))
    normal = J.T @ J
    try:
        cond = np.linalg.cond(normal)
        if not np.isfinite(cond) or cond > 1e14:
            raise np.linalg.LinAlgError
        cov = sigma_ls ** 2 * np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        raise DegenerateError(f"image '{observation.image}': the edge points do not constrain the "
                              f"flange pose (singular normal equations).") from None
    masks = np.split(mask, np.cumsum(all_points.counts)[:-1])
    counts = [int(np.count_nonzero(m)) for m in masks]
    # neighbouring edge points share noise (blur, edge filter): inflate for the correlation
    per_contour = np.split(res, np.cumsum(counts)[:-1])
    corr = noise_correlation_factor(per_contour) if account_correlation else 1.0
    cov = corr * 0.5 * (cov + cov.T)
    final_obs = observation.with_inliers(masks, sigma_px=sigma_ls)
    return RefinedPose(flange2cam=T, cov6=cov[:6, :6],
                       edge_offset_px=offset if fit_edge_offset else float(init_edge_offset_px),
                       edge_offset_std_px=float(np.sqrt(cov[6, 6])) if fit_edge_offset else 0.0,
                       rms_px=float(np.sqrt(np.mean(res ** 2))), sigma_px=sigma_ls,
                       observation=final_obs, n_points=all_points.n,
                       n_inliers=n_inliers, rounds=rounds, noise_correlation=corr)
