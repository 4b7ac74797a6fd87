"""The joint maximum-likelihood estimate of ``cam2vflange`` (and ``tbase2vbase``) over the edge
points of every calibrate shot, through the robot readings, with the readings' own noise.

Model, per shot ``i`` (conventions.md)::

    tflange2cam_i = inv(cam2vflange) @ inv(vflange2vbase_i) @ tbase2vbase @ tflange2tbase_i

where ``tflange2tbase_i = exp(e_t) @ reading_t`` and ``vflange2vbase_i = exp(e_v) @ reading_v``
are the true flange poses, the readings perturbed by zero-mean Gaussian errors ``e`` with the
robot's repeatability as 1σ (one error per *distinct* reading: shots taken without moving a robot
share its reading and so its error). The measurements are the sub-pixel edge points: residual
``edge_residuals(tflange2cam_i, observation_i, δ_i) / σ_i`` (px over the shot's edge noise) with a
free edge offset ``δ_i`` per shot (blur + gamma widen the bright face).

Parameters of the fit: ``cam2vflange`` (6, free), ``tbase2vbase`` (6: free when estimated,
Gaussian prior with the tracker's 6×6 covariance when measured, or held fixed when given as a
matrix without covariance), the reading errors (6 per distinct reading, prior N(0, σ²)), the
edge offsets (1 per shot) and, per shot, an unmodelled error of the image's flange pose (6, a
right perturbation in the flange frame, prior ``diag(σ_r², σ_t²)`` estimated from the shots'
consistency with the chain: edge points that fit a biased pose perfectly well — flange
machining, edge bias of a thick or dirty flange — cannot reveal the bias, the other shots can).

The start comes from a pose-space fit (``scipy.optimize.least_squares``
on the single-image poses); the edge-point fit is Levenberg–Marquardt on the exact normal
equations, assembled shot by shot from the analytic Jacobian without ever forming it (each
shot's rows touch only the two global poses and its own nuisances, so only a 6×6 ``DᵀD`` per shot
is needed) and solved with a sparse LU — cost linear in the number of shots. (``least_squares``
with a sparse Jacobian can only use LSMR steps, which needed hundreds of inner iterations per
step here.)

Covariance: ``(JᵀJ)⁻¹`` of the whitened problem at the optimum, marginal blocks for the two
poses, mapped to the left perturbation of the estimates ``[rotation vector (rad), translation
(mm)]``, and scaled by the a-posteriori variance factor of the edge residuals when that exceeds 1
(a model that fits worse than the single-image noise says must not claim the single-image
precision). When the noise levels are estimated from the shots (:func:`noise_components`) the
covariance is the sandwich ``N⁻¹ (Jᵀ Σ_w J) N⁻¹`` under the levels' posterior means (``Σ_w``:
each block of whitened residuals with its level's posterior mean over the estimate, and the
images' rotation/translation scales beyond the edge σ as a per-shot pose error): a dozen shots
determine the levels only to ~15 %, and that uncertainty belongs in the answer.
``cov_cam2vflange_from_base_link`` is the part of the ``cam2vflange`` covariance
that comes from the base link's prior (the tracker's uncertainty), i.e. the full marginal minus
the marginal with ``tbase2vbase`` held fixed.

Convention
----------
Transforms are ``a2b`` 4×4 in mm; pose perturbations are left perturbations ``a2b_true =
exp_pose(δ) @ a2b_est`` with ``δ = [rotvec (rad), translation (mm)]``; residuals in px.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.stats import chi2 as chi2_dist
from scipy.optimize import least_squares

from ..errors import DegenerateError, InputError
from ..geometry.transforms import (adjoint, exp_pose, invert_transform, log_pose,
                                   rotvec_from_matrix, skew)
from ..vision.observation import FlangeObservation, PreparedEdges, edge_residuals
from .session import ReadingNoise

log = logging.getLogger(__name__)

BASE_LINK_MODES = ("free", "prior", "fixed")
#: Median of χ²(3) divided by its mean (3): a median of squared 3-vectors ÷ this estimates the mean.
CHI2_3_MEDIAN_OVER_3 = 2.366 / 3.0



# --------------------------------------------------------------------------------------------
# small Lie-group helpers (left perturbations, [w, v] order)
def _left_jacobian_so3(w) -> np.ndarray:
    """``Exp(w + dw) = Exp(J_l(w) dw) Exp(w)`` to first order."""
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    W = skew(w)
    if th < 1e-8:
        return np.eye(3) + 0.5 * W
    return (np.eye(3) + (1 - math.cos(th)) / th ** 2 * W
            + (th - math.sin(th)) / th ** 3 * (W @ W))


def exp_pose_jacobian(delta) -> np.ndarray:
    """6×6 ``G`` with ``exp_pose(δ + dδ) @ M = exp_pose(G dδ) @ exp_pose(δ) @ M`` to first order.

    For :func:`~flangecal.geometry.transforms.exp_pose` (rotation ``Exp(w)``, translation ``v``):
    ``G = [[J_l(w), 0], [[v]× J_l(w), I]]``.
    """
    d = np.asarray(delta, dtype=np.float64).reshape(6)
    Jl = _left_jacobian_so3(d[:3])
    G = np.eye(6)
    G[:3, :3] = Jl
    G[3:, :3] = skew(d[3:]) @ Jl
    return G


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class JointResult:
    """The joint ML estimate and its uncertainty.

    Parameters
    ----------
    cam2vflange, tbase2vbase : ndarray, shape (4, 4)
        Estimates (mm).
    cov_cam2vflange, cov_tbase2vbase : ndarray, shape (6, 6)
        Left-perturbation covariances ``[rad, mm]`` (zeros for a fixed base link).
    cov_cam2vflange_from_base_link : ndarray, shape (6, 6)
        The part of ``cov_cam2vflange`` contributed by the base link's prior (tracker).
    base_link_mode : str
        ``free``, ``prior`` or ``fixed``.
    tflange2cam : ndarray, shape (N, 4, 4)
        Flange poses the model predicts per shot (with the corrected readings).
    tflange2tbase, vflange2vbase : ndarray, shape (N, 4, 4)
        The readings corrected by the fitted reading errors.
    reading_errors_sigma : ndarray, shape (N, 12)
        Fitted reading errors per shot in units of their prior σ (target 6, vision 6).
    edge_offsets_px, rms_px, sigma_px : ndarray, shape (N,)
        Per-shot edge offset δ, edge-residual RMS under the model, and the σ used.
    variance_factor : float
        A-posteriori variance factor of the edge residuals (χ²/dof, with the σ used).
    image_pose_sigma : tuple or None
        ``(rotation_deg, translation_mm)``: 1σ of the per-image pose error used (see
        :func:`joint_estimate`), None when not modelled.
    image_pose_capped : bool
        Whether the automatic estimate hit its limit (inconsistent shots).
    noise_correlation : ndarray, shape (N,)
        Per shot, the variance inflation for the serial correlation of its edge residuals
        (:func:`flangecal.vision.refine.noise_correlation_factor`); ``sigma_px`` includes it.
    shot_discrepancy : ndarray, shape (N,)
        Per shot, the squared Mahalanobis distance (χ²(6)-like, with ``k``) of its single-image
        pose from the chain; NaN without single-image poses. Large values flag a wrong shot.
    cov_scale : float
        The factor applied to the covariance, ``max(1, variance_factor)``.
    reading_noise_scale : tuple of float
        ``(target, vision)``: the factor on each robot's declared reading σ that the fit used
        (estimated from the shots, :func:`noise_components`; 1.0 when declared or not
        identifiable).
    image_sigma_scale : float
        Factor (≥ 1) applied to every shot's edge σ: how much more the single-image poses
        scatter about the chain than their own covariances say (:func:`noise_components`).
    target_noise, vision_noise : ReadingNoise or None
        The reading noise the fit used (declared × factor).
    n_points : int
    nfev : int
    seconds : float
    message : str
    image_sigma_scales : tuple of float
        ``(c_r, c_t)``: the factors on the single-image poses' rotation and translation σ
        (:func:`noise_components`); ``image_sigma_scale`` is the smaller.
    noise_level_inflation : dict or None
        With the noise levels estimated from the shots (:func:`noise_components`): per block of
        measurements (``edge``, ``target``, ``vision``, ``rotation``, ``translation``) the
        posterior mean of its variance over the estimate, and ``image`` the 6×6 factors on the
        single-image covariances (:meth:`NoiseComponents.variance_inflation`), with which the
        covariance is propagated; None when the levels were not estimated.
    """

    cam2vflange: np.ndarray
    tbase2vbase: np.ndarray
    cov_cam2vflange: np.ndarray
    cov_tbase2vbase: np.ndarray
    cov_cam2vflange_from_base_link: np.ndarray
    base_link_mode: str
    tflange2cam: np.ndarray
    tflange2tbase: np.ndarray
    vflange2vbase: np.ndarray
    reading_errors_sigma: np.ndarray
    edge_offsets_px: np.ndarray
    rms_px: np.ndarray
    sigma_px: np.ndarray
    variance_factor: float
    cov_scale: float
    image_pose_sigma: tuple | None
    image_pose_capped: bool
    shot_discrepancy: np.ndarray
    noise_correlation: np.ndarray
    reading_noise_scale: tuple
    image_sigma_scale: float
    target_noise: ReadingNoise | None
    vision_noise: ReadingNoise | None
    n_points: int
    nfev: int
    seconds: float
    message: str
    noise_level_inflation: dict | None = None
    image_sigma_scales: tuple = (1.0, 1.0)


def _groups(readings: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Index (N,) of the distinct reading each shot uses (identical readings share one index)."""
    ids = np.empty(len(readings), dtype=int)
    reps: list[np.ndarray] = []
    for i, M in enumerate(readings):
        for j, Rj in enumerate(reps):
            if np.abs(M - Rj).max() <= tol * max(1.0, np.abs(M).max()):
                ids[i] = j
                break
        else:
            ids[i] = len(reps)
            reps.append(M)
    return ids


