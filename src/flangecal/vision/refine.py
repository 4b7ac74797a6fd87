"""Maximum-likelihood flange pose from sub-pixel edge points of all contours of one image.

Minimises, over the 6-DoF pose ``flange2cam`` (left perturbation around the start) and a common
edge offset δ (px), the robust sum of squared pixel distances of every edge point to its
projected model circle (:func:`flangecal.vision.observation.edge_residuals`).  Outliers are
rejected iteratively at ``reject_sigma`` times a MAD scale; the final estimate is the plain
least-squares fit of the inliers, so its linearised covariance ``σ² (JᵀJ)⁻¹`` describes it —
inflated by the measured serial correlation of the residuals along each contour (neighbouring
edge points share noise through the blur and the edge filter; on rendered images the variance
factor is 3–4).

Convention
----------
``flange2cam`` maps flange-frame points (mm) into the OpenCV camera frame.  The covariance is
that of the left perturbation ``flange2cam_true = exp_pose(δ) @ flange2cam_est`` with
``δ = [rotation vector (rad), translation (mm)]`` in the camera frame, δ marginalised over the
edge offset.  Residuals and σ in pixels.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from ..errors import DegenerateError
from ..geometry.transforms import exp_pose
from .observation import FlangeObservation, PreparedEdges

logger = logging.getLogger(__name__)

#: 1.4826 · MAD is σ for Gaussian data.
MAD_TO_SIGMA = 1.4826
#: Relative tolerances of least_squares: the warm-up and rejection rounds only need to be close
#: (1e-6 of a 400 mm pose is 4e-4 mm, far below the noise); the final fit is converged tightly.
_ROUND_TOL = 1e-6
_FINAL_TOL = 1e-10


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


def _fit(prepared: PreparedEdges, start: np.ndarray, offset0: float, fit_offset: bool,
         loss: str, f_scale: float, max_nfev: int, tol: float = 1e-9) -> tuple[np.ndarray, float]:
    """One least-squares fit on the packed points; returns (flange2cam, offset)."""

    def unpack(x):
        return exp_pose(x[:6]) @ start, (x[6] if fit_offset else offset0)

    cache: dict = {}

    def evaluate(x):
        # least_squares asks for fun and jac at the same x: compute both once
        key = x.tobytes()
        if cache.get("key") != key:
            T, off = unpack(x)
            res, J6 = prepared.residuals_and_jacobian(T, off)
            if fit_offset:
                J6 = np.hstack([J6, -prepared.offset_weight[:, None]])
            cache.update(key=key, res=res, jac=J6)
        return cache["res"], cache["jac"]

    def fun(x):
        res = evaluate(x)[0]
        return res if loss == "linear" else _robust_residuals(res, loss, f_scale)[0]

    def jac(x):
        # d/dx of exp(x) @ start ≈ the left perturbation at the current iterate (x stays small;
        # the SO(3) left-Jacobian factor only changes the convergence rate, not the optimum)
        res, J = evaluate(x)
        if loss == "linear":
            return J
        return _robust_residuals(res, loss, f_scale)[1][:, None] * J

    x0 = np.zeros(7 if fit_offset else 6)
    if fit_offset:
        x0[6] = offset0
    # MINPACK's Levenberg–Marquardt on the residuals mapped so that their squares are the
    # robust loss: the same objective as scipy's robust "trf", at a fraction of its per-call
    # overhead (the fits are small: 7 parameters, a few thousand points)
    sol = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac",
                        max_nfev=max_nfev, xtol=tol, ftol=tol, gtol=tol)
    T, off = unpack(sol.x)
    return T, float(off)


def refine_flange_pose(observation: FlangeObservation, init_flange2cam, *,
                       init_edge_offset_px: float = 0.0, fit_edge_offset: bool = True,
                       loss: str = "huber", huber_k: float = 1.5, reject_sigma: float = 3.5,
                       max_rounds: int = 6, min_sigma_px: float = 0.01, max_nfev: int = 30,
                       max_warmup: int = 6, account_correlation: bool = True) -> RefinedPose:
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
        Robust loss of the rejection rounds (scipy's ``least_squares``), scale ``huber_k · σ``.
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
    start = np.asarray(init_flange2cam, dtype=np.float64).copy()
    n_params = 7 if fit_edge_offset else 6
    masks = [c.inliers.copy() for c in observation.contours]
    all_points = PreparedEdges(observation, inliers_only=False)
    if all_points.n < 2 * n_params:
        raise DegenerateError(f"image '{observation.image}': {all_points.n} edge points, expected "
                              f"at least {2 * n_params} for a pose fit.")
    offset = float(init_edge_offset_px)
    T = start
    # Graduated warm-up: Cauchy fits (redescending influence, so a one-sided cluster such as
    # the side wall's silhouette cannot drag the pose) at the MAD scale of the current residuals,
    # re-estimated after each fit until it stops shrinking.  The start's own model error
    # inflates the first scale; a Huber fit at that scale would be nearly least squares.
    start_mask = np.concatenate(masks)
    prepared = PreparedEdges(observation.with_inliers(masks))
    sigma = max(robust_sigma(all_points.residuals(T, offset)[start_mask]), min_sigma_px)
    for _ in range(max_warmup):
        T_new, off_new = _fit(prepared, T, offset, fit_edge_offset, "cauchy", sigma, max_nfev,
                              _ROUND_TOL)
        sigma_new = max(robust_sigma(prepared.residuals(T_new, off_new)), min_sigma_px)
        if not sigma_new < sigma:
            break
        T, offset, shrink = T_new, off_new, sigma_new / sigma
        sigma = sigma_new
        if shrink > 0.9:
            break
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        current = observation.with_inliers(masks)
        prepared = PreparedEdges(current)
        if prepared.n < 2 * n_params:
            raise DegenerateError(f"image '{observation.image}': only {prepared.n} edge points "
                                  f"left after outlier rejection.")
        T, offset = _fit(prepared, T, offset, fit_edge_offset, loss, huber_k * sigma, max_nfev,
                         _ROUND_TOL)
        r_all = all_points.residuals(T, offset)
        inl = np.concatenate(masks)
        sigma = max(robust_sigma(r_all[inl]) if inl.any() else robust_sigma(r_all), min_sigma_px)
        new = np.abs(r_all) < reject_sigma * sigma
        new_masks = np.split(new, np.cumsum(all_points.counts)[:-1])
        changed = any(np.any(a != b) for a, b in zip(new_masks, masks))
        masks = [m.copy() for m in new_masks]
        logger.debug("round %d: sigma %.4f px, %d/%d inliers", rounds, sigma, int(new.sum()),
                     all_points.n)
        if not changed:
            break
    # Final: plain least squares of the inliers, so that σ²(JᵀJ)⁻¹ is its covariance.
    current = observation.with_inliers(masks)
    prepared = PreparedEdges(current)
    if prepared.n < 2 * n_params:
        raise DegenerateError(f"image '{observation.image}': only {prepared.n} edge points left "
                              f"after outlier rejection.")
    T, offset = _fit(prepared, T, offset, fit_edge_offset, "linear", 1.0, max_nfev, _FINAL_TOL)
    res, J6 = prepared.residuals_and_jacobian(T, offset)
    J = np.hstack([J6, -prepared.offset_weight[:, None]]) if fit_edge_offset else J6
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
    # neighbouring edge points share noise (blur, edge filter): inflate for the correlation
    per_contour = np.split(res, np.cumsum(prepared.counts)[:-1])
    corr = noise_correlation_factor(per_contour) if account_correlation else 1.0
    cov = corr * 0.5 * (cov + cov.T)
    final_obs = current.with_inliers(masks, sigma_px=sigma_ls)
    return RefinedPose(flange2cam=T, cov6=cov[:6, :6],
                       edge_offset_px=offset if fit_edge_offset else float(init_edge_offset_px),
                       edge_offset_std_px=float(np.sqrt(cov[6, 6])) if fit_edge_offset else 0.0,
                       rms_px=float(np.sqrt(np.mean(res ** 2))), sigma_px=sigma_ls,
                       observation=final_obs, n_points=all_points.n,
                       n_inliers=int(prepared.n), rounds=rounds, noise_correlation=corr)
