"""A robot's ``base2tracker`` from laser-tracker measurements of an SMR on its flange.

Two estimators:

- :func:`single_axis` — the paper's method (Wei et al. 2011, §2.3): circles of single-joint
  sweeps; their normals are the joint axes (rotation), their centres and radii with the joint
  readings and the kinematic model give the translation and the SMR offset.
- :func:`point_registration` — the default: every measurement
  ``p_tracker = base2tracker @ flange2base(q) @ smr_in_flange`` in one weighted least-squares
  (maximum-likelihood) fit of ``base2tracker`` and ``smr_in_flange``, with per-point covariance
  ``σ_t(d)² I + R J_q Σ_q J_qᵀ Rᵀ`` (tracker noise plus joint-reading noise through the
  kinematics).

Convention
----------
``base2tracker`` maps base coordinates into the tracker frame (mm). Its covariance is 6×6 over
the left perturbation ``[rotation vector (rad), translation (mm)]`` in the tracker frame
(``base2tracker_true = exp(δ) @ base2tracker``). ``smr_in_flange`` is the SMR centre in the flange
frame (mm). Joint readings are degrees.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..errors import DegenerateError, InputError
from ..geometry.circle3d import Circle3D, fit_circle_3d
from ..geometry.transforms import (exp_pose, log_pose, orthonormalize, pose_std,
                                   transform_from)
from ..robots.kinematics import KinematicModel
from .noise import TrackerNoise
from .tracker_io import TrackerData

log = logging.getLogger(__name__)

METHODS = ("points", "single-axis")
FORMAT = "flangecal.tracker/1"


@dataclass(frozen=True, eq=False)
class SweepCircle:
    """The circle fitted to one single-joint sweep (tracker frame)."""

    sweep: str
    joint: int
    circle: Circle3D
    index: np.ndarray

    def to_dict(self) -> dict:
        d = {"sweep": self.sweep, "joint": self.joint}
        d.update(self.circle.to_dict())
        return d


@dataclass(frozen=True, eq=False)
class TrackerResult:
    """A robot's ``base2tracker`` with its uncertainty (see the module Convention).

    Attributes
    ----------
    base2tracker : ndarray, shape (4, 4)
    cov : ndarray, shape (6, 6)
        Left-perturbation covariance of ``base2tracker`` (rad, mm), linearised.
    smr_in_flange : ndarray, shape (3,)
    smr_cov : ndarray, shape (3, 3)
        Zero when the offset was given (held fixed).
    cross_cov : ndarray, shape (6, 3)
        Covariance between the pose perturbation and the SMR offset.
    method : str
    circles : tuple of SweepCircle
    residuals : ndarray, shape (N, 3)
        Measured minus predicted SMR positions (tracker frame, mm).
    chi2_per_dof : float
        Weighted residual sum of squares per degree of freedom (≈ 1 when the noise model fits).
    warnings : tuple of str
    source : str
        Where the measurements came from (the tracker file), for messages.
    """

    base2tracker: np.ndarray
    cov: np.ndarray
    smr_in_flange: np.ndarray
    smr_cov: np.ndarray
    cross_cov: np.ndarray
    method: str
    circles: tuple
    residuals: np.ndarray
    chi2_per_dof: float
    smr_fixed: bool = False
    warnings: tuple = field(default=())
    source: str = "tracker data"

    @property
    def rms_mm(self) -> float:
        """RMS Euclidean residual of all points (mm)."""
        return float(np.sqrt(np.mean(np.sum(self.residuals ** 2, axis=1))))

    @property
    def std(self) -> dict:
        s = pose_std(self.base2tracker, self.cov)
        s["smr_mm"] = float(np.sqrt(np.trace(self.smr_cov)))
        s["smr_mm_xyz"] = np.sqrt(np.clip(np.diag(self.smr_cov), 0, None)).tolist()
        s["source"] = "linearised covariance"
        return s

    def to_document(self) -> dict:
        """The ``flangecal.tracker/1`` JSON document (formats.md), with extra keys."""
        return {"format": FORMAT,
                "base2tracker": self.base2tracker.tolist(),
                "smr_in_flange": self.smr_in_flange.tolist(),
                "method": self.method,
                "circles": [c.to_dict() for c in self.circles],
                "rms_mm": self.rms_mm,
                "std": self.std,
                "cov": {"base2tracker": self.cov.tolist(), "smr_in_flange": self.smr_cov.tolist(),
                        "convention": "left perturbation [rotvec rad, translation mm] in the "
                                      "tracker frame"},
                "smr_fixed": self.smr_fixed,
                "chi2_per_dof": self.chi2_per_dof,
                "n_points": int(len(self.residuals)),
                "warnings": list(self.warnings)}


# --------------------------------------------------------------------------------------------
#: Fewest single-joint sweeps the point-based estimate accepts (general poses: any number).
MIN_SWEEPS_POINTS = 3

def _check_joint_columns(data: TrackerData, model: KinematicModel | None) -> None:
    if model is not None and data.q is not None and data.q.shape[1] != model.n_joints:
        raise InputError(f"{data.source}: {data.q.shape[1]} joint columns but kinematic model "
                         f"'{model.name}' has {model.n_joints} joints.")


def _flange_poses(data: TrackerData, model: KinematicModel | None) -> np.ndarray:
    if model is not None and data.q is not None:
        _check_joint_columns(data, model)
        return model.flange2base(data.q)
    if data.flange2base is not None:
        return data.flange2base
    if data.q is not None:
        raise InputError(f"{data.source} has joint readings only; give a kinematic model "
                         f"(--kinematics FILE|PRESET) or flange pose columns f_*.")
    raise InputError(f"{data.source}: no robot readings.")


def _point_sigmas(data: TrackerData, model: KinematicModel | None, noise: TrackerNoise,
                  smr_guess) -> np.ndarray:
    """Isotropic 1σ per point: tracker noise plus the mean joint-noise effect (circle weights)."""
    s = noise.sigma(data.points)
    if model is not None and data.q is not None and noise.joint_deg > 0:
        J = model.point_jacobian(data.q, smr_guess)
        s = np.sqrt(s ** 2 + noise.joint_deg ** 2 * np.sum(J ** 2, axis=(1, 2)) / 3.0)
    return s


def fit_sweep_circles(data: TrackerData, noise: TrackerNoise | None = None,
                      model: KinematicModel | None = None) -> tuple[list[SweepCircle], list[str]]:
    """Fit a 3-D circle to each single-joint sweep (rows with ``joint`` 1–6).

    Returns the circles and the warnings; a sweep that cannot define a circle raises
    :class:`DegenerateError` naming it.
    """
    noise = noise or TrackerNoise()
    _check_joint_columns(data, model)  # before the model sees the readings
    sig = _point_sigmas(data, model, noise, np.zeros(3))
    circles, warnings = [], []
    for label, joint, idx in data.sweeps():
        if joint == 0:
            continue
        circle, w = fit_circle_3d(data.points[idx], sig[idx],
                                  label=f"{data.source}: sweep '{label}' (joint {joint})")
        circles.append(SweepCircle(label, joint, circle, idx))
        warnings += w
    return circles, warnings


# --------------------------------------------------------------------------------------------
# the paper's single-axis method
@dataclass(frozen=True)
class _AxisObs:
    """A sweep's axis and the flange pose at the sweep's mean reading (base frame)."""

    label: str
    axis: np.ndarray      # unit direction, base
    point: np.ndarray     # a point on the axis, base
    F: np.ndarray         # flange2base rotation at the reference reading
    f: np.ndarray         # flange2base translation


def _axis_observations(data: TrackerData, circles: list[SweepCircle], model: KinematicModel):
    obs = []
    for sc in circles:
        q_sweep = data.q[sc.index]
        q_ref = q_sweep.mean(axis=0)
        tw = model.reading_twists(q_ref)[sc.joint - 1]
        w, v = tw[:3], tw[3:]
        if abs(np.linalg.norm(w) - 1.0) > 1e-6:
            raise DegenerateError(f"{data.source}: sweep '{sc.sweep}' moves reading q{sc.joint}, "
                                  f"which is not a pure rotation in model '{model.name}'; the "
                                  f"single-axis method needs rotary sweeps (joints 1, 3, 4).")
        point = np.cross(w, v)  # foot of the axis nearest the base origin (v = o × w)
        # Orient: the fitted normal follows the point order; readings may decrease.
        slope = np.polyfit(np.arange(len(q_sweep)), q_sweep[:, sc.joint - 1], 1)[0]
        if abs(slope) < 1e-9:
            raise DegenerateError(f"{data.source}: sweep '{sc.sweep}' does not change reading "
                                  f"q{sc.joint}.")
        axis = w if slope > 0 else -w
        T = model.flange2base(q_ref)
        obs.append(_AxisObs(sc.sweep, axis, point, T[:3, :3], T[:3, 3]))
    return obs


def _solve_single_axis(normals, centers, radii, weights_n, center_info, radius_info, obs,
                       smr_fixed, smr_init):
    """Rotation by weighted Wahba on normal/axis pairs; then (t, s) by weighted LS on the
    centres (linear) and radii (nonlinear)."""
    B = sum(wn * np.outer(n, o.axis) for wn, n, o in zip(weights_n, normals, obs))
    U, _, Vt = np.linalg.svd(B)
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt

    def residuals(t, s):
        res, Jt, Js = [], [], []
        for o, c, r, Lc, lr in zip(obs, centers, radii, center_info, radius_info):
            a = o.axis
            x = o.F @ s + o.f - o.point                  # SMR relative to the axis point (base)
            axial = a @ x
            c_pred = R @ (o.point + a * axial) + t
            res.append(Lc @ (c - c_pred))
            Jt.append(-Lc)
            Js.append(-Lc @ R @ np.outer(a, a) @ o.F)
            perp = x - a * axial
            rho = np.linalg.norm(perp)
            res.append(np.atleast_1d(lr * (r - rho)))
            Jt.append(np.zeros((1, 3)))
            Js.append((-lr * (perp / max(rho, 1e-12)) @ o.F)[None, :])
        return np.concatenate(res), np.vstack(Jt), np.vstack(Js)

    s = np.array(smr_init, float) if smr_init is not None else np.zeros(3)
    t = np.zeros(3)
    # Stage 1: the centres alone are linear in (t, s): one exact least-squares step on them
    # (rows 0-2 of each circle's 4 rows); the radii then refine it (Gauss-Newton, stage 2).
    res, Jt, Js = residuals(t, s)
    centre_rows = np.concatenate([np.arange(4 * k, 4 * k + 3) for k in range(len(obs))])
    J = Jt if smr_fixed else np.hstack([Jt, Js])
    step, *_ = np.linalg.lstsq(J[centre_rows], -res[centre_rows], rcond=None)
    t = t + step[:3]
    if not smr_fixed:
        s = s + step[3:]
    cost = np.sum(residuals(t, s)[0] ** 2)
    for it in range(50):
        res, Jt, Js = residuals(t, s)
        J = Jt if smr_fixed else np.hstack([Jt, Js])
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        if np.abs(step).max() < 1e-10:
            break
        for _ in range(30):
            t_new = t + step[:3]
            s_new = s if smr_fixed else s + step[3:]
            cost_new = np.sum(residuals(t_new, s_new)[0] ** 2)
            if cost_new <= cost:
                break
            step = step / 2
        else:
            break  # no descent left: converged to rounding
        decrease = cost - cost_new
        t, s, cost = t_new, s_new, cost_new
        if decrease <= 1e-14 * (1 + cost):
            break
    res, Jt, Js = residuals(t, s)
    J = Jt if smr_fixed else np.hstack([Jt, Js])
    return R, t, s, J


def single_axis(data: TrackerData, model: KinematicModel, noise: TrackerNoise | None = None,
                smr_in_flange=None, circles: list[SweepCircle] | None = None,
                warnings: list[str] | None = None, with_covariance: bool = True) -> TrackerResult:
    """The paper's single-axis estimate of ``base2tracker`` (and the SMR offset).

    Parameters
    ----------
    data : TrackerData
        Needs joint readings and single-joint sweeps: joint 1 and at least two other rotary
        joints (the paper: 1, 3 and 4).
    model : KinematicModel
    noise : TrackerNoise, optional
    smr_in_flange : array_like, shape (3,), optional
        Known SMR offset (mm, flange frame), held fixed; estimated when omitted.
    with_covariance : bool
        False skips the covariance propagation (zeros), e.g. for a starting point.

    Returns
    -------
    TrackerResult
        ``method == "single-axis"``; covariance by linear propagation of the circle
        covariances through the solution.

    Convention
    ----------
    See the module docstring.
    """
    noise = noise or TrackerNoise()
    if model is None or data.q is None:
        raise InputError(f"{data.source}: the single-axis method needs joint readings q1..q6 and "
                         f"a kinematic model.")
    warnings = list(warnings or [])
    if circles is None:
        circles, w = fit_sweep_circles(data, noise, model)
        warnings += w
    joints = sorted({c.joint for c in circles})
    labels = ", ".join(f"'{c.sweep}' (joint {c.joint})" for c in circles) or "none"
    if 1 not in joints or len(circles) < 3:
        raise DegenerateError(
            f"{data.source}: too few sweeps for the single-axis method: found {labels}; it needs "
            f"a joint-1 sweep and sweeps of two more rotary joints (the paper uses 1, 3 and 4).")
    obs = _axis_observations(data, circles, model)
    normals = [c.circle.normal for c in circles]
    centers = [c.circle.center for c in circles]
    radii = [c.circle.radius for c in circles]
    weights_n = [1.0 / max(np.trace(c.circle.cov[3:5, 3:5]) / 2, 1e-30) for c in circles]
    center_info = [np.linalg.cholesky(np.linalg.inv(c.circle.cov[:3, :3])).T for c in circles]
    radius_info = [1.0 / max(np.sqrt(c.circle.cov[5, 5]), 1e-15) for c in circles]
    axes = np.array([o.axis for o in obs])
    if np.linalg.matrix_rank(axes, tol=1e-3) < 2:
        raise DegenerateError(f"{data.source}: the swept joint axes ({labels}) are all parallel; "
                              f"the rotation about them is undetermined.")
    smr_fixed = smr_in_flange is not None
    smr0 = None if smr_in_flange is None else np.asarray(smr_in_flange, float)

    R, t, s, J = _solve_single_axis(normals, centers, radii, weights_n, center_info,
                                    radius_info, obs, smr_fixed, smr0)
    if np.linalg.matrix_rank(J, tol=1e-9 * np.abs(J).max()) < J.shape[1]:
        raise DegenerateError(f"{data.source}: the sweeps {labels} do not determine the "
                              f"translation and the SMR offset (singular single-axis system).")
    base2tracker = transform_from(R, t)

    # Linear propagation of the circle covariances through the whole solution.
    def solve_perturbed(k, delta):
        n_, c_, r_ = list(normals), list(centers), list(radii)
        circ = circles[k].circle
        c_[k] = centers[k] + delta[:3]
        nn = normals[k] + circ.basis @ delta[3:5]
        n_[k] = nn / np.linalg.norm(nn)
        r_[k] = radii[k] + delta[5]
        R2, t2, s2, _ = _solve_single_axis(n_, c_, r_, weights_n, center_info, radius_info, obs,
                                           smr_fixed, s)
        return np.concatenate([log_pose(transform_from(R2, t2), base2tracker), s2 - s])

    cov_full = np.zeros((9, 9))
    for k, c in enumerate(circles if with_covariance else []):
        Jk = np.zeros((9, 6))
        steps = [1e-4, 1e-4, 1e-4, 1e-7, 1e-7, 1e-4]
        for m in range(6):
            d = np.zeros(6)
            d[m] = steps[m]
            Jk[:, m] = (solve_perturbed(k, d) - solve_perturbed(k, -d)) / (2 * steps[m])
        cov_full += Jk @ c.circle.cov @ Jk.T
    if smr_fixed:
        cov_full[6:, :] = 0
        cov_full[:, 6:] = 0
    residuals = data.points - _predict(base2tracker, model.flange2base(data.q), s)
    sig = noise.sigma(data.points)
    chi2 = float(np.sum((residuals / sig[:, None]) ** 2) / max(3 * len(data) - 9, 1))
    return TrackerResult(base2tracker, cov_full[:6, :6], s, cov_full[6:, 6:], cov_full[:6, 6:],
                         "single-axis", tuple(circles), residuals, chi2, smr_fixed,
                         tuple(warnings), data.source)


def _skew_rows(P):
    """Cross-product matrices (N, 3, 3) of the rows of ``P`` (N, 3)."""
    S = np.zeros((len(P), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -P[:, 2], P[:, 1]
    S[:, 1, 0], S[:, 1, 2] = P[:, 2], -P[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -P[:, 1], P[:, 0]
    return S


def _predict(base2tracker, flange2base, smr):
    x = flange2base[:, :3, :3] @ smr + flange2base[:, :3, 3]
    return x @ base2tracker[:3, :3].T + base2tracker[:3, 3]


# --------------------------------------------------------------------------------------------
# point-based maximum-likelihood registration
def _kabsch(X, Y, w):
    """R, t minimising Σ w |Y - (R X + t)|²."""
    w = w / w.sum()
    mx, my = w @ X, w @ Y
    H = (X - mx).T @ ((Y - my) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, my - R @ mx


def closed_form_init(points, flange2base, weights, smr_in_flange=None, iterations=50):
    """Alternating closed-form start: Kabsch for ``base2tracker`` given the SMR offset, linear
    least squares for the offset given the pose (starts from a zero offset)."""
    F, f = flange2base[:, :3, :3], flange2base[:, :3, 3]
    s = np.zeros(3) if smr_in_flange is None else np.asarray(smr_in_flange, float)
    R, t = np.eye(3), np.zeros(3)
    for _ in range(iterations):
        X = np.einsum("nij,j->ni", F, s) + f
        R, t = _kabsch(X, points, weights)
        if smr_in_flange is not None:
            break
        # p - R f - t = R F s  →  F^T R^T (p - t) - f = s per point (exact for each), averaged
        local = np.einsum("nji,nj->ni", F, (points - t) @ R - f)
        s_new = (weights[:, None] * local).sum(axis=0) / weights.sum()
        if np.linalg.norm(s_new - s) < 1e-9:
            s = s_new
            break
        s = s_new
    return transform_from(R, t), s


def point_registration(data: TrackerData, model: KinematicModel | None = None,
                       noise: TrackerNoise | None = None, smr_in_flange=None,
                       init: tuple[np.ndarray, np.ndarray] | None = None,
                       circles: list[SweepCircle] | None = None,
                       warnings: list[str] | None = None,
                       max_iter: int = 30) -> TrackerResult:
    """Maximum-likelihood ``base2tracker`` and SMR offset from every measurement.

    Model: ``p_i = base2tracker @ flange2base(q_i) @ smr_in_flange + e_i`` with
    ``cov(e_i) = σ_t(d_i)² I + R J_i Σ_q J_iᵀ Rᵀ`` (``J_i`` = d(SMR in base)/d(readings);
    only with joint readings and a kinematic model). Solved by Gauss-Newton on the left
    perturbation, the per-point covariances re-evaluated each iteration.

    Parameters
    ----------
    data : TrackerData
        Joint readings (with ``model``) or flange pose readings ``f_*`` (without).
    model : KinematicModel, optional
    noise : TrackerNoise, optional
    smr_in_flange : array_like, shape (3,), optional
        Known SMR offset (mm), held fixed.
    init : (base2tracker, smr_in_flange), optional
        Starting point; default: :func:`closed_form_init`.

    Returns
    -------
    TrackerResult
        ``method == "points"``; covariance = inverse Fisher information (linearised).
    """
    noise = noise or TrackerNoise()
    warnings = list(warnings or [])
    if circles is None:
        circles, w = fit_sweep_circles(data, noise, model)
        warnings += w
    use_model = model is not None and data.q is not None
    T_f = _flange_poses(data, model)
    F, f = T_f[:, :3, :3], T_f[:, :3, 3]
    P = data.points
    N = len(P)
    smr_fixed = smr_in_flange is not None
    n_par = 6 if smr_fixed else 9
    sweeps = data.sweeps()
    labels = ", ".join(f"'{s}' (joint {j})" for s, j, _ in sweeps)
    if sweeps and all(j > 0 for _, j, _ in sweeps) and len(sweeps) < MIN_SWEEPS_POINTS:
        # Two single-joint circles can pin the fit down, but leave nothing to check the model
        # or the SMR mounting against; the paper sweeps three joints (1, 3, 4).
        raise DegenerateError(f"{data.source}: too few sweeps for the point-based estimate: "
                              f"found {labels}; it needs at least {MIN_SWEEPS_POINTS} "
                              f"single-joint sweeps (the paper's joints 1, 3 and 4) or general "
                              f"poses (empty joint column).")
    if 3 * N <= n_par:
        raise DegenerateError(f"{data.source}: {N} points are too few to determine base2tracker"
                              f"{'' if smr_fixed else ' and the SMR offset'}.")
    sig_t = noise.sigma(P)
    if init is None:
        T, s = closed_form_init(P, T_f, 1.0 / sig_t ** 2, smr_in_flange)
    else:
        T, s = np.array(init[0], float), np.array(init[1], float)
    if smr_fixed:
        s = np.asarray(smr_in_flange, float)

    def whiteners(T, s):
        cov = np.broadcast_to(np.eye(3), (N, 3, 3)) * (sig_t ** 2)[:, None, None]
        if use_model and noise.joint_deg > 0:
            Jq = np.einsum("ij,njk->nik", T[:3, :3], model.point_jacobian(data.q, s))
            cov = cov + noise.joint_deg ** 2 * Jq @ np.swapaxes(Jq, 1, 2)
        # L with L^T L = cov^-1: whitened residual L e has identity covariance.
        return np.linalg.cholesky(np.linalg.inv(cov)).transpose(0, 2, 1)

    def system(T, s, L):
        x = np.einsum("nij,j->ni", F, s) + f
        pred = x @ T[:3, :3].T + T[:3, 3]
        e = P - pred
        # d pred / d[ω, v, s] = [-[pred]×, I, R F]
        Jp = np.zeros((N, 3, 9))
        Jp[:, :, :3] = -_skew_rows(pred)
        Jp[:, :, 3:6] = np.eye(3)
        Jp[:, :, 6:] = np.einsum("ij,njk->nik", T[:3, :3], F)
        Jp = Jp[:, :, :n_par]
        r = np.einsum("nij,nj->ni", L, e).reshape(-1)
        A = np.einsum("nij,njk->nik", L, Jp).reshape(-1, n_par)
        return r, A, e

    L = whiteners(T, s)
    r, A, e = system(T, s, L)
    cost = r @ r
    for it in range(max_iter):
        step, *_ = np.linalg.lstsq(A, r, rcond=None)
        T_new = exp_pose(step[:6]) @ T
        s_new = s if smr_fixed else s + step[6:]
        L_new = whiteners(T_new, s_new)
        r_new, A_new, e_new = system(T_new, s_new, L_new)
        cost_new = r_new @ r_new
        if cost_new > cost * (1 + 1e-9) and it > 0:
            # a Gauss-Newton step that does not descend: halve it
            for _ in range(20):
                step = step / 2
                T_new = exp_pose(step[:6]) @ T
                s_new = s if smr_fixed else s + step[6:]
                L_new = whiteners(T_new, s_new)
                r_new, A_new, e_new = system(T_new, s_new, L_new)
                cost_new = r_new @ r_new
                if cost_new <= cost:
                    break
        T, s, L, r, A, e, cost = T_new, s_new, L_new, r_new, A_new, e_new, cost_new
        T[:3, :3] = orthonormalize(T[:3, :3])
        if np.abs(step[:3]).max() < 1e-12 and np.abs(step[3:]).max() < 1e-9:
            break
    info = A.T @ A
    eig = np.linalg.eigvalsh(info)
    if eig[0] <= 1e-12 * eig[-1]:
        raise DegenerateError(
            f"{data.source}: the measurements do not determine base2tracker"
            f"{'' if smr_fixed else ' and the SMR offset'} (too few sweeps or too little "
            f"motion: found {labels}).")
    cov = np.linalg.inv(info)
    cov_pose = cov[:6, :6]
    std = pose_std(T, cov_pose)
    if std["rotation_deg"] > 1.0 or std["translation_mm"] > 10.0:
        raise DegenerateError(
            f"{data.source}: the measurements hardly determine base2tracker (1σ "
            f"{std['rotation_deg']:.2g}°, {std['translation_mm']:.2g} mm): too few sweeps or too "
            f"little motion (found {labels}).")
    dof = 3 * N - n_par
    chi2 = float(cost / dof)
    # A chi-square per dof well beyond its sampling spread means a model error, not noise.
    if chi2 > max(1.5, 1.0 + 5.0 * np.sqrt(2.0 / dof)):
        warnings.append(f"{data.source}: residuals are {np.sqrt(chi2):.1f}× the noise model "
                        f"(RMS {np.sqrt(np.mean(np.sum(e ** 2, axis=1))):.3g} mm); check the "
                        f"kinematic model, the noise model (--noise) or the SMR mounting.")
    # Single gross errors (a broken beam, a mis-seated SMR) stand out in the whitened residuals;
    # 5σ in 3-D happens by chance about once in 10⁵ points.
    mahal = np.sqrt(np.sum(r.reshape(N, 3) ** 2, axis=1))
    for i in np.flatnonzero(mahal > 5.0)[:5]:
        where = f"line {data.lines[i]}" if data.lines[i] else f"row {i + 1}"
        warnings.append(f"{data.source} {where} (sweep '{data.sweep[i]}'): residual "
                        f"{np.linalg.norm(e[i]):.3g} mm is {mahal[i]:.1f}σ of the noise model; "
                        f"check this measurement.")
    if smr_fixed:
        smr_cov, cross = np.zeros((3, 3)), np.zeros((6, 3))
    else:
        smr_cov, cross = cov[6:, 6:], cov[:6, 6:]
    return TrackerResult(T, cov_pose, s, smr_cov, cross, "points", tuple(circles), e, chi2,
                         smr_fixed, tuple(warnings), data.source)


#: Tolerances of :func:`check_readings`.
HELD_JOINT_TOL_DEG = 0.01
POSE_MISMATCH_MM = 0.1
POSE_MISMATCH_DEG = 0.01


def flange_pose_mismatch(data: TrackerData, model: KinematicModel | None):
    """``(position mm (N,), angle deg (N,), "line N" of the worst position)`` between the
    model's forward kinematics of the joint readings and the f_ flange poses of the same rows,
    or None when the file lacks either (or the model does not fit the joint count)."""
    if model is None or data.q is None or data.flange2base is None \
            or data.q.shape[1] != model.n_joints:
        return None
    fk = model.flange2base(data.q)
    dpos = np.linalg.norm(fk[:, :3, 3] - data.flange2base[:, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", fk[:, :3, :3], data.flange2base[:, :3, :3])
    cosang = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    dang = np.degrees(np.arccos(cosang))
    worst = int(np.argmax(dpos))
    where = f"line {data.lines[worst]}" if data.lines[worst] else f"row {worst + 1}"
    return dpos, dang, where


def check_readings(data: TrackerData, model: KinematicModel | None) -> list[str]:
    """Consistency checks of the robot readings; returns warnings (sentences).

    - In a single-joint sweep the other readings should stay put (within
      ``HELD_JOINT_TOL_DEG``) and the labelled joint should be the one that moves.
    - With both joint readings and flange poses, the model's forward kinematics should
      reproduce the controller's flange poses (a mismatch means a wrong model, an active tool or
      work object in the pose export, or mixed-up columns).
    """
    out: list[str] = []
    if data.q is not None:
        for label, joint, idx in data.sweeps():
            if joint == 0 or joint > data.q.shape[1] or len(idx) < 2:
                continue
            span = np.ptp(data.q[idx], axis=0)
            moving = int(np.argmax(span)) + 1
            if moving != joint:
                out.append(f"{data.source}: sweep '{label}' is labelled joint {joint} but reading "
                           f"q{moving} moves most ({span[moving - 1]:.3g}° vs "
                           f"{span[joint - 1]:.3g}°).")
                continue
            others = [(k + 1, s) for k, s in enumerate(span)
                      if k + 1 != joint and s > HELD_JOINT_TOL_DEG]
            if others:
                which = ", ".join(f"q{k} by {s:.3g}°" for k, s in others)
                out.append(f"{data.source}: sweep '{label}' (joint {joint}) also moves {which}; "
                           f"the single-axis method assumes the other joints are held.")
    mismatch = flange_pose_mismatch(data, model)
    if mismatch is not None:
        dpos, dang, where = mismatch
        if dpos.max() > POSE_MISMATCH_MM or dang.max() > POSE_MISMATCH_DEG:
            out.append(f"{data.source}: the kinematic model '{model.name}' does not reproduce "
                       f"the f_ flange poses (up to {dpos.max():.3g} mm / {dang.max():.3g}°, "
                       f"{where}); check the model, and that the poses are tool0 in the base "
                       f"frame. The joint readings are used.")
    return out


def estimate_base2tracker(data: TrackerData, model: KinematicModel | None = None,
                          method: str = "points", smr_in_flange=None,
                          noise: TrackerNoise | None = None) -> TrackerResult:
    """``base2tracker`` of one robot by ``method`` (``points`` default, or ``single-axis``).

    The point-based fit starts from the single-axis result when the data allow it (joint
    readings, a model, and sweeps of joint 1 and two more joints), else from the alternating
    closed form. Per-circle warnings are in ``result.warnings``.
    """
    if method not in METHODS:
        raise InputError(f"method '{method}' is unknown, expected one of {', '.join(METHODS)}.")
    noise = noise or TrackerNoise()
    if smr_in_flange is not None:
        smr_in_flange = np.asarray(smr_in_flange, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(smr_in_flange)):
            raise InputError("the SMR offset must be three finite numbers (mm).")
    circles, warnings = fit_sweep_circles(data, noise, model)
    warnings += check_readings(data, model)
    if method == "single-axis":
        return single_axis(data, model, noise, smr_in_flange, circles, warnings)
    init = None
    if model is not None and data.q is not None:
        joints = {c.joint for c in circles}
        if 1 in joints and len(circles) >= 3:
            try:
                sa = single_axis(data, model, noise, smr_in_flange, circles, [],
                                 with_covariance=False)
                init = (sa.base2tracker, sa.smr_in_flange)
            except DegenerateError as exc:
                log.debug("single-axis start unavailable: %s", exc)
    return point_registration(data, model, noise, smr_in_flange, init, circles, warnings)