class _Problem:
    """Parameter layout, residuals and the sparse Jacobian of the joint fit."""

    def __init__(self, observations, T_read, V_read, X0, Y0, mode, Y_cov, sigma_px,
                 target_noise, vision_noise, image_pose_sigma=None, edge_offset_priors=None):
        self.obs = list(observations)
        self.n = len(self.obs)
        self.T_read, self.V_read = T_read, V_read
        self.X0, self.Y0, self.mode = X0, Y0, mode
        self.sigma = sigma_px
        self.sig_t = target_noise.sigma6() if target_noise is not None else None
        self.sig_v = vision_noise.sigma6() if vision_noise is not None else None
        self.gt = _groups(T_read) if self.sig_t is not None else None
        self.gv = _groups(V_read) if self.sig_v is not None else None
        self.n_gt = 0 if self.gt is None else int(self.gt.max()) + 1
        self.n_gv = 0 if self.gv is None else int(self.gv.max()) + 1
        # parameter layout
        self.ix = np.arange(6)
        off = 6
        self.iy = None
        if mode != "fixed":
            self.iy = np.arange(off, off + 6)
            off += 6
        self.it = off + np.arange(6 * self.n_gt).reshape(-1, 6)
        off += 6 * self.n_gt
        self.iv = off + np.arange(6 * self.n_gv).reshape(-1, 6)
        off += 6 * self.n_gv
        # per-shot image pose error ε_i (right perturbation of tflange2cam, flange frame), in σ
        # units: the unmodelled error of each image's pose (flange machining, edge bias)
        self.sig_img = None if image_pose_sigma is None else np.asarray(image_pose_sigma, float)
        self.ie = np.empty((0, 6), dtype=int)
        if self.sig_img is not None:
            self.ie = off + np.arange(6 * self.n).reshape(-1, 6)
            off += 6 * self.n
        self.idelta = off + np.arange(self.n)
        self.n_params = off + self.n
        self.W = None
        if mode == "prior":
            # residual W y with WᵀW = cov⁻¹ (cov = L Lᵀ, W = L⁻¹)
            L = np.linalg.cholesky(Y_cov)
            self.W = np.linalg.inv(L)
        # Gaussian priors on some shots' edge offsets (mean, 1σ): a shot whose offset the
        # single image could not fit (lit bores) keeps the value it was held at
        self.off_shots = np.empty(0, dtype=int)
        self.off_mean = self.off_std = np.empty(0)
        if edge_offset_priors is not None:
            pri = np.asarray(edge_offset_priors, dtype=np.float64).reshape(self.n, 2)
            held = np.isfinite(pri[:, 0]) & np.isfinite(pri[:, 1]) & (pri[:, 1] > 0)
            self.off_shots = np.flatnonzero(held)
            self.off_mean, self.off_std = pri[held, 0], pri[held, 1]
        self.n_edge = np.array([o.n_inliers for o in self.obs])
        self.edge_start = np.concatenate([[0], np.cumsum(self.n_edge)])
        self.n_edge_total = int(self.edge_start[-1])
        self.n_prior = ((6 if mode == "prior" else 0) + 6 * (self.n_gt + self.n_gv) + self.ie.size
                        + self.off_shots.size)
        # One measurement model for the single-image fit and this one: PreparedEdges packs the
        # inlier edge points once and gives residuals with their analytic pose Jacobian.
        self.prepared = [PreparedEdges(o) for o in self.obs]

    # -- state from parameters ---------------------------------------------------------------
    def unpack(self, theta):
        X = exp_pose(theta[self.ix]) @ self.X0
        Y = self.Y0 if self.iy is None else exp_pose(theta[self.iy]) @ self.Y0
        et = np.zeros((self.n, 6))
        ev = np.zeros((self.n, 6))
        if self.n_gt:
            et = theta[self.it][self.gt] * self.sig_t
        if self.n_gv:
            ev = theta[self.iv][self.gv] * self.sig_v
        T = np.stack([exp_pose(et[i]) @ self.T_read[i] for i in range(self.n)])
        V = np.stack([exp_pose(ev[i]) @ self.V_read[i] for i in range(self.n)])
        return X, Y, T, V, et, ev, theta[self.idelta]

    def _eps(self, theta, i):
        if self.sig_img is None:
            return None
        return theta[self.ie[i]] * self.sig_img

    def _image_pose(self, F, theta, i):
        e = self._eps(theta, i)
        return F if e is None else F @ exp_pose(e)

    def poses(self, theta):
        X, Y, T, V, *_ = self.unpack(theta)
        Xi = invert_transform(X)
        return np.stack([self._image_pose(Xi @ invert_transform(V[i]) @ Y @ T[i], theta, i)
                         for i in range(self.n)])

    def residuals(self, theta) -> np.ndarray:
        X, Y, T, V, et, ev, delta = self.unpack(theta)
        Xi = invert_transform(X)
        out = []
        for i, o in enumerate(self.obs):
            F = self._image_pose(Xi @ invert_transform(V[i]) @ Y @ T[i], theta, i)
            out.append(self.prepared[i].residuals(F, float(delta[i])) / self.sigma[i])
        if self.W is not None:
            out.append(self.W @ theta[self.iy])
        if self.n_gt:
            out.append(theta[self.it].ravel())
        if self.n_gv:
            out.append(theta[self.iv].ravel())
        if self.ie.size:
            out.append(theta[self.ie].ravel())
        if self.off_shots.size:
            out.append((theta[self.idelta[self.off_shots]] - self.off_mean) / self.off_std)
        return np.concatenate(out)

    def _shot_blocks(self, theta, state=None):
        """Per shot: (D (m, 6) whitened pose Jacobian, [(param indices, 6×k chain matrix)])."""
        X, Y, T, V, et, ev, delta = state if state is not None else self.unpack(theta)
        Xi = invert_transform(X)
        Gx = exp_pose_jacobian(theta[self.ix])
        Gy = exp_pose_jacobian(theta[self.iy]) if self.iy is not None else None
        Ax = -adjoint(Xi) @ Gx
        for i in range(self.n):
            if int(self.n_edge[i]) == 0:
                yield i, None, []
                continue
            vbase2cam = Xi @ invert_transform(V[i])
            F_chain = vbase2cam @ Y @ T[i]
            F = self._image_pose(F_chain, theta, i)
            D = self.prepared[i].residuals_and_jacobian(F, float(delta[i]))[1] / self.sigma[i]
            # ε acts on the right: F = F_chain exp(ε) = exp(Ad(F_chain) ε') F_chain; the chain
            # parameters' left perturbations of F_chain are left perturbations of F too
            chain = [(self.ix, Ax)]
            if self.sig_img is not None:
                e = self._eps(theta, i)
                # F_chain exp(ε + dε) = exp(Ad(F_chain) G(ε) dε) F, G the exp_pose Jacobian
                G_e = exp_pose_jacobian(e) * self.sig_img[None, :]
                chain.append((self.ie[i], adjoint(F_chain) @ G_e))
            Ad_vb = adjoint(vbase2cam)
            if self.iy is not None:
                chain.append((self.iy, Ad_vb @ Gy))
            if self.n_gt:
                Gt = exp_pose_jacobian(et[i]) * self.sig_t[None, :]
                chain.append((self.it[self.gt[i]], adjoint(vbase2cam @ Y) @ Gt))
            if self.n_gv:
                Gv = exp_pose_jacobian(ev[i]) * self.sig_v[None, :]
                chain.append((self.iv[self.gv[i]], -Ad_vb @ Gv))
            yield i, D, chain

    def jacobian(self, theta) -> sp.csr_matrix:
        """The whitened Jacobian (rows: edge points, then priors), sparse."""
        rows, cols, vals = [], [], []
        for i, D, chain in self._shot_blocks(theta):
            if D is None:
                continue
            m = D.shape[0]
            r0 = int(self.edge_start[i])
            blocks = [(idx, D @ M) for idx, M in chain]
            # the offset moves each point by its own weight (edge contrast, gamma): ∂r/∂δ = −w/σ
            w_off = self.prepared[i].offset_weight
            blocks.append((self.idelta[i:i + 1], (-w_off / self.sigma[i])[:, None]))
            for idx, B in blocks:
                rows.append(np.repeat(np.arange(r0, r0 + m), len(idx)))
                cols.append(np.tile(idx, m))
                vals.append(B.ravel())
        r0 = self.n_edge_total
        if self.W is not None:
            rows.append(np.repeat(np.arange(r0, r0 + 6), 6))
            cols.append(np.tile(self.iy, 6))
            vals.append(self.W.ravel())
            r0 += 6
        for idx in (self.it, self.iv, self.ie):
            k = idx.size
            if k:
                rows.append(np.arange(r0, r0 + k))
                cols.append(idx.ravel())
                vals.append(np.ones(k))
                r0 += k
        k = self.off_shots.size
        if k:
            rows.append(np.arange(r0, r0 + k))
            cols.append(self.idelta[self.off_shots])
            vals.append(1.0 / self.off_std)
        n_rows = self.n_edge_total + self.n_prior
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(n_rows, self.n_params))

    def normal_equations(self, theta, r) -> tuple[sp.csc_matrix, np.ndarray]:
        """``JᵀJ`` (sparse, P×P) and ``Jᵀr`` without forming J: per shot only ``DᵀD`` (6×6),
        ``Dᵀ1`` and ``Dᵀr`` are needed, then the 6×k chain matrices map them to parameters."""
        rows, cols, vals = [], [], []
        g = np.zeros(self.n_params)

        def add(ia, ib, B):
            rows.append(np.repeat(ia, len(ib)))
            cols.append(np.tile(ib, len(ia)))
            vals.append(np.asarray(B).ravel())

        for i, D, chain in self._shot_blocks(theta):
            if D is None:
                continue
            ri = r[self.edge_start[i]:self.edge_start[i + 1]]
            s = 1.0 / self.sigma[i]
            DtD = D.T @ D
            # Dᵀ j_δ with j_δ = −w/σ: each point's share of the edge offset (its weight)
            w_off = self.prepared[i].offset_weight
            Dt1 = -s * (D.T @ w_off)
            Dtr = D.T @ ri
            idx = np.concatenate([c[0] for c in chain])
            M = np.hstack([c[1] for c in chain])  # (6, k)
            add(idx, idx, M.T @ DtD @ M)
            cross = M.T @ Dt1
            jd = self.idelta[i:i + 1]
            add(idx, jd, cross[:, None])
            add(jd, idx, cross[None, :])
            add(jd, jd, [[float(w_off @ w_off) * s * s]])
            np.add.at(g, idx, M.T @ Dtr)
            g[jd] += -s * float(w_off @ ri)
        p0 = self.n_edge_total
        if self.W is not None:
            add(self.iy, self.iy, self.W.T @ self.W)
            np.add.at(g, self.iy, self.W.T @ r[p0:p0 + 6])
            p0 += 6
        for idx in (self.it, self.iv, self.ie):
            k = idx.size
            if k:
                flat = idx.ravel()
                rows.append(flat)
                cols.append(flat)
                vals.append(np.ones(k))
                g[flat] += r[p0:p0 + k]
                p0 += k
        k = self.off_shots.size
        if k:
            flat = self.idelta[self.off_shots]
            rows.append(flat)
            cols.append(flat)
            vals.append(1.0 / self.off_std ** 2)
            g[flat] += r[p0:p0 + k] / self.off_std
        N = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(self.n_params, self.n_params))
        return N, g


def _prior_cov(tbase2vbase_cov) -> np.ndarray:
    """The tracker's 6×6 ``tbase2vbase`` covariance as a prior: symmetrised, and floored at
    1e-12 rad² / 1e-6 mm² (1 µrad / 1 µm) so that a (near-)singular one stays a proper
    Gaussian."""
    cov = np.asarray(tbase2vbase_cov, dtype=np.float64).reshape(6, 6)
    return 0.5 * (cov + cov.T) + np.diag([1e-12] * 3 + [1e-6] * 3)


def _shot_arrays(tflange2cam, cov6, tflange2tbase, vflange2vbase):
    """The per-shot inputs as float64 stacks: ``(F (N, 4, 4), C6 (N, 6, 6) or None,
    T (N, 4, 4), V (N, 4, 4))``."""
    def stack(a, k):
        return np.asarray(a, dtype=np.float64).reshape(-1, k, k)
    return (stack(tflange2cam, 4), None if cov6 is None else stack(cov6, 6),
            stack(tflange2tbase, 4), stack(vflange2vbase, 4))


def pose_space_estimate(tflange2cam, cov6, tflange2tbase, vflange2vbase, cam2vflange0,
                        tbase2vbase0, base_link: str = "prior", tbase2vbase_cov=None,
                        return_whitened: bool = False):
    """Weighted least squares of the chain in pose space (the start of the edge-point fit).

    Each shot's measured flange pose is treated as a Gaussian measurement of the model pose,
    residual ``L_i⁻¹ log(model_i · measured_i⁻¹)`` with ``cov6_i = L_i L_iᵀ``; the readings are
    taken as exact. To first order this is the edge-point likelihood with every shot's edge
    information condensed into its 6×6 covariance; the edge-point fit then removes the
    approximation (and adds the reading noise and edge offsets).

    Parameters
    ----------
    tflange2cam : array_like, shape (N, 4, 4)
        Measured flange poses (single-image fits).
    cov6 : array_like, shape (N, 6, 6) or None
        Their left-perturbation covariances ``[rad, mm]``; None: 0.05° and 0.1 mm per axis.
    tflange2tbase, vflange2vbase : array_like, shape (N, 4, 4)
        The readings.
    cam2vflange0, tbase2vbase0 : ndarray, shape (4, 4)
        Start values (``tbase2vbase0`` is also the prior mean for ``base_link="prior"``).
    base_link : {"prior", "free", "fixed"}
    tbase2vbase_cov : ndarray, shape (6, 6), optional

    return_whitened : bool
        Also return the whitened residuals and Jacobian at the solution (for leave-one-out
        statistics, :func:`screen_shots`).

    Returns
    -------
    cam2vflange, tbase2vbase : ndarray, shape (4, 4)
    residuals, jacobian : ndarray, shapes (6N [+6],) and (6N [+6], P)
        Only with ``return_whitened``: rows ``6i:6i+6`` belong to shot ``i`` (then the prior).
    """
    F, _, T, V = _shot_arrays(tflange2cam, None, tflange2tbase, vflange2vbase)
    n = F.shape[0]
    if cov6 is None:
        cov6 = np.repeat(np.diag([math.radians(0.05) ** 2] * 3 + [0.1 ** 2] * 3)[None], n, axis=0)
    Winv = []
    for c in np.asarray(cov6, dtype=np.float64).reshape(-1, 6, 6):
        c = 0.5 * (c + c.T) + np.diag([1e-14] * 3 + [1e-8] * 3)
        Winv.append(np.linalg.inv(np.linalg.cholesky(c)))
    X0 = np.asarray(cam2vflange0, dtype=np.float64)
    Y0 = np.asarray(tbase2vbase0, dtype=np.float64)
    free_y = base_link != "fixed"
    Wy = None
    if base_link == "prior":
        Wy = np.linalg.inv(np.linalg.cholesky(_prior_cov(tbase2vbase_cov)))
    Vinv = invert_transform(V)

    def state(theta):
        X = exp_pose(theta[:6]) @ X0
        Y = exp_pose(theta[6:12]) @ Y0 if free_y else Y0
        return X, Y

    def fun(theta):
        X, Y = state(theta)
        Xi = invert_transform(X)
        out = [Winv[i] @ log_pose(Xi @ Vinv[i] @ Y @ T[i], F[i]) for i in range(n)]
        if Wy is not None:
            out.append(Wy @ theta[6:12])
        return np.concatenate(out)

    def jac(theta):
        X, Y = state(theta)
        Xi = invert_transform(X)
        Gx = exp_pose_jacobian(theta[:6])
        rows = []
        for i in range(n):
            vb2c = Xi @ Vinv[i]
            blk = [Winv[i] @ (-adjoint(Xi)) @ Gx]
            if free_y:
                blk.append(Winv[i] @ adjoint(vb2c) @ exp_pose_jacobian(theta[6:12]))
            rows.append(np.hstack(blk))
        if Wy is not None:
            rows.append(np.hstack([np.zeros((6, 6)), Wy]))
        return np.vstack(rows)

    theta0 = np.zeros(12 if free_y else 6)
    sol = least_squares(fun, theta0, jac=jac, method="trf", x_scale="jac", ftol=1e-14,
                        xtol=1e-14, gtol=1e-14, max_nfev=100)
    if return_whitened:
        return (*state(sol.x), fun(sol.x), jac(sol.x))
    return state(sol.x)


def _solve_scaled(N: sp.csc_matrix, rhs: np.ndarray, damping: float = 0.0) -> np.ndarray:
    """Solve ``(N + damping·diag(N)) z = rhs`` with Jacobi scaling and a sparse LU."""
    d = np.asarray(N.diagonal()).copy()
    d[d <= 0] = 1.0
    s = 1.0 / np.sqrt(d)
    Dm = sp.diags(s)
    Ns = (Dm @ N @ Dm).tocsc()
    if damping:
        Ns = Ns + damping * sp.identity(Ns.shape[0], format="csc")
    lu = splu(Ns)
    z = lu.solve(rhs * (s[:, None] if rhs.ndim == 2 else s))
    return z * (s[:, None] if rhs.ndim == 2 else s)


def _marginal_covariance(N: sp.csc_matrix, idx: np.ndarray,
                         N_noise: sp.csc_matrix | None = None) -> np.ndarray:
    """``(N⁻¹)[idx, idx]`` by sparse solves; DegenerateError if ``N`` is (near) singular there.

    With ``N_noise`` (``Jᵀ Σ_w J``, ``Σ_w`` the covariance of the whitened residuals when the
    noise differs from the weights' assumption) the sandwich ``(N⁻¹ N_noise N⁻¹)[idx, idx]``.
    """
    E = np.zeros((N.shape[0], len(idx)))
    E[idx, np.arange(len(idx))] = 1.0
    try:
        Z = _solve_scaled(N, E)
    except RuntimeError:  # splu: "Factor is exactly singular"
        Z = np.full_like(E, np.nan)
    C = Z[idx]
    C = 0.5 * (C + C.T)
    diag = np.asarray(N.diagonal())[idx]
    # scaled covariance ≈ 1/eigenvalue of the scaled information: ≥ 1e10 means singular
    scaled = C * np.sqrt(np.outer(diag, diag))
    if not np.all(np.isfinite(C)) or np.linalg.eigvalsh(scaled).max() > 1e10 \
            or np.linalg.eigvalsh(scaled).min() <= 0:
        raise DegenerateError("joint estimate: the shots do not determine cam2vflange and "
                              "tbase2vbase (singular information matrix); add shots with the "
                              "vision robot rotated about two different axes.")
    if N_noise is not None:
        C = Z.T @ (N_noise @ Z)
        C = 0.5 * (C + C.T)
        if not np.all(np.isfinite(C)) or np.linalg.eigvalsh(C).min() <= 0:
            raise DegenerateError("joint estimate: the covariance under the estimated noise "
                                  "levels is not positive definite; rerun with "
                                  "--reading-noise declared.")
    return C


def _noise_level_normal(prob: "_Problem", theta: np.ndarray, N: sp.csc_matrix, inflation: dict,
                        cov6: np.ndarray) -> sp.csc_matrix:
    """``Jᵀ Σ_w J``: the information matrix's counterpart under the noise levels' posterior
    means, for the sandwich covariance ``N⁻¹ Jᵀ Σ_w J N⁻¹`` (``Σ_w`` the covariance of the
    whitened residuals when the noise differs from what the fit's weights assume).

    The reading priors' rows have ``inflation["target"]`` / ``["vision"]`` × the assumed
    variance, the per-image pose priors ``["rotation"]`` / ``["translation"]``; the base link's
    prior keeps its own. Shot *i*'s edge rows carry, beyond their white noise, the images' excess
    pose error ``Q_i = (inflation["image"] − inflation["edge"]) ∘ C_i`` (flange frame, ``C_i``
    the single-image covariance ``cov6[i]`` mapped there): a pose error ``ξ`` moves the whitened
    residuals by ``D_i ξ`` (``D_i`` the whitened pose Jacobian), so ``Σ_w,i = I + D_i Q_i D_iᵀ``
    and the shot adds ``u_i Q_i u_iᵀ`` with ``u_i = J_iᵀ D_i``.
    """
    diag = np.zeros(prob.n_params)
    diag[prob.it.ravel()] = inflation["target"] - 1.0
    diag[prob.iv.ravel()] = inflation["vision"] - 1.0
    if prob.ie.size:
        diag[prob.ie[:, :3].ravel()] = inflation["rotation"] - 1.0
        diag[prob.ie[:, 3:].ravel()] = inflation["translation"] - 1.0
    excess = np.asarray(inflation["image"], dtype=np.float64) - inflation["edge"]
    rows, cols, vals = [], [], []
    F = prob.poses(theta)
    for i, D, chain in prob._shot_blocks(theta):
        if D is None:
            continue
        A = adjoint(F[i])
        A_inv = np.linalg.inv(A)
        Q = A @ (excess * (A_inv @ cov6[i] @ A_inv.T)) @ A.T  # camera frame
        idx = np.concatenate([c[0] for c in chain])
        M = np.hstack([c[1] for c in chain])
        w_off = prob.prepared[i].offset_weight
        # u = J_iᵀ D_i: the chain parameters' rows Mᵀ DᵀD, the edge offset's row −wᵀD/σ
        u = np.vstack([M.T @ (D.T @ D), -(w_off @ D) / prob.sigma[i]])
        full = np.concatenate([idx, prob.idelta[i:i + 1]])
        rows.append(np.repeat(full, len(full)))
        cols.append(np.tile(full, len(full)))
        vals.append((u @ Q @ u.T).ravel())
    extra = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=N.shape) if vals else sp.csc_matrix(N.shape)
    return sp.csc_matrix(N + sp.diags(diag) + extra)


def _levenberg_marquardt(prob: "_Problem", theta0: np.ndarray, max_iter: int
                         ) -> tuple[np.ndarray, np.ndarray, int, str]:
    """Levenberg–Marquardt on the exact sparse normal equations (Jacobi-scaled damping).

    Converged when no parameter moves by more than 1e-6 of its own 1σ (from the diagonal of the
    information matrix) or the cost stops decreasing (relative 1e-12).
    """
    theta = theta0.copy()
    r = prob.residuals(theta)
    if not np.all(np.isfinite(r)):
        raise DegenerateError("joint estimate: the start values put the model circles far from "
                              "the edge points (non-finite residuals); check the robot readings "
                              "and the base link.")
    cost = 0.5 * float(r @ r)
    lam = 1e-6
    nfev = 1
    message = "maximum number of iterations reached"
    for _ in range(max_iter):
        N, g = prob.normal_equations(theta, r)
        diag = np.asarray(N.diagonal())
        accepted = False
        while lam < 1e12:
            step = -_solve_scaled(N, g, lam)
            cand = theta + step
            r_new = prob.residuals(cand)
            nfev += 1
            if np.all(np.isfinite(r_new)):
                cost_new = 0.5 * float(r_new @ r_new)
                if cost_new <= cost:
                    accepted = True
                    break
            lam *= 10.0
        if not accepted:
            message = "no further decrease of the cost"
            break
        decrease = cost - cost_new
        theta, r, cost = cand, r_new, cost_new
        lam = max(lam / 10.0, 1e-12)
        if np.max(np.abs(step) * np.sqrt(np.maximum(diag, 0.0))) < 1e-6 or \
                decrease <= 1e-12 * max(cost, 1e-300):
            message = "converged"
            break
    return theta, r, nfev, message


#: Upper limits of the automatic per-image pose error (flange frame): beyond them the shots are
#: inconsistent (a wrong reading, a moved camera, a wrong base link), which down-weighting every
#: image would only hide.
MAX_IMAGE_POSE_SIGMA = (math.radians(0.1), 0.5)


def _image_pose_noise(tflange2cam, cov6, T, V, X, Y, target_noise, vision_noise,
                      n_global: int):
    """Per-image pose error σ (rotation rad, translation mm; flange frame) by moments.

    ``e_i`` (flange frame, right perturbation) is the discrepancy of shot *i*'s single-image pose
    from the chain; its covariance is the image's own ``C_i`` plus the readings' noise ``R_i``
    (both mapped to the flange frame) plus the unmodelled ``diag(σ_r² I, σ_t² I)``. The two
    variances follow from ``|e_rot,i|² ≈ ρ (tr C'_rot,i + tr R'_rot,i + 3σ_r²)`` (likewise for the
    translation; ``ρ = (6N − n_global)/6N`` the redundancy) by the median over the shots, robust
    to a wrong shot, which then shows in its Mahalanobis distance ``m_i``.

    The term is only added when the discrepancies are significant: ``Σ m_i`` without it above the
    99 % point of χ²(6N − n_global); otherwise ``sigma6`` is None.

    Returns
    -------
    sigma6 : ndarray, shape (6,) or None
        ``[σ_r]*3 + [σ_t]*3``.
    S : ndarray, shape (N, 6, 6)
        Camera-frame covariance of each discrepancy (for the pose-space fit).
    m : ndarray, shape (N,)
        Squared Mahalanobis distance of each discrepancy.
    capped : bool
        Whether a limit of ``MAX_IMAGE_POSE_SIGMA`` was reached.
    """
    F = np.asarray(tflange2cam, dtype=np.float64).reshape(-1, 4, 4)
    n = F.shape[0]
    Xi = invert_transform(X)
    st = np.diag(target_noise.sigma6() ** 2) if target_noise is not None else np.zeros((6, 6))
    sv = np.diag(vision_noise.sigma6() ** 2) if vision_noise is not None else np.zeros((6, 6))
    e, base, Ads = [], [], []
    for i in range(n):
        vb2c = Xi @ invert_transform(V[i])
        chain = vb2c @ Y @ T[i]
        e.append(log_pose(invert_transform(chain) @ F[i], np.eye(4)))
        At, Av = adjoint(vb2c @ Y), adjoint(vb2c)
        A_inv = adjoint(invert_transform(chain))
        base.append(A_inv @ (cov6[i] + At @ st @ At.T + Av @ sv @ Av.T) @ A_inv.T)
        Ads.append(adjoint(chain))
    e, base = np.array(e), np.array(base)
    m0 = np.array([ei @ np.linalg.solve(bi, ei) for ei, bi in zip(e, base)])
    dof = max(6 * n - n_global, 1)
    if float(np.sum(m0)) <= chi2_dist.ppf(0.99, dof):
        # the shots agree with the chain within their own noise: no extra error term
        S_cam = np.array([A @ b @ A.T for A, b in zip(Ads, base)])
        return None, S_cam, m0, False
    rho = dof / (6.0 * n)
    s2 = []
    for sl in (slice(0, 3), slice(3, 6)):
        # per shot: squared discrepancy beyond what the image and the readings explain; the
        # median (÷ the median of χ²(3)/3) so that one wrong shot stands out instead of inflating
        # the noise of all
        excess = np.sum(e[:, sl] ** 2, axis=1) / rho - np.array([np.trace(b[sl, sl]) for b in base])
        s2.append(max(float(np.median(excess)), 0.0) / (3.0 * CHI2_3_MEDIAN_OVER_3))
    sr, stt = math.sqrt(s2[0]), math.sqrt(s2[1])
    capped = sr > MAX_IMAGE_POSE_SIGMA[0] or stt > MAX_IMAGE_POSE_SIGMA[1]
    sr, stt = min(sr, MAX_IMAGE_POSE_SIGMA[0]), min(stt, MAX_IMAGE_POSE_SIGMA[1])
    # keep a tiny floor so the prior stays proper (1 µrad, 0.1 µm)
    sigma6 = np.array([max(sr, 1e-6)] * 3 + [max(stt, 1e-4)] * 3)
    Sig = np.diag(sigma6 ** 2)
    S_flange = base + Sig[None]
    m = np.array([ei @ np.linalg.solve(Si, ei) for ei, Si in zip(e, S_flange)])
    S_cam = np.array([A @ Sf @ A.T for A, Sf in zip(Ads, S_flange)])
    return sigma6, S_cam, m, capped


#: The reading-noise scale factor estimated from the shots is kept within these bounds (× the
#: declared σ): below 1 % the readings' printed decimals are the limit anyway, beyond 20× the
#: shots are inconsistent rather than noisy (reported as corrected readings).
READING_SCALE_BOUNDS = (0.01, 20.0)
#: Upper bound of the factor on the single-image σ (their covariances × ≤ 9); reaching it is
#: reported like the per-image pose error at its cap (inconsistent shots).
IMAGE_SIGMA_SCALE_MAX = 3.0
#: Floors of the per-image pose error (1 µrad, 0.1 µm) that keep its prior proper.
IMAGE_POSE_SIGMA_FLOOR = (1e-6, 1e-4)


@dataclass(frozen=True)
class NoiseComponents:
    """Variance components of the shots' discrepancies from the chain (:func:`noise_components`).

    Attributes
    ----------
    image_sigma_scale : float
        The smaller of ``image_sigma_scales``: the factor on every shot's edge σ in the joint fit
        (the rest of the images' excess scatter enters its covariance, :func:`joint_estimate`).
    target_scale, vision_scale : float
        Estimated factor on each robot's declared reading σ (1.0 when not estimated).
    estimated : tuple of bool
        Whether each factor (target, vision) was estimated: only for a robot whose every shot
        has its own reading (a robot that stands still shares one reading error, which the
        shots cannot see: it moves ``cam2vflange`` as a whole).
    image_pose_sigma6 : ndarray, shape (6,) or None
        Per-image pose error ``[σ_r]*3 + [σ_t]*3`` (flange frame), None when not significant.
    capped : bool
        The per-image pose error reached ``MAX_IMAGE_POSE_SIGMA`` or an image scale
        ``IMAGE_SIGMA_SCALE_MAX``.
    discrepancy_m2 : ndarray, shape (N,)
        Each shot's squared Mahalanobis distance from the chain under the estimated components.
    cam2vflange, tbase2vbase : ndarray, shape (4, 4)
        The pose-space estimate weighted with them.
    log_level_cov : ndarray, shape (6, 6)
        Posterior covariance (Laplace: the inverse Hessian of the negative log restricted
        likelihood, prior included) of ``[log a_t, log a_v, log σ_r, log σ_t, log c_r,
        log c_t]``; rows and columns of levels that were not estimated, or ended at a bound, are
        zero.
    image_sigma_scales : tuple of float
        ``(c_r, c_t)``: estimated factors (≥ 1) on the rotation and the translation σ of the
        single-image poses (flange frame; their covariance becomes ``D C D``,
        ``D = diag(c_r I, c_t I)``).
    """

    image_sigma_scale: float
    target_scale: float
    vision_scale: float
    estimated: tuple
    image_pose_sigma6: np.ndarray | None
    capped: bool
    discrepancy_m2: np.ndarray
    cam2vflange: np.ndarray
    tbase2vbase: np.ndarray
    log_level_cov: np.ndarray | None = None
    image_sigma_scales: tuple = (1.0, 1.0)

    def variance_inflation(self) -> dict:
        """The noise levels' posterior means relative to their estimates.

        The levels come from a dozen shots; a covariance computed with the estimates as if they
        were exact is too small on average (as a t distribution is wider than the normal with
        the sample variance). With a log-normal posterior of each level ``s``,
        ``E[s²] / ŝ² = exp(2 Var(log s))``; propagating these means is the first-order
        marginalisation over the levels.

        Returns
        -------
        dict
            ``target``, ``vision`` (the readings' variances, ``a²``), ``rotation``,
            ``translation`` (the per-image pose error's): factors (≥ 1); ``image``: 6×6
            ``E[d dᵀ]`` of the image scales ``d = [c_r]*3 + [c_t]*3`` (flange frame), so that the
            single-image covariance ``C`` (flange frame) becomes ``image ∘ C``; ``edge``: the
            factor ``image_sigma_scale²`` the joint fit's edge σ already carry.
        """
        V = np.zeros((6, 6)) if self.log_level_cov is None else self.log_level_cov
        k = np.exp(2.0 * np.diag(V))
        tied = self.estimated[0] and self.estimated[1]
        # E[d_j d_k] = d̂_j d̂_k exp(½ V_jj + ½ V_kk + V_jk) for jointly normal log d
        which = np.repeat([4, 5], 3)
        Vd = V[np.ix_(which, which)]
        d = np.repeat(np.asarray(self.image_sigma_scales, dtype=np.float64), 3)
        half = 0.5 * np.diag(Vd)
        image = np.outer(d, d) * np.exp(half[:, None] + half[None, :] + Vd)
        return {"target": float(k[0]), "vision": float(k[0] if tied else k[1]),
                "rotation": float(k[2]), "translation": float(k[3]), "image": image,
                "edge": float(self.image_sigma_scale) ** 2}


#: The noise levels are estimated by REML (reading-noise factors included) only from at least this
#: many shots — as many as the leave-one-out screening needs, which removes wrong shots first
#: (a Gaussian likelihood is not robust to them); fewer shots keep the median moment estimate.
MIN_SHOTS_FOR_READING_NOISE = 9
#: ... for a robot that moves: its readings' orientations span at least this (deg).
MIN_ROTATION_SPAN_DEG = 1.0
#: 1σ of the log-normal prior of each factor around the declaration (a data-sheet value is
#: trusted to within about 4×): without information in the shots the factor stays near 1.
READING_SCALE_PRIOR_LOG_SIGMA = math.log(4.0)


#: Step (in the log of a level) of the numerical Hessian of the restricted likelihood.
LAPLACE_STEP = 0.02
#: Largest posterior variance of a log level (along any direction) that is propagated: 0.5²,
#: a level known to a factor ≈ 1.65 (12 shots give 0.16–0.19²).  Beyond it the shots do not
#: separate that combination of noise components (e.g. a per-image pose error against the
#: readings), the Gaussian approximation of its posterior means nothing and ``exp(2 Var)``
#: would multiply a variance by up to 10³⁴; such a direction gets this variance instead.
LOG_LEVEL_VAR_MAX = 0.25


def _laplace_covariance(objective, params, bounds) -> np.ndarray:
    """Laplace posterior covariance of the log levels at the optimum ``params``.

    The inverse of the numerical Hessian of ``objective`` (the negative log restricted
    likelihood with the levels' priors) over the levels that are free (their bounds differ) and
    inside their bounds by more than one step; zero rows and columns for the others (held fixed,
    or at a bound, where the Gaussian approximation does not hold). Directions without curvature
    (not identified) get no variance either, and weakly curved ones at most
    ``LOG_LEVEL_VAR_MAX``.
    """
    p0 = np.asarray(params, dtype=np.float64)
    h = LAPLACE_STEP
    free = [k for k, (lo, hi) in enumerate(bounds)
            if hi - lo > 1e-12 and p0[k] - lo > h and hi - p0[k] > h]
    cov = np.zeros((len(p0), len(p0)))
    if not free:
        return cov

    def f(*steps):
        p = p0.copy()
        for k, d in steps:
            p[k] += d
        return float(objective(p))

    f0 = f()
    m = len(free)
    H = np.empty((m, m))
    for a, ka in enumerate(free):
        H[a, a] = (f((ka, h)) - 2.0 * f0 + f((ka, -h))) / h ** 2
        for b in range(a):
            kb = free[b]
            H[a, b] = H[b, a] = (f((ka, h), (kb, h)) - f((ka, h), (kb, -h))
                                 - f((ka, -h), (kb, h)) + f((ka, -h), (kb, -h))) / (4 * h * h)
    w, U = np.linalg.eigh(0.5 * (H + H.T))
    ok = w > 1e-9 * max(float(np.abs(w).max()), 1e-300)
    var = np.minimum(1.0 / w[ok], LOG_LEVEL_VAR_MAX)
    sub = (U[:, ok] * var) @ U[:, ok].T
    cov[np.ix_(free, free)] = sub
    return cov


def _moves(readings) -> bool:
    """Whether every shot has its own reading and the orientations span ``MIN_ROTATION_SPAN_DEG``."""
    R = np.asarray(readings, dtype=np.float64)
    if len(R) < 2 or int(_groups(R).max()) + 1 != len(R):
        return False
    rel = [np.linalg.norm(rotvec_from_matrix(R[0, :3, :3].T @ Ri[:3, :3])) for Ri in R[1:]]
    return math.degrees(max(rel)) >= MIN_ROTATION_SPAN_DEG


def noise_components(tflange2cam, cov6, tflange2tbase, vflange2vbase, cam2vflange0,
                     tbase2vbase0, *, base_link: str = "free", tbase2vbase_cov=None,
                     target_noise: ReadingNoise | None = ReadingNoise(),
                     vision_noise: ReadingNoise | None = ReadingNoise(),
                     estimate_reading_noise: bool = True, rounds: int = 3) -> NoiseComponents:
    """Restricted maximum likelihood (REML) of the noise levels behind the shots' discrepancies.

    Shot *i*'s discrepancy ``e_i`` (single-image pose against the chain, flange frame) has the
    covariance ``S_i = D C_i D + a_t² R_t,i + a_v² R_v,i + diag(σ_r² I, σ_t² I)``: the image's
    own ``C_i`` with its rotation and translation σ scaled by ``D = diag(c_r I, c_t I)``
    (``c ≥ 1``: the edge noise, the side wall and the blur need not mis-state both alike), both
    robots' declared reading noise mapped through the chain (``R``) scaled by factors ``a``, and
    an unmodelled per-image pose error. The declared reading noise is a
    data-sheet guess; the shots measure it: the image fixes the flange's lateral position to a
    few µm while a reading error of 0.002° moves it by ~0.03 mm at arm's length, so a
    declaration 4× too large would throw most of the images' information away (and 4× too small
    would over-trust the readings). The levels maximise the restricted likelihood
    ``−½ Σ (log det S_i + e_iᵀ S_i⁻¹ e_i) − ½ log det(Σ G_iᵀ S_i⁻¹ G_i)`` (``G_i`` the
    discrepancy's Jacobian w.r.t. the global poses; the last term accounts for the fitted
    ``cam2vflange``/``tbase2vbase``), alternating with the pose-space fit weighted by ``S``.

    A robot that stands still (one reading for all shots) keeps its declared noise: its common
    error is invisible in the discrepancies. ``a`` stays within :data:`READING_SCALE_BOUNDS`, the
    per-image σ within ``MAX_IMAGE_POSE_SIGMA``; the per-image term is dropped (None) when the
    shots agree with the chain without it (``Σ m_i`` below the 99 % point of χ²).

    The levels are estimates from a dozen shots, and a covariance that takes them as exact is too
    small on average (the t-distribution effect). Their Laplace posterior (the inverse Hessian of
    the negative log restricted likelihood in the log levels, priors included) is returned as
    ``log_level_cov``; :meth:`NoiseComponents.variance_inflation` turns it into the posterior
    mean of each variance, with which :func:`joint_estimate` propagates its covariance.

    Parameters
    ----------
    tflange2cam, cov6 : array_like, shapes (N, 4, 4), (N, 6, 6)
        Single-image poses and covariances (camera frame).
    tflange2tbase, vflange2vbase : array_like, shape (N, 4, 4)
    cam2vflange0, tbase2vbase0 : ndarray, shape (4, 4)
        Start (``tbase2vbase0`` is the prior mean for ``prior``).
    base_link : {"free", "prior", "fixed"}
    tbase2vbase_cov : ndarray, shape (6, 6), optional
    target_noise, vision_noise : ReadingNoise or None
        Declared reading noise (None: exact readings, no factor).
    estimate_reading_noise : bool
        False keeps the declared reading noise (only the per-image term is estimated).
    rounds : int
        Alternations of the variance estimate and the pose-space fit.

    Returns
    -------
    NoiseComponents
    """
    from scipy.optimize import minimize

    F, C6, T, V = _shot_arrays(tflange2cam, cov6, tflange2tbase, vflange2vbase)
    n = F.shape[0]
    Y_cov = None
    if base_link == "prior":
        Y_cov = _prior_cov(tbase2vbase_cov)
    Y_ref = np.asarray(tbase2vbase0, dtype=np.float64)
    X, Y = np.asarray(cam2vflange0, dtype=np.float64), Y_ref
    st = np.diag(target_noise.sigma6() ** 2) if target_noise is not None else None
    sv = np.diag(vision_noise.sigma6() ** 2) if vision_noise is not None else None
    enough = n >= MIN_SHOTS_FOR_READING_NOISE
    moving_t = st is not None and enough and _moves(T)
    moving_v = sv is not None and enough and _moves(V)
    still_v = sv is not None and int(_groups(V).max()) == 0
    still_t = st is not None and int(_groups(T).max()) == 0
    fit_t = estimate_reading_noise and moving_t
    fit_v = estimate_reading_noise and moving_v
    # With both robots moving, their reading errors reach the shots through similar lever arms
    # and the shots cannot split them (estimated separately, one factor ran to its bound in
    # half the sessions): one common factor on both declarations, which keep their ratio.
    tied = fit_t and fit_v
    n_glob = 12 if base_link == "free" else 6
    lo_r, lo_t = IMAGE_POSE_SIGMA_FLOOR
    hi_r, hi_t = MAX_IMAGE_POSE_SIGMA
    lo_a, hi_a = READING_SCALE_BOUNDS
    # log a_t, log a_v, log σ_r, log σ_t, log c_r, log c_t
    params = np.array([0.0, 0.0, math.log(1e-4), math.log(1e-3), 0.0, 0.0])
    sig6 = None
    capped = False
    m = np.full(n, np.nan)
    for _ in range(max(1, rounds)):
        Xi = invert_transform(X)
        e = np.empty((n, 6))
        Cf, Rt, Rv, G = (np.zeros((n, 6, 6)) for _ in range(4))
        G = np.zeros((n, 6, n_glob))
        for i in range(n):
            vb2c = Xi @ invert_transform(V[i])
            chain = vb2c @ Y @ T[i]
            e[i] = log_pose(invert_transform(chain) @ F[i], np.eye(4))
            A_inv = adjoint(invert_transform(chain))
            Cf[i] = A_inv @ C6[i] @ A_inv.T
            if st is not None and not still_t:
                At = A_inv @ adjoint(vb2c @ Y)
                Rt[i] = At @ st @ At.T
            if sv is not None and not still_v:
                Av = A_inv @ adjoint(vb2c)
                Rv[i] = Av @ sv @ Av.T
            # the chain's left perturbations (camera frame) seen in the flange frame
            G[i, :, :6] = -A_inv @ adjoint(Xi)
            if n_glob == 12:
                G[i, :, 6:] = A_inv @ adjoint(vb2c)
        prior_info = None
        if base_link == "prior":
            prior_info = np.zeros((n_glob, n_glob))  # the prior constrains Y, not X: no term

        def covariances(p):
            a_t = math.exp(p[0]) if fit_t else 1.0
            a_v = math.exp(p[0] if tied else p[1]) if fit_v else 1.0
            d = np.array([math.exp(2 * p[2])] * 3 + [math.exp(2 * p[3])] * 3)
            c = np.exp(np.repeat(p[4:6], 3))
            return (np.outer(c, c)[None] * Cf + a_t ** 2 * Rt + a_v ** 2 * Rv
                    + np.diag(d)[None])

        def objective(p):
            S = covariances(p)
            L = np.linalg.cholesky(S)
            logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)))
            w = np.linalg.solve(S, e[:, :, None])[:, :, 0]
            quad = float(np.sum(w * e))
            info = np.einsum("nij,njk->ik", np.transpose(G, (0, 2, 1)),
                             np.linalg.solve(S, G))
            if prior_info is not None:
                info = info + prior_info
            sign, logdet_info = np.linalg.slogdet(info)
            # log-normal prior of the reading factors around the declaration
            prior = sum((p[k] / READING_SCALE_PRIOR_LOG_SIGMA) ** 2
                        for k, on in ((0, fit_t or fit_v), (1, fit_v and not tied)) if on)
            return 0.5 * (logdet + quad + prior + (logdet_info if sign > 0 else 1e30))

        a_bounds = [(math.log(lo_a), math.log(hi_a)) if fit_t else (0.0, 0.0),
                    (math.log(lo_a), math.log(hi_a)) if fit_v and not tied else (0.0, 0.0)]
        c_bound = (0.0, math.log(IMAGE_SIGMA_SCALE_MAX))

        def optimise(bounds, starts):
            best = None
            for start in starts:
                sol = minimize(objective, np.clip(start, [b[0] for b in bounds],
                                                  [b[1] for b in bounds]),
                               method="L-BFGS-B", bounds=bounds)
                if best is None or sol.fun < best.fun:
                    best = sol
            return best.x

        # first without the additive per-image term (its σ at the floor): the readings and the
        # image scale alone; the term is added only when the shots need it, and then all five
        # levels are re-estimated together (otherwise a term that is dropped afterwards would
        # have taken its share of the variance from the readings)
        floor_r, floor_t = math.log(lo_r), math.log(lo_t)
        restricted = optimise(a_bounds + [(floor_r, floor_r), (floor_t, floor_t), c_bound,
                                          c_bound],
                              (np.array([params[0], params[1], floor_r, floor_t, params[4],
                                         params[5]]),
                               np.array([math.log(0.1) if fit_t else 0.0,
                                         math.log(0.1) if fit_v else 0.0, floor_r, floor_t,
                                         math.log(2.0), math.log(2.0)])))
        S0 = covariances(restricted)
        m0 = np.einsum("ni,ni->n", e, np.linalg.solve(S0, e[:, :, None])[:, :, 0])
        restricted_bounds = a_bounds + [(floor_r, floor_r), (floor_t, floor_t), c_bound,
                                        c_bound]
        if float(np.sum(m0)) <= chi2_dist.ppf(0.99, max(6 * n - n_glob, 1)):
            params, sig6, S_use, m = restricted, None, S0, m0
            final_bounds = restricted_bounds
            capped = math.exp(params[4:6].max()) >= 0.999 * IMAGE_SIGMA_SCALE_MAX
        else:
            # the likelihood can have a second mode (readings vs. image error): start from both
            final_bounds = a_bounds + [(math.log(lo_r), math.log(hi_r)),
                                       (math.log(lo_t), math.log(hi_t)), c_bound, c_bound]
            params = optimise(final_bounds,
                              (restricted,
                               np.array([restricted[0], restricted[1], math.log(lo_r * 10),
                                         math.log(lo_t * 10), restricted[4], restricted[5]]),
                               np.array([math.log(0.1) if fit_t else 0.0,
                                         math.log(0.1) if fit_v else 0.0, math.log(hi_r / 4),
                                         math.log(hi_t / 4), math.log(2.0), math.log(2.0)])))
            sr, stt = math.exp(params[2]), math.exp(params[3])
            capped = (sr >= hi_r * 0.999 or stt >= hi_t * 0.999
                      or math.exp(params[4:6].max()) >= 0.999 * IMAGE_SIGMA_SCALE_MAX)
            sig6 = np.array([sr] * 3 + [stt] * 3)
            S_use = covariances(params)
            m = np.einsum("ni,ni->n", e, np.linalg.solve(S_use, e[:, :, None])[:, :, 0])
        # camera-frame covariances for the pose-space fit
        S_cam = np.empty_like(S_use)
        for i in range(n):
            chain = Xi @ invert_transform(V[i]) @ Y @ T[i]
            Ad = adjoint(chain)
            S_cam[i] = Ad @ S_use[i] @ Ad.T
        X, Y = pose_space_estimate(F, S_cam, T, V, X, Y if base_link == "free" else Y_ref,
                                   base_link, Y_cov)
    # the levels are themselves estimates from a few shots: their (Laplace) posterior, with the
    # last round's restricted likelihood, carries that uncertainty into the covariances
    log_level_cov = _laplace_covariance(objective, params, final_bounds)
    return NoiseComponents(
        image_sigma_scale=math.exp(min(params[4], params[5])),
        image_sigma_scales=(math.exp(params[4]), math.exp(params[5])),
        target_scale=math.exp(params[0]) if fit_t else 1.0,
        vision_scale=math.exp(params[0] if tied else params[1]) if fit_v else 1.0,
        estimated=(fit_t, fit_v),
        image_pose_sigma6=sig6, capped=bool(capped), discrepancy_m2=m, cam2vflange=X,
        tbase2vbase=Y, log_level_cov=log_level_cov)


#: A shot is excluded when its single-image pose disagrees with the chain fitted to the *other*
#: shots beyond this squared Mahalanobis distance (χ²(6) at 1 − 10⁻⁴, 5.3σ): the leave-one-out
#: ("deleted") residual, so that the wrong shot cannot pull the chain towards itself.
SHOT_OUTLIER_M2 = float(chi2_dist.ppf(1.0 - 1e-4, 6))
#: Shots are only excluded automatically when at least this many remain: the other shots must
#: outvote the wrong one and still estimate the per-image pose error by their median.
MIN_SHOTS_AFTER_EXCLUSION = 8
#: ... and at most this share of the calibrate shots (beyond it the data are not reconciled).
MAX_EXCLUDED_SHARE = 0.25


@dataclass(frozen=True)
class ShotScreening:
    """Outcome of :func:`screen_shots`.

    Attributes
    ----------
    keep : ndarray of bool, shape (N,)
        Shots used by the joint fit.
    excluded : tuple of int
        Excluded shots, in the order they were found.
    discrepancy_m2 : ndarray, shape (N,)
        Per shot, the squared Mahalanobis distance of its single-image pose from the chain
        fitted without it (kept shots: leave-one-out on the final set; excluded shots: against
        the final set), with the readings' noise, its own covariance and the per-image pose
        error of the kept shots.
    discrepancy : ndarray, shape (N, 6)
        Per shot, that discrepancy as a right perturbation of its single-image pose in the flange
        frame ``[rotvec (rad), translation (mm)]``: ``[2]`` is the spin about the normal,
        ``[:2]`` the tilt, ``[3:]`` the position.
    unresolved : bool
        True when shots beyond :data:`SHOT_OUTLIER_M2` remain but excluding them would leave
        fewer than :data:`MIN_SHOTS_AFTER_EXCLUSION` shots or more than
        :data:`MAX_EXCLUDED_SHARE` excluded: the data cannot be reconciled automatically.
    cam2vflange, tbase2vbase : ndarray, shape (4, 4)
        Pose-space estimate from the kept shots.
    """

    keep: np.ndarray
    excluded: tuple
    discrepancy_m2: np.ndarray
    discrepancy: np.ndarray
    unresolved: bool
    cam2vflange: np.ndarray
    tbase2vbase: np.ndarray


def _flange_discrepancy(F, T, V, X, Y) -> tuple[np.ndarray, np.ndarray]:
    """Right perturbation ``e`` of the single-image pose from the chain (flange frame) and the
    adjoint that maps it to the camera-frame left perturbation."""
    chain = invert_transform(X) @ invert_transform(V) @ Y @ T
    return log_pose(invert_transform(chain) @ F, np.eye(4)), adjoint(chain)


def screen_shots(tflange2cam, cov6, tflange2tbase, vflange2vbase, cam2vflange0, tbase2vbase0, *,
                 base_link: str = "free", tbase2vbase_cov=None,
                 target_noise: ReadingNoise | None = ReadingNoise(),
                 vision_noise: ReadingNoise | None = ReadingNoise(),
                 min_keep: int = MIN_SHOTS_AFTER_EXCLUSION,
                 max_excluded_share: float = MAX_EXCLUDED_SHARE) -> ShotScreening:
    """Find calibrate shots whose single-image pose contradicts the others (leave-one-out).

    One wrong single-image pose (a spin that locked onto the wrong hole pattern, a badly lit
    image) pulls every least-squares fit towards itself, and then its own residual looks
    moderate while every other shot's looks inflated. The test therefore uses each shot's
    *deleted* residual: the pose-space fit (:func:`pose_space_estimate`, covariances = the image's
    own + the readings' noise + the per-image pose error of :func:`_image_pose_noise`, estimated
    by the median over the shots) is linearised at its optimum, and with the whitened Jacobian
    ``J`` the leave-one-out residual of shot ``i`` has the squared Mahalanobis distance
    ``r_iᵀ (I − H_ii)⁻¹ r_i`` (``H = J (JᵀJ)⁻¹ Jᵀ``, its 6×6 block; exact for a linear model).
    The worst shot beyond :data:`SHOT_OUTLIER_M2` is excluded, everything is refitted, and the
    test repeats — at most ``max_excluded_share`` of the shots and never below ``min_keep``
    kept shots.

    Parameters
    ----------
    tflange2cam : array_like, shape (N, 4, 4)
        Single-image flange poses.
    cov6 : array_like, shape (N, 6, 6)
        Their covariances (camera frame, left perturbation).
    tflange2tbase, vflange2vbase : array_like, shape (N, 4, 4)
        The readings.
    cam2vflange0, tbase2vbase0 : ndarray, shape (4, 4)
        Start values (``tbase2vbase0`` is the prior mean for ``base_link="prior"``).
    base_link : {"free", "prior", "fixed"}
    tbase2vbase_cov : ndarray, shape (6, 6), optional
        Needed for ``prior``.
    target_noise, vision_noise : ReadingNoise or None
    min_keep : int
    max_excluded_share : float

    Returns
    -------
    ShotScreening
    """
    F, C6, T, V = _shot_arrays(tflange2cam, cov6, tflange2tbase, vflange2vbase)
    n = F.shape[0]
    n_glob = 12 if base_link == "free" else 6
    Y_cov = None
    if base_link == "prior":
        Y_cov = _prior_cov(tbase2vbase_cov)
    keep = np.ones(n, dtype=bool)
    excluded: list[int] = []
    X, Y = np.asarray(cam2vflange0, dtype=np.float64), np.asarray(tbase2vbase0, dtype=np.float64)
    Y_ref = Y
    max_excluded = int(math.floor(max_excluded_share * n))
    unresolved = False
    while True:
        idx = np.nonzero(keep)[0]
        X, Y = pose_space_estimate(F[idx], C6[idx], T[idx], V[idx], X, Y if base_link == "free"
                                   else Y_ref, base_link, Y_cov)
        sig6, S, _, _ = _image_pose_noise(F[idx], C6[idx], T[idx], V[idx], X, Y, target_noise,
                                          vision_noise, n_glob)
        X, Y, r, J = pose_space_estimate(F[idx], S, T[idx], V[idx], X,
                                         Y if base_link == "free" else Y_ref, base_link, Y_cov,
                                         return_whitened=True)
        # leave-one-out (deleted) residuals from the hat matrix of the whitened linearisation
        JtJ_inv = np.linalg.pinv(J.T @ J)
        m_loo = np.empty(len(idx))
        for k in range(len(idx)):
            Jk = J[6 * k:6 * k + 6]
            H_kk = Jk @ JtJ_inv @ Jk.T
            rk = r[6 * k:6 * k + 6]
            m_loo[k] = float(rk @ np.linalg.solve(np.eye(6) - H_kk, rk))
        worst = int(np.argmax(m_loo))
        if m_loo[worst] <= SHOT_OUTLIER_M2:
            break
        if len(idx) - 1 < min_keep or len(excluded) + 1 > max_excluded:
            unresolved = True
            break
        keep[idx[worst]] = False
        excluded.append(int(idx[worst]))
    # every shot against the final kept set: kept ones by their deleted residual, excluded ones
    # directly (the chain does not contain them)
    Sig = np.zeros((6, 6)) if sig6 is None else np.diag(sig6 ** 2)
    st = np.diag(target_noise.sigma6() ** 2) if target_noise is not None else np.zeros((6, 6))
    sv = np.diag(vision_noise.sigma6() ** 2) if vision_noise is not None else np.zeros((6, 6))
    m2 = np.empty(n)
    disc = np.empty((n, 6))
    pos = {int(i): k for k, i in enumerate(idx)}
    for i in range(n):
        e, Ad = _flange_discrepancy(F[i], T[i], V[i], X, Y)
        disc[i] = e
        if i in pos:
            m2[i] = m_loo[pos[i]]
            continue
        Xi = invert_transform(X)
        vb2c = Xi @ invert_transform(V[i])
        At, Av = adjoint(vb2c @ Y), adjoint(vb2c)
        A_inv = np.linalg.inv(Ad)
        base = A_inv @ (C6[i] + At @ st @ At.T + Av @ sv @ Av.T) @ A_inv.T + Sig
        m2[i] = float(e @ np.linalg.solve(base, e))
    return ShotScreening(keep=keep, excluded=tuple(excluded), discrepancy_m2=m2,
                         discrepancy=disc, unresolved=unresolved, cam2vflange=X, tbase2vbase=Y)


def _check_inputs(observations, tflange2tbase, vflange2vbase, sigma_px):
    n = len(observations)
    T = np.asarray(tflange2tbase, dtype=np.float64).reshape(-1, 4, 4)
    V = np.asarray(vflange2vbase, dtype=np.float64).reshape(-1, 4, 4)
    if n == 0 or T.shape[0] != n or V.shape[0] != n:
        raise InputError(f"joint estimate: {n} observations, {T.shape[0]} target and "
                         f"{V.shape[0]} vision readings, expected the same positive number.")
    if sigma_px is None:
        sigma_px = [o.sigma_px for o in observations]
    s = np.asarray(sigma_px, dtype=np.float64).reshape(-1)
    if s.shape[0] != n:
        raise InputError(f"joint estimate: {s.shape[0]} edge-noise values for {n} shots.")
    bad = ~np.isfinite(s) | (s <= 0)
    if np.any(bad):
        i = int(np.nonzero(bad)[0][0])
        raise InputError(f"joint estimate: shot '{observations[i].image}' has edge noise "
                         f"sigma_px = {s[i]}, expected a positive number from its single-image "
                         f"fit.")
    for i, o in enumerate(observations):
        if o.n_inliers < 6:
            raise DegenerateError(f"joint estimate: shot '{o.image}' has {o.n_inliers} inlier edge "
                                  f"points, expected at least 6.")
    return T, V, s


def joint_estimate(observations: Sequence[FlangeObservation], tflange2tbase, vflange2vbase,
                   cam2vflange0, tbase2vbase0, *, base_link: str = "prior",
                   tbase2vbase_cov=None, edge_offsets0=None, sigma_px=None,
                   target_noise: ReadingNoise | None = ReadingNoise(),
                   vision_noise: ReadingNoise | None = ReadingNoise(),
                   measured_tflange2cam=None, measured_cov6=None,
                   image_pose_noise="auto", reading_noise: str = "estimate",
                   max_nfev: int = 50, edge_offset_priors=None) -> JointResult:
    """One maximum-likelihood fit over the edge points of all calibrate shots.

    Parameters
    ----------
    observations : sequence of FlangeObservation
        Edge points per shot (inlier masks from the single-image fit are kept).
    tflange2tbase, vflange2vbase : array_like, shape (N, 4, 4)
        The robots' readings per shot (mm).
    cam2vflange0 : ndarray, shape (4, 4)
        Start value (the paper fusion, or the A X = Y B closed form).
    tbase2vbase0 : ndarray, shape (4, 4)
        Start value; with ``base_link="prior"`` also the prior mean (the tracker's value).
    base_link : {"prior", "free", "fixed"}
        ``prior``: Gaussian prior with ``tbase2vbase_cov``; ``free``: estimated from the shots
        (tracker-free); ``fixed``: held at ``tbase2vbase0``.
    tbase2vbase_cov : ndarray, shape (6, 6), optional
        Left-perturbation covariance ``[rad, mm]`` of ``tbase2vbase0`` (needed for ``prior``).
    edge_offsets0 : array_like, shape (N,), optional
        Start values of the per-shot edge offsets δ (px), e.g. ``FlangePose.edge_offset_px``.
    edge_offset_priors : array_like, shape (N, 2), optional
        Per shot a Gaussian prior ``(mean, 1σ)`` on its edge offset (px), NaN for none (the
        offset free, as by default): for shots whose single-image fit held the offset at the
        rim's blur or at 0 (``FlangePose.edge_offset_held``: lit bores, whose edges would
        otherwise pull it and the distance with it).  A prior's mean is also its shot's start
        value.  The priors are independent; a bias common to one camera's predictions (on
        ray-traced views −0.03 px, ≈ 0.1 mm of range) does not average out over the shots.
    sigma_px : array_like, shape (N,), optional
        Per-shot edge noise 1σ (px); default ``observation.sigma_px``.
    target_noise, vision_noise : ReadingNoise or None
        1σ of each robot's reading; None treats the readings as exact.
    measured_tflange2cam : array_like, shape (N, 4, 4), optional
        Single-image flange poses; when given, :func:`pose_space_estimate` first moves the start
        to within the noise (the edge residuals are only meaningful within a few pixels).
    measured_cov6 : array_like, shape (N, 6, 6), optional
        Their covariances.
    image_pose_noise : "auto", None or (rotation_deg, translation_mm)
        1σ of an unmodelled error of each image's flange pose (right perturbation, flange frame;
        flange machining, edge bias), a per-shot nuisance with this prior. ``"auto"`` (default;
        needs ``measured_tflange2cam`` and ``measured_cov6``) estimates the two values from the
        shots' discrepancies with the chain beyond the images' own covariances and the readings'
        noise (zero when the shots agree; capped at ``MAX_IMAGE_POSE_SIGMA``): with at least
        ``MIN_SHOTS_FOR_READING_NOISE`` shots and a moving robot by REML together with the
        reading-noise factor and the single-image σ scale (:func:`noise_components`), otherwise
        by moments with the median over the shots. None: the images' edge noise is the whole
        story.
    reading_noise : {"estimate", "declared"}
        With ``image_pose_noise="auto"``: ``estimate`` (default) scales each moving robot's
        declared reading noise by the factor the shots' discrepancies support
        (:func:`noise_components`, REML); ``declared`` uses the declaration as given.
    max_nfev : int
        Iteration limit of the solver.

    Returns
    -------
    JointResult

    Raises
    ------
    InputError, DegenerateError
        Inconsistent inputs; a shot without edge points; a singular information matrix (the
        shots cannot determine the free parameters).
    """
    t_start = time.perf_counter()
    if base_link not in BASE_LINK_MODES:
        raise InputError(f"joint estimate: base_link is '{base_link}', expected one of "
                         f"{', '.join(BASE_LINK_MODES)}.")
    T, V, sig = _check_inputs(observations, tflange2tbase, vflange2vbase, sigma_px)
    X0 = np.asarray(cam2vflange0, dtype=np.float64)
    Y0 = np.asarray(tbase2vbase0, dtype=np.float64)
    Y_cov = None
    if base_link == "prior":
        if tbase2vbase_cov is None:
            raise InputError("joint estimate: base_link 'prior' needs tbase2vbase_cov (6×6).")
        Y_cov = _prior_cov(tbase2vbase_cov)
    if reading_noise not in ("estimate", "declared"):
        raise InputError(f"joint estimate: reading_noise is {reading_noise!r}, expected "
                         f"'estimate' or 'declared'.")
    Y_start = Y0
    reading_scale = (1.0, 1.0)
    inflation = None
    image_scale = 1.0
    image_scales = (1.0, 1.0)
    shot_m = np.full(len(observations), np.nan)
    sig_img = None
    capped = False
    if image_pose_noise not in ("auto", None):
        rd, tm = (float(v) for v in image_pose_noise)
        if not (np.isfinite(rd) and np.isfinite(tm) and rd > 0 and tm > 0):
            raise InputError(f"joint estimate: image_pose_noise is {image_pose_noise!r}, expected "
                             f"'auto', None or (rotation_deg, translation_mm) > 0.")
        sig_img = np.array([math.radians(rd)] * 3 + [tm] * 3)
    if measured_tflange2cam is not None:
        X0, Y_start = pose_space_estimate(measured_tflange2cam, measured_cov6, T, V, X0, Y0,
                                          base_link, Y_cov)
        C6 = None if measured_cov6 is None else \
            np.asarray(measured_cov6, dtype=np.float64).reshape(-1, 6, 6)
        use_reml = (reading_noise == "estimate" and len(observations) >= MIN_SHOTS_FOR_READING_NOISE
                    and ((target_noise is not None and _moves(T))
                         or (vision_noise is not None and _moves(V))))
        if image_pose_noise == "auto" and C6 is not None and not use_reml:
            # few shots: the moment estimate by the median, robust to one wrong shot (which the
            # leave-one-out screening cannot outvote with so few), readings as declared
            n_glob = 12 if base_link == "free" else 6
            for _ in range(2):
                sig_img, S, shot_m, capped = _image_pose_noise(
                    measured_tflange2cam, C6, T, V, X0, Y_start, target_noise, vision_noise,
                    n_glob)
                X0, Y_start = pose_space_estimate(measured_tflange2cam, S, T, V, X0, Y0,
                                                  base_link, Y_cov)
            sig_img, _, shot_m, capped = _image_pose_noise(
                measured_tflange2cam, C6, T, V, X0, Y_start, target_noise, vision_noise, n_glob)
        elif image_pose_noise == "auto" and C6 is not None:
            comp = noise_components(measured_tflange2cam, C6, T, V, X0,
                                    Y_start if base_link == "free" else Y0,
                                    base_link=base_link, tbase2vbase_cov=Y_cov,
                                    target_noise=target_noise, vision_noise=vision_noise,
                                    estimate_reading_noise=reading_noise == "estimate")
            X0, Y_start = comp.cam2vflange, comp.tbase2vbase
            sig_img, shot_m, capped = comp.image_pose_sigma6, comp.discrepancy_m2, comp.capped
            reading_scale = (comp.target_scale, comp.vision_scale)
            image_scale = comp.image_sigma_scale
            image_scales = comp.image_sigma_scales
            inflation = comp.variance_inflation()
            C6_levels = C6
            sig = sig * image_scale
            if target_noise is not None:
                target_noise = target_noise.scaled(comp.target_scale)
            if vision_noise is not None:
                vision_noise = vision_noise.scaled(comp.vision_scale)
        if base_link == "free":
            Y0 = Y_start
    # With a prior, the prior mean stays the reference of the Y parameters.
    if edge_offset_priors is not None and np.shape(edge_offset_priors) != (len(observations), 2):
        raise InputError(f"joint estimate: edge_offset_priors has shape "
                         f"{np.shape(edge_offset_priors)}, expected ({len(observations)}, 2): a "
                         f"(mean, 1σ) pair per shot.")
    prob = _Problem(observations, T, V, X0, Y0, base_link, Y_cov, sig, target_noise, vision_noise,
                    image_pose_sigma=sig_img, edge_offset_priors=edge_offset_priors)
    theta0 = np.zeros(prob.n_params)
    if base_link == "prior":
        theta0[prob.iy] = log_pose(Y_start, Y0)
    if edge_offsets0 is not None:
        d0 = np.asarray(edge_offsets0, dtype=np.float64).reshape(-1)
        theta0[prob.idelta] = np.where(np.isfinite(d0), d0, 0.0)
    theta0[prob.idelta[prob.off_shots]] = prob.off_mean
    theta, r, nfev, message = _levenberg_marquardt(prob, theta0, max_nfev)
    # Neighbouring edge points share noise (blur, edge filter): inflate each shot's σ by the
    # serial correlation of its residuals along the contours at the optimum, as the single-image
    # fit inflates its covariance, so both agree on what one image knows; then refit.
    from ..vision.refine import noise_correlation_factor

    corr = np.ones(prob.n)
    for i in range(prob.n):
        ri = r[prob.edge_start[i]:prob.edge_start[i + 1]] * prob.sigma[i]
        counts = prob.prepared[i].counts
        parts = np.split(ri, np.cumsum(counts)[:-1]) if len(counts) else []
        corr[i] = max(1.0, float(noise_correlation_factor(parts)))
    if np.any(corr > 1.0 + 1e-9):
        prob.sigma = prob.sigma * np.sqrt(corr)
        sig = prob.sigma
        theta, r, nfev2, message = _levenberg_marquardt(prob, theta, max_nfev)
        nfev += nfev2
    N, _ = prob.normal_equations(theta, r)
    glob = prob.ix if prob.iy is None else np.concatenate([prob.ix, prob.iy])
    # The noise levels estimated from the shots are uncertain themselves: the covariance is
    # that of the fit under the levels' posterior mean (sandwich), not under their estimates.
    N_noise = None if inflation is None else _noise_level_normal(prob, theta, N, inflation,
                                                                 C6_levels)
    cov_g = _marginal_covariance(N, glob, N_noise)
    cov = np.zeros((prob.n_params, prob.n_params))
    cov[np.ix_(glob, glob)] = cov_g
    dof = max(prob.n_edge_total - prob.n_params, 1)
    edge_r = r[:prob.n_edge_total]
    variance_factor = float(edge_r @ edge_r / dof)
    cov_scale = max(1.0, variance_factor)
    cov *= cov_scale
    Gx = exp_pose_jacobian(theta[prob.ix])
    cov_X = Gx @ cov[np.ix_(prob.ix, prob.ix)] @ Gx.T
    cov_Y = np.zeros((6, 6))
    cov_X_base = np.zeros((6, 6))
    if prob.iy is not None:
        Gy = exp_pose_jacobian(theta[prob.iy])
        cov_Y = Gy @ cov[np.ix_(prob.iy, prob.iy)] @ Gy.T
        if base_link == "prior":
            # the same fit with tbase2vbase held fixed: drop its rows and columns
            keep = np.setdiff1d(np.arange(prob.n_params), prob.iy)
            N_fixed = N[keep][:, keep].tocsc()
            N_noise_fixed = None if N_noise is None else N_noise[keep][:, keep].tocsc()
            pos = np.searchsorted(keep, prob.ix)
            cov_X_fixed = Gx @ (_marginal_covariance(N_fixed, pos, N_noise_fixed)
                                * cov_scale) @ Gx.T
            cov_X_base = cov_X - cov_X_fixed
    X, Y, Tc, Vc, et, ev, delta = prob.unpack(theta)
    F = prob.poses(theta)
    rms = np.empty(prob.n)
    for i, o in enumerate(prob.obs):
        e = edge_residuals(F[i], o, float(delta[i]))
        rms[i] = math.sqrt(float(np.mean(e * e)))
    rerr = np.zeros((prob.n, 12))
    if prob.n_gt:
        rerr[:, :6] = theta[prob.it][prob.gt]
    if prob.n_gv:
        rerr[:, 6:] = theta[prob.iv][prob.gv]
    seconds = time.perf_counter() - t_start
    log.debug("joint estimate: %d shots, %d edge points, %d parameters, %d evaluations, %.2f s, "
              "variance factor %.3f", prob.n, prob.n_edge_total, prob.n_params, nfev, seconds,
              variance_factor)
    return JointResult(
        cam2vflange=X, tbase2vbase=Y, cov_cam2vflange=0.5 * (cov_X + cov_X.T),
        cov_tbase2vbase=0.5 * (cov_Y + cov_Y.T),
        cov_cam2vflange_from_base_link=0.5 * (cov_X_base + cov_X_base.T),
        base_link_mode=base_link, tflange2cam=F, tflange2tbase=Tc, vflange2vbase=Vc,
        reading_errors_sigma=rerr, edge_offsets_px=np.asarray(delta).copy(), rms_px=rms,
        sigma_px=sig, variance_factor=variance_factor, cov_scale=cov_scale,
        image_pose_sigma=(None if sig_img is None else
                          (math.degrees(float(sig_img[0])), float(sig_img[3]))),
        image_pose_capped=bool(capped), shot_discrepancy=shot_m, noise_correlation=corr,
        reading_noise_scale=tuple(float(a) for a in reading_scale),
        image_sigma_scale=float(image_scale),
        target_noise=target_noise, vision_noise=vision_noise,
        n_points=prob.n_edge_total, nfev=int(nfev), seconds=seconds,
        message=message, noise_level_inflation=inflation,
        image_sigma_scales=tuple(float(c) for c in image_scales))


# --------------------------------------------------------------------------------------------
def synthetic_observation(camera, flange, flange2cam, rng: np.random.Generator,
                          sigma_px: float = 0.1, edge_offset_px: float = 0.0,
                          points_per_px: float = 1.0, image: str = "synthetic",
                          min_points: int = 24) -> FlangeObservation:
    """The forward model of the edge measurements: a :class:`FlangeObservation` from the truth.

    Samples every model circle of ``flange`` (outer rim and holes), projects it through
    ``camera`` (distortion included), shifts each point by ``edge_offset_px`` along the image
    normal towards the dark side (outwards for the rim, into the holes) and adds Gaussian noise
    of ``sigma_px`` along that normal. For tests and benchmarks that need exact ground truth
    without rendering.

    Parameters
    ----------
    camera : CameraModel
    flange : FlangeModel
    flange2cam : ndarray, shape (4, 4)
        True flange pose in the camera (mm).
    rng : numpy.random.Generator
    sigma_px : float
        Edge noise 1σ along the normal, px (also stored as the observation's ``sigma_px``).
    edge_offset_px : float
        True edge offset δ (px).
    points_per_px : float
        Sampling density along each projected contour.
    image : str
    min_points : int
        Minimum number of points per contour.
    """
    from ..vision.observation import make_contour_edges

    T = np.asarray(flange2cam, dtype=np.float64)
    contours = []
    for name, center, radius in flange.circles():
        bright_inside = name == "outer"
        # contour length in px, from a coarse projection
        phi = np.linspace(0, 2 * np.pi, 65)
        P = np.column_stack([center[0] + radius * np.cos(phi), center[1] + radius * np.sin(phi),
                             np.zeros_like(phi)])
        px = camera.project(P @ T[:3, :3].T + T[:3, 3])
        length = float(np.sum(np.linalg.norm(np.diff(px, axis=0), axis=1)))
        m = max(min_points, int(length * points_per_px))
        phi = rng.uniform(0, 2 * np.pi) + np.arange(m) * 2 * np.pi / m
        h = 1e-4
        pts = []
        for dphi in (0.0, h):
            Q = np.column_stack([center[0] + radius * np.cos(phi + dphi),
                                 center[1] + radius * np.sin(phi + dphi), np.zeros(m)])
            pts.append(camera.project(Q @ T[:3, :3].T + T[:3, 3]))
        px0, tangent = pts[0], pts[1] - pts[0]
        normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        # orient the normal outwards (away from the projected circle's centre side)
        Qo = np.column_stack([center[0] + 1.01 * radius * np.cos(phi),
                              center[1] + 1.01 * radius * np.sin(phi), np.zeros(m)])
        out_dir = camera.project(Qo @ T[:3, :3].T + T[:3, 3]) - px0
        normal *= np.sign(np.sum(normal * out_dir, axis=1))[:, None]
        dark = normal if bright_inside else -normal
        shift = edge_offset_px + rng.normal(scale=sigma_px, size=m)
        contours.append(make_contour_edges(camera, name, center, radius,
                                           px0 + dark * shift[:, None], bright_inside))
    return FlangeObservation(image=image, contours=tuple(contours), sigma_px=float(sigma_px))
