"""Public hand-eye solvers: ``A_i X = X B_i`` (relative motions) and ``A_i X = Y B_i`` (poses).

Both solvers start from a classical closed form implemented here in float64 (Tsai–Lenz, Park–
Martin, Horaud–Dornaika, Andreff, Daniilidis for AX=XB; Shah and Li for AX=YB), optionally reject
outliers by consensus over minimal subsets, and refine by weighted nonlinear least squares on
SE(3) with an analytic Jacobian, returning a linearised covariance on request. OpenCV's
``cv2.calibrateHandEye`` / ``cv2.calibrateRobotWorldHandEye`` serve as an independent cross-check
in the tests, not as the implementation.

Convention
----------
Transforms are 4×4 ``a2b`` matrices (``p_b = a2b @ p_a``), lengths in mm, rotations internally in
radians; angles in the returned ``info`` dictionaries are in degrees. Perturbations and
covariances are ``[rotation vector (rad), translation (mm)]`` applied on the left:
``X_true = exp_pose(delta) @ X_est``.

**AX = XB, eye in hand** (camera on the gripper / vision-robot flange, target fixed): with
``gripper2base_i`` read from the controller and ``target2cam_i`` from the camera,

- ``A = inv(gripper2base_j) @ gripper2base_i``  (``gripper_i2gripper_j``, gripper motion),
- ``B = target2cam_j @ inv(target2cam_i)``      (``cam_i2cam_j``, camera motion),
- ``X = cam2gripper``  (e.g. ``cam2vflange``).

:func:`handeye_motions` builds exactly these pairs; ``cv2.calibrateHandEye(R_gripper2base,
t_gripper2base, R_target2cam, t_target2cam)`` takes the absolute poses instead, forms the same
motions over all pairs ``i < j`` and returns ``cam2gripper``.
*Eye to hand* (camera fixed, target on the gripper): pass ``base2gripper`` in place of
``gripper2base``; ``X`` is then ``cam2base``.

**AX = YB, robot-world/hand-eye** (OpenCV's and Shah's form), absolute poses:

- ``A_i = world2cam_i`` (target pose seen by the camera), ``B_i = base2gripper_i``,
- ``X = base2world``, ``Y = gripper2cam``;  ``A_i @ X = Y @ B_i = base2cam_i``.

This is ``cv2.calibrateRobotWorldHandEye(R_world2cam, t_world2cam, R_base2gripper,
t_base2gripper) -> (R_base2world, t_base2world, R_gripper2cam, t_gripper2cam)`` with the same
argument order. For the project's dual-robot cell, :func:`dual_robot_poses` gives
``A_i = vbase2vflange_i``, ``B_i = tbase2cam_i`` so that ``X = tbase2vbase``, ``Y = cam2vflange``.
"""

from __future__ import annotations

import logging
from itertools import combinations
from math import comb

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import DegenerateError, InputError
from ..geometry.transforms import (
    exp_pose,
    invert_transform,
    log_pose,
    matrix_from_quaternion,
    orthonormalize,
    pose_std,
    quaternion_from_matrix,
    transform_from,
)

__all__ = [
    "AXXB_METHODS",
    "AXYB_METHODS",
    "solve_axxb",
    "solve_axyb",
    "relative_motions",
    "handeye_motions",
    "dual_robot_poses",
    "axxb_residuals",
    "axyb_residuals",
]

log = logging.getLogger(__name__)

#: Closed-form AX=XB methods (``method=`` of :func:`solve_axxb`).
AXXB_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
#: Closed-form AX=YB methods (``method=`` of :func:`solve_axyb`).
AXYB_METHODS = ("shah", "li")

#: Orthonormality tolerance for input rotations (text files often carry 6 decimals); inputs
#: within it are projected onto SO(3), beyond it they are rejected.
INPUT_ROTATION_TOL = 1e-4
#: A motion rotating less than this (deg) carries no rotation-axis information.
MIN_MOTION_ANGLE_DEG = 1.0
#: Rotation axes all within this angle (deg) of one line are "about one axis".
AXIS_SPREAD_DEG = 2.0
#: Median norm of a 3-vector with i.i.d. N(0, σ²) components, in units of σ (chi, 3 dof).
_CHI3_MEDIAN = 1.5381722544550522  # sqrt(scipy.stats.chi2.ppf(0.5, 3))
#: Inlier gate on the whitened 6-dof residual (rotation 3 + translation 3): χ²(6) at 99.9 %.
_INLIER_CHI2 = 22.457744484825323  # scipy.stats.chi2.ppf(0.999, 6)
# Floors of the estimated residual noise: keep the weighted problem well conditioned on exact
# (noise-free) data, where any positive weighting gives the same answer.
_SIGMA_ROT_FLOOR = 1e-9   # rad
_SIGMA_TRANS_FLOOR = 1e-6  # mm


# --------------------------------------------------------------------------------------------
# input handling
def _check_stack(T, name: str) -> np.ndarray:
    """Validate an (N, 4, 4) stack of rigid transforms; return a float64 copy on SO(3)."""
    arr = np.asarray(T, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise InputError(f"{name} has shape {arr.shape}, expected (N, 4, 4) homogeneous "
                         "transforms.")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0, 0])
        raise InputError(f"{name}[{bad}] contains NaN or infinite values.")
    last = np.abs(arr[:, 3, :] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    if np.any(last > 1e-9):
        bad = int(np.argmax(last))
        raise InputError(f"{name}[{bad}] has last row {arr[bad, 3].tolist()}, expected "
                         "[0, 0, 0, 1].")
    R = arr[:, :3, :3]
    ortho = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad_mask = (ortho > INPUT_ROTATION_TOL) | (det < 0)
    if np.any(bad_mask):
        bad = int(np.argmax(bad_mask))
        raise InputError(f"{name}[{bad}] rotation part is not a proper rotation matrix "
                         f"(orthonormality error {ortho[bad]:.2g}, det {det[bad]:.4f}); "
                         f"expected R.T @ R = I within {INPUT_ROTATION_TOL:g} and det +1.")
    out = arr.copy()
    out[:, :3, :3] = Rotation.from_matrix(R).as_matrix()  # nearest rotation, float64
    return out


def _check_weights(weights, n: int) -> np.ndarray:
    if weights is None:
        return np.ones(n)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.size != n:
        raise InputError(f"weights has {w.size} entries, expected one per motion/pose ({n}).")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InputError("weights must be finite and non-negative.")
    if np.count_nonzero(w) == 0:
        raise InputError("weights are all zero; at least some motions must count.")
    return w


def _split(T: np.ndarray):
    return T[:, :3, :3], T[:, :3, 3]


def _skew_stack(v: np.ndarray) -> np.ndarray:
    """[v]× for each row of ``v`` (N, 3) -> (N, 3, 3)."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _inv_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian of SO(3) at rotation vectors ``phi`` (N, 3) -> (N, 3, 3).

    ``log(Exp(u) Exp(phi)) = phi + J_l^{-1}(phi) u + O(|u|²)``.
    """
    theta = np.linalg.norm(phi, axis=-1)
    K = _skew_stack(phi)
    small = theta < 1e-5
    th = np.where(small, 1.0, theta)
    coef = np.where(small, 1.0 / 12.0,
                    1.0 / th ** 2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th)))
    return np.eye(3) - 0.5 * K + coef[:, None, None] * (K @ K)


# --------------------------------------------------------------------------------------------
# degeneracy
def _rotation_diversity(R: np.ndarray, what: str) -> None:
    """Raise DegenerateError unless the rotations ``R`` (N, 3, 3) span two axes."""
    rotvec = Rotation.from_matrix(R).as_rotvec()
    angle = np.linalg.norm(rotvec, axis=1)
    moving = angle > np.radians(MIN_MOTION_ANGLE_DEG)
    if not np.any(moving):
        raise DegenerateError(
            f"{what}: no motion rotates by more than {MIN_MOTION_ANGLE_DEG:g}° (pure "
            "translations): rotate the robot about at least two different axes.")
    axes = rotvec[moving] / angle[moving, None]
    # the principal line through the axes (sign-free: n and -n are the same axis)
    principal = np.linalg.svd(axes, full_matrices=False)[2][0]
    dev = np.degrees(np.arctan2(np.linalg.norm(np.cross(axes, principal), axis=1),
                                np.abs(axes @ principal)))
    if dev.max() < AXIS_SPREAD_DEG:
        raise DegenerateError(
            f"{what}: the rotations are all about one axis (within {AXIS_SPREAD_DEG:g}°): "
            "rotate about a second axis.")


def _check_axxb_motion(A: np.ndarray, w: np.ndarray) -> None:
    used = w > 0
    n = int(np.count_nonzero(used))
    if n < 2:
        raise DegenerateError(
            f"AX=XB needs at least 2 relative motions with non-parallel rotation axes, got {n}: "
            "add motions that rotate about two different axes.")
    _rotation_diversity(A[used, :3, :3], "AX=XB motions A")


def _check_axyb_motion(A: np.ndarray, w: np.ndarray) -> None:
    used = np.flatnonzero(w > 0)
    if used.size < 3:
        raise DegenerateError(
            f"AX=YB needs at least 3 poses with rotations about two different axes, got "
            f"{used.size}: add poses.")
    R = A[used, :3, :3]
    # relative rotations between the poses (a few anchors keep it O(N))
    anchors = used[:: max(1, used.size // 8)][:8]
    rel = [np.swapaxes(A[anchors, :3, :3][k][None], 1, 2) @ R
           for k in range(anchors.size)]
    _rotation_diversity(np.concatenate(rel), "AX=YB poses A (relative rotations)")


# --------------------------------------------------------------------------------------------
# closed forms, AX = XB
def _translation_axxb(RA, tA, tB, RX, w):
    """Least-squares ``t_X`` from ``(R_A - I) t_X = R_X t_B - t_A``."""
    sw = np.sqrt(w)[:, None, None]
    M = (sw * (RA - np.eye(3))).reshape(-1, 3)
    rhs = (sw[:, :, 0] * (tB @ RX.T - tA)).reshape(-1)
    return np.linalg.lstsq(M, rhs, rcond=None)[0]


def _quat_vec_parts(R):
    return quaternion_from_matrix(R)  # (N, 4), w >= 0


def _rotation_tsai(RA, RB, w):
    # modified Rodrigues vectors P = 2 sin(θ/2) n; skew(Pa + Pb) g = Pb - Pa for the Gibbs
    # vector g = tan(θx/2) nx of R_X (Tsai & Lenz 1989, eq. 12, from the Cayley transform)
    Pa = 2.0 * _quat_vec_parts(RA)[:, 1:]
    Pb = 2.0 * _quat_vec_parts(RB)[:, 1:]
    sw = np.sqrt(w)[:, None]
    M = (sw[:, :, None] * _skew_stack(Pa + Pb)).reshape(-1, 3)
    rhs = (sw * (Pb - Pa)).reshape(-1)
    g = np.linalg.lstsq(M, rhs, rcond=None)[0]
    q = np.concatenate([[1.0], g]) / np.sqrt(1.0 + g @ g)
    return matrix_from_quaternion(q)


def _procrustes(P, Q, w):
    """Rotation R minimising Σ w |P_i - R Q_i|² (Kabsch, det-corrected)."""
    H = (w[:, None] * P).T @ Q
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def _rotation_park(RA, RB, w):
    # log(R_A) = R_X log(R_B): orthogonal Procrustes on the rotation vectors (Park & Martin 1994)
    alpha = Rotation.from_matrix(RA).as_rotvec()
    beta = Rotation.from_matrix(RB).as_rotvec()
    return _procrustes(alpha, beta, w)


def _qmat_left(p):
    """(N, 4, 4) matrices with L(p) q = p ⊗ q, quaternions (w, x, y, z)."""
    w_, x, y, z = p.T
    return np.stack([np.stack([w_, -x, -y, -z], -1), np.stack([x, w_, -z, y], -1),
                     np.stack([y, z, w_, -x], -1), np.stack([z, -y, x, w_], -1)], 1)


def _qmat_right(p):
    """(N, 4, 4) matrices with R(p) q = q ⊗ p."""
    w_, x, y, z = p.T
    return np.stack([np.stack([w_, -x, -y, -z], -1), np.stack([x, w_, z, -y], -1),
                     np.stack([y, -z, w_, x], -1), np.stack([z, y, -x, w_], -1)], 1)


def _rotation_horaud(RA, RB, w):
    # min Σ w |q_a ⊗ q - q ⊗ q_b|² over unit q: smallest eigenvector (Horaud & Dornaika 1995)
    M = _qmat_left(_quat_vec_parts(RA)) - _qmat_right(_quat_vec_parts(RB))
    S = np.einsum("n,nji,njk->ik", w, M, M)
    q = np.linalg.eigh(S)[1][:, 0]
    return matrix_from_quaternion(q / np.linalg.norm(q))


def _axxb_andreff(RA, tA, RB, tB, w):
    # linear in [vec(R_X), t_X] (column-major vec), Andreff, Horaud & Espiau 2001:
    # (I ⊗ R_A - R_B^T ⊗ I) vec(R_X) = 0,  (R_A - I) t_X - (t_B^T ⊗ I) vec(R_X) = -t_A
    n = RA.shape[0]
    I3 = np.eye(3)
    rows = np.zeros((n, 12, 12))
    rhs = np.zeros((n, 12))
    for i in range(n):
        rows[i, :9, :9] = np.kron(I3, RA[i]) - np.kron(RB[i].T, I3)
        rows[i, 9:, :9] = -np.kron(tB[i][None, :], I3)
        rows[i, 9:, 9:] = RA[i] - I3
        rhs[i, 9:] = -tA[i]
    sw = np.sqrt(w)[:, None]
    sol = np.linalg.lstsq((sw[:, :, None] * rows).reshape(-1, 12), (sw * rhs).reshape(-1),
                          rcond=None)[0]
    V = sol[:9].reshape(3, 3, order="F")
    det = np.linalg.det(V)
    if abs(det) < 1e-12:
        raise DegenerateError("AX=XB (andreff): the linear system gives no rotation; the "
                              "motions do not determine X.")
    RX = orthonormalize(V * (np.sign(det) / abs(det) ** (1.0 / 3.0)))
    # the translation of the joint solution, as the method defines it
    return transform_from(RX, sol[9:])


def _dual_quaternion(R, t):
    """(N, 4) real and (N, 4) dual parts of the unit dual quaternions of (R, t)."""
    q = _quat_vec_parts(R)
    tq = np.concatenate([np.zeros((t.shape[0], 1)), t], axis=1)
    qd = 0.5 * np.einsum("nij,nj->ni", _qmat_left(tq), q)
    return q, qd


def _axxb_daniilidis(RA, tA, RB, tB, w):
    # a ⊗ x = x ⊗ b for unit dual quaternions; per motion 6 rows on x = [q, q'] (8,)
    # (Daniilidis 1999, eq. 31): [[a-b, [a+b]x, 0, 0], [a'-b', [a'+b']x, a-b, [a+b]x]]
    qa, qad = _dual_quaternion(RA, tA)
    qb, qbd = _dual_quaternion(RB, tB)
    a, ad, b, bd = qa[:, 1:], qad[:, 1:], qb[:, 1:], qbd[:, 1:]
    n = RA.shape[0]
    S = np.zeros((n, 6, 8))
    S[:, :3, 0] = a - b
    S[:, :3, 1:4] = _skew_stack(a + b)
    S[:, 3:, 0] = ad - bd
    S[:, 3:, 1:4] = _skew_stack(ad + bd)
    S[:, 3:, 4] = a - b
    S[:, 3:, 5:8] = _skew_stack(a + b)
    S *= np.sqrt(w)[:, None, None]
    Vt = np.linalg.svd(S.reshape(-1, 8))[2]
    v7, v8 = Vt[-2], Vt[-1]
    u1, d1, u2, d2 = v7[:4], v7[4:], v8[:4], v8[4:]
    # x = l1 v7 + l2 v8 with |q| = 1 and q·q' = 0; s = l1 / l2 solves a s² + b s + c = 0
    qa_, qb_, qc_ = u1 @ d1, u1 @ d2 + u2 @ d1, u2 @ d2
    if abs(qa_) < 1e-12 * max(abs(qb_), abs(qc_), 1e-300):
        roots = [-qc_ / qb_] if abs(qb_) > 0 else [0.0]
    else:
        disc = np.sqrt(max(qb_ * qb_ - 4.0 * qa_ * qc_, 0.0))
        roots = [(-qb_ + disc) / (2 * qa_), (-qb_ - disc) / (2 * qa_)]
    norms = [s * s * (u1 @ u1) + 2 * s * (u1 @ u2) + u2 @ u2 for s in roots]
    k = int(np.argmax(norms))
    if not norms[k] > 0:
        raise DegenerateError("AX=XB (daniilidis): no unit dual quaternion in the null space; "
                              "the motions do not determine X.")
    l2 = 1.0 / np.sqrt(norms[k])
    l1 = roots[k] * l2
    q = l1 * u1 + l2 * u2
    qd = l1 * d1 + l2 * d2
    nq = np.linalg.norm(q)
    q, qd = q / nq, qd / nq
    qconj = q * [1.0, -1.0, -1.0, -1.0]
    t = 2.0 * (_qmat_left(qd[None])[0] @ qconj)[1:]
    return transform_from(matrix_from_quaternion(q), t)


def _closed_form_axxb(A, B, w, method):
    RA, tA = _split(A)
    RB, tB = _split(B)
    if method == "andreff":
        return _axxb_andreff(RA, tA, RB, tB, w)
    if method == "daniilidis":
        return _axxb_daniilidis(RA, tA, RB, tB, w)
    rot = {"tsai": _rotation_tsai, "park": _rotation_park, "horaud": _rotation_horaud}[method]
    RX = rot(RA, RB, w)
    return transform_from(RX, _translation_axxb(RA, tA, tB, RX, w))


# --------------------------------------------------------------------------------------------
# closed forms, AX = YB
def _rotation_from_vec(v):
    """Nearest rotation to the 3×3 reshaped (column-major) vector, scaled to det +1 first."""
    V = v.reshape(3, 3, order="F")
    det = np.linalg.det(V)
    if abs(det) < 1e-12:
        raise DegenerateError("AX=YB: the linear system gives no rotation; the poses do not "
                              "determine X and Y.")
    return orthonormalize(V * (np.sign(det) / abs(det) ** (1.0 / 3.0)))


def _translation_axyb(RA, tA, tB, RY, w):
    """Least-squares ``[t_X, t_Y]`` from ``R_A t_X - t_Y = R_Y t_B - t_A``."""
    n = RA.shape[0]
    M = np.concatenate([RA, -np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)
    sw = np.sqrt(w)
    rhs = (tB @ RY.T - tA) * sw[:, None]
    sol = np.linalg.lstsq((M * sw[:, None, None]).reshape(-1, 6), rhs.reshape(-1),
                          rcond=None)[0]
    return sol[:3], sol[3:]


def _axyb_shah(RA, tA, RB, tB, w):
    # vec(R_Y) = (R_B ⊗ R_A) vec(R_X): top singular pair of K = Σ w R_B ⊗ R_A (Shah 2013)
    K = np.einsum("n,nij,nkl->ikjl", w, RB, RA).reshape(9, 9)
    U, _, Vt = np.linalg.svd(K)
    RX = _rotation_from_vec(Vt[0])
    RY = _rotation_from_vec(U[:, 0])
    tX, tY = _translation_axyb(RA, tA, tB, RY, w)
    return transform_from(RX, tX), transform_from(RY, tY)


def _axyb_li(RA, tA, RB, tB, w):
    # one linear system in [vec(R_X), vec(R_Y), t_X, t_Y] (Li, Wang & Wu 2010):
    # (I ⊗ R_A) vec(R_X) - (R_B^T ⊗ I) vec(R_Y) = 0,
    # R_A t_X - (t_B^T ⊗ I) vec(R_Y) - t_Y = -t_A
    n = RA.shape[0]
    I3 = np.eye(3)
    rows = np.zeros((n, 12, 24))
    rhs = np.zeros((n, 12))
    for i in range(n):
        rows[i, :9, :9] = np.kron(I3, RA[i])
        rows[i, :9, 9:18] = -np.kron(RB[i].T, I3)
        rows[i, 9:, 9:18] = -np.kron(tB[i][None, :], I3)
        rows[i, 9:, 18:21] = RA[i]
        rows[i, 9:, 21:24] = -I3
        rhs[i, 9:] = -tA[i]
    sw = np.sqrt(w)[:, None]
    sol = np.linalg.lstsq((sw[:, :, None] * rows).reshape(-1, 24), (sw * rhs).reshape(-1),
                          rcond=None)[0]
    RX = _rotation_from_vec(sol[:9])
    RY = _rotation_from_vec(sol[9:18])
    return transform_from(RX, sol[18:21]), transform_from(RY, sol[21:24])


def _closed_form_axyb(A, B, w, method):
    RA, tA = _split(A)
    RB, tB = _split(B)
    return {"shah": _axyb_shah, "li": _axyb_li}[method](RA, tA, RB, tB, w)


# --------------------------------------------------------------------------------------------
# residuals and Jacobians
def axxb_residuals(A, B, X) -> tuple[np.ndarray, np.ndarray]:
    """Per-motion residuals of ``A_i X = X B_i``.

    Parameters
    ----------
    A, B : ndarray, shape (N, 4, 4)
        Relative motions (see :func:`solve_axxb`).
    X : ndarray, shape (4, 4)

    Returns
    -------
    rotation : ndarray, shape (N, 3)
        ``log(R_A R_X R_B^T R_X^T)``, rotation vectors in rad.
    translation : ndarray, shape (N, 3)
        ``(R_A t_X + t_A) - (R_X t_B + t_X)`` in mm: the translation of ``A X`` minus that of
        ``X B``, in the frame of ``A``'s destination.
    """
    RA, tA = _split(np.asarray(A, dtype=np.float64))
    RB, tB = _split(np.asarray(B, dtype=np.float64))
    RX, tX = X[:3, :3], X[:3, 3]
    E = RA @ RX @ np.swapaxes(RB, 1, 2) @ RX.T
    rot = Rotation.from_matrix(E).as_rotvec()
    trans = RA @ tX + tA - tB @ RX.T - tX
    return rot, trans


def axyb_residuals(A, B, X, Y) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose residuals of ``A_i X = Y B_i``.

    Returns
    -------
    rotation : ndarray, shape (N, 3)
        ``log(R_A R_X R_B^T R_Y^T)`` in rad.
    translation : ndarray, shape (N, 3)
        ``(R_A t_X + t_A) - (R_Y t_B + t_Y)`` in mm (frame of ``A``'s destination).
    """
    RA, tA = _split(np.asarray(A, dtype=np.float64))
    RB, tB = _split(np.asarray(B, dtype=np.float64))
    RX, tX = X[:3, :3], X[:3, 3]
    RY, tY = Y[:3, :3], Y[:3, 3]
    E = RA @ RX @ np.swapaxes(RB, 1, 2) @ RY.T
    rot = Rotation.from_matrix(E).as_rotvec()
    trans = RA @ tX + tA - tB @ RY.T - tY
    return rot, trans


def _axxb_jacobian(A, B, X, rot):
    """d[rot; trans]/d[ω, v] of X's left perturbation: (N, 6, 6)."""
    RA, _ = _split(A)
    RB, tB = _split(B)
    RX, tX = X[:3, :3], X[:3, 3]
    E = RA @ RX @ np.swapaxes(RB, 1, 2) @ RX.T
    n = A.shape[0]
    J = np.zeros((n, 6, 6))
    J[:, :3, :3] = _inv_left_jacobian(rot) @ (RA - E)
    RAmI = RA - np.eye(3)
    J[:, 3:, :3] = -RAmI @ _skew_stack(tX)[None] + _skew_stack(tB @ RX.T)
    J[:, 3:, 3:] = RAmI
    return J


def _axyb_jacobian(A, B, X, Y, rot):
    """d[rot; trans]/d[ωx, vx, ωy, vy]: (N, 6, 12)."""
    RA, _ = _split(A)
    RB, tB = _split(B)
    RX, tX = X[:3, :3], X[:3, 3]
    RY, tY = Y[:3, :3], Y[:3, 3]
    E = RA @ RX @ np.swapaxes(RB, 1, 2) @ RY.T
    Jl = _inv_left_jacobian(rot)
    n = A.shape[0]
    J = np.zeros((n, 6, 12))
    J[:, :3, 0:3] = Jl @ RA
    J[:, :3, 6:9] = -Jl @ E
    J[:, 3:, 0:3] = -RA @ _skew_stack(tX)[None]
    J[:, 3:, 3:6] = RA
    J[:, 3:, 6:9] = _skew_stack(tB @ RY.T + tY)
    J[:, 3:, 9:12] = -np.eye(3)
    return J


# --------------------------------------------------------------------------------------------
# weighted nonlinear least squares on SE(3) with an errors-in-variables noise model
#
# Noise model: every A_i and every B_i is the true transform perturbed on the left by an
# isotropic 6-vector [ω (rad), v (mm)], per-axis variances a = σ_Ar², c_A = σ_At² for A and
# b = σ_Br², c_B = σ_Bt² for B. To first order the residual r_i = [rot; trans] then has
#   Cov_rr = (a + b) I,   Cov_rt = a [p]x + b [q]x,
#   Cov_tt = a [p]x [p]xᵀ + b [q]x [q]xᵀ + (c_A + c_B) I,
# with p = t(A_i X) (the lever arm of A's rotation noise) and q = R_Y t_B (R_X t_B for AX=XB),
# the lever arm of B's. Only c = c_A + c_B is identifiable; (a, b, c) are estimated by
# maximum likelihood from the residuals unless given, alternating with the pose update.
def _check_sigma(sigma):
    """(a, b, c) variance components from the user's pose-noise model, or None."""
    if sigma is None:
        return None
    s = np.asarray(sigma, dtype=np.float64)
    if s.shape == (2,):
        s = np.vstack([s, s])
    if s.shape != (2, 2) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise InputError("sigma must be (rotation_deg, translation_mm) for both A and B, or "
                         "((rotation_deg_A, translation_mm_A), (rotation_deg_B, "
                         "translation_mm_B)), all positive.")
    ra, rb = np.radians(s[:, 0])
    return np.array([ra ** 2, rb ** 2, s[0, 1] ** 2 + s[1, 1] ** 2])


def _lever_arms(kind, A, B, state, noise_side):
    """Lever arms of A's and B's rotation noise in the translation residual, each (N, 3).

    ``p = R_A t_X + t_A`` for noise on the left of A (``A_meas = exp(δ) A``), ``R_A t_X``
    on the right (``A_meas = A exp(δ)``); ``q = R t_B`` (R = R_X for AX=XB, R_Y for AX=YB) on
    the left of B, 0 on the right.
    """
    RA, tA = _split(A)
    _, tB = _split(B)
    X = state[0]
    R2 = X[:3, :3] if kind == "axxb" else state[1][:3, :3]
    p = RA @ X[:3, 3] + (tA if noise_side[0] == "left" else 0.0)
    q = tB @ R2.T if noise_side[1] == "left" else np.zeros_like(tB)
    return p, q


def _check_noise_side(noise_side):
    if isinstance(noise_side, str) and noise_side == "auto":
        return "auto"
    ok = (isinstance(noise_side, (tuple, list)) and len(noise_side) == 2
          and all(side in ("left", "right") for side in noise_side))
    if not ok:
        raise InputError(f"noise_side {noise_side!r} is not valid, expected 'auto' or a pair "
                         "of 'left' / 'right' for A and B, e.g. ('left', 'right').")
    return tuple(noise_side)


def _residual_cov(P, Q, comps):
    """(N, 6, 6) residual covariance from the skew matrices of the lever arms (N, 3, 3)."""
    a, b, c = comps
    n = P.shape[0]
    cov = np.zeros((n, 6, 6))
    cov[:, :3, :3] = (a + b) * np.eye(3)
    cross = a * P + b * Q
    cov[:, :3, 3:] = cross
    cov[:, 3:, :3] = np.swapaxes(cross, 1, 2)
    cov[:, 3:, 3:] = (a * P @ np.swapaxes(P, 1, 2) + b * Q @ np.swapaxes(Q, 1, 2)
                      + c * np.eye(3))
    return cov


_COMP_FLOORS = np.array([_SIGMA_ROT_FLOOR ** 2, _SIGMA_ROT_FLOOR ** 2, _SIGMA_TRANS_FLOOR ** 2])


def _component_matrices(P, Q):
    """The (N, 6, 6) matrices M_a, M_b, M_c with Cov = a M_a + b M_b + c M_c."""
    return (_residual_cov(P, Q, (1.0, 0.0, 0.0)), _residual_cov(P, Q, (0.0, 1.0, 0.0)),
            _residual_cov(P, Q, (0.0, 0.0, 1.0)))


def _update_components(r, J, P, Q, w, comps, tol=1e-10, max_sweeps=100):
    """Variance components (a, b, c) by REML Fisher scoring (Förstner's estimator).

    With ``Cov = Σ θ_k M_k``, whitening ``L`` (``Lᵀ L = Cov⁻¹``), ``M̃_k = L M_k Lᵀ``,
    whitened residuals ``r̃`` and Jacobian ``J̃``, ``N = J̃ᵀ J̃`` and ``T_k = J̃ᵀ M̃_k J̃``:
    the REML score is ``g_k = ½ (r̃ᵀ M̃_k r̃ − tr M̃_k + tr N⁻¹ T_k)`` and the expected
    information ``F_kl = ½ (tr M̃_k M̃_l − 2 tr N⁻¹ J̃ᵀ M̃_k M̃_l J̃ + tr N⁻¹ T_k N⁻¹ T_l)``,
    all sums over the block-diagonal items (O(N p²)). The ``tr N⁻¹ …`` terms are the
    residual degrees of freedom the parameters absorb, so the estimate is unbiased although
    they absorb translation and rotation residuals unequally. A scoring step that would make
    a component non-positive is replaced by the multiplicative (always positive) step
    ``θ_k ← θ_k · r̃ᵀ M̃_k r̃ / (tr M̃_k − tr N⁻¹ T_k)``.

    ``r`` (N, 6) residuals, ``J`` (N, 6, P) their unwhitened Jacobian.
    """
    mats = _component_matrices(P, Q)
    comps = np.array(comps, dtype=np.float64)
    inv_w = 1.0 / w[:, None, None]
    for _ in range(max_sweeps):
        cov = sum(c * M for c, M in zip(comps, mats)) * inv_w
        L = np.linalg.inv(np.linalg.cholesky(cov))
        Lt = np.swapaxes(L, 1, 2)
        rw = np.einsum("nij,nj->ni", L, r)
        Jw = L @ J
        JwT = np.swapaxes(Jw, 1, 2)
        Jf = Jw.reshape(-1, J.shape[-1])
        Ninv = np.linalg.pinv(Jf.T @ Jf)
        Mw = [L @ (M * inv_w) @ Lt for M in mats]
        MJ = [Mk @ Jw for Mk in Mw]                      # (N, 6, P)
        T = [(JwT @ MJk).sum(axis=0) for MJk in MJ]      # (P, P)
        quad = np.array([np.sum(rw * (Mk @ rw[..., None])[..., 0]) for Mk in Mw])
        tr_m = np.array([np.trace(Mk, axis1=1, axis2=2).sum() for Mk in Mw])
        tr_nt = np.array([np.sum(Ninv * Tk.T) for Tk in T])
        g = 0.5 * (quad - tr_m + tr_nt)
        F = np.empty((3, 3))
        for k in range(3):
            for m in range(k, 3):
                t1 = np.sum(Mw[k] * np.swapaxes(Mw[m], 1, 2))
                t2 = np.sum(Ninv * (np.swapaxes(MJ[k], 1, 2) @ MJ[m]).sum(axis=0).T)
                t3 = np.sum((Ninv @ T[k]) * (Ninv @ T[m]).T)
                F[k, m] = F[m, k] = 0.5 * (t1 - 2.0 * t2 + t3)
        try:
            new = comps + np.linalg.solve(F, g)
        except np.linalg.LinAlgError:
            new = np.full(3, -1.0)
        if np.any(new <= _COMP_FLOORS):
            new = comps * quad / np.maximum(tr_m - tr_nt, 1e-12 * np.abs(quad) + 1e-300)
        new = np.maximum(new, _COMP_FLOORS)
        done = np.all(np.abs(np.log(new / comps)) < tol)
        comps = new
        if done:
            break
    return comps


def _initial_components(rot, trans, w, P, Q):
    """Moment estimate of (a, b, c) to start the ML search: rotation noise split evenly."""
    wm = w / np.mean(w)
    s_r2 = max(np.sum(wm * np.sum(rot ** 2, 1)) / (3 * rot.shape[0]), _SIGMA_ROT_FLOOR ** 2)
    s_t2 = max(np.sum(wm * np.sum(trans ** 2, 1)) / (3 * trans.shape[0]),
               _SIGMA_TRANS_FLOOR ** 2)
    lever2 = np.mean(np.sum(P ** 2, axis=(1, 2)) + np.sum(Q ** 2, axis=(1, 2))) / 6.0
    return np.array([s_r2 / 2, s_r2 / 2, max(s_t2 - s_r2 / 2 * lever2, 0.1 * s_t2)])


def _whitening(cov, w):
    """Per-item whitening matrices ``W_i`` with ``W_i Cov_i W_iᵀ = I / w_i``."""
    L = np.linalg.cholesky(cov)
    return np.linalg.inv(L) * np.sqrt(w)[:, None, None]


def _lm(residual_fn, jacobian_fn, state, apply_fn, white, max_iter=60):
    """Levenberg–Marquardt with relinearisation at the current estimate (exact Jacobian at 0).

    ``residual_fn(state) -> (rot (N,3), trans (N,3))``; ``jacobian_fn(state, rot) -> (N,6,P)``;
    ``apply_fn(state, delta) -> state``; ``white`` (N, 6, 6) whitens each residual. Returns
    the state, final whitened residual vector, whitened Jacobian and the iteration count.
    """
    def whitened(s):
        rot, trans = residual_fn(s)
        r = np.einsum("nij,nj->ni", white, np.concatenate([rot, trans], axis=1))
        return rot, r.reshape(-1)

    def jacobian(s, rot):
        J = white @ jacobian_fn(s, rot)
        return J.reshape(-1, J.shape[-1])

    rot, r = whitened(state)
    cost = r @ r
    lam = 1e-4
    it = 0
    for it in range(1, max_iter + 1):
        J = jacobian(state, rot)
        JtJ_diag = np.maximum(np.sum(J * J, axis=0), 1e-300)
        improved = False
        for _ in range(12):
            aug = np.vstack([J, np.diag(np.sqrt(lam * JtJ_diag))])
            rhs = np.concatenate([-r, np.zeros(J.shape[1])])
            delta = np.linalg.lstsq(aug, rhs, rcond=None)[0]
            cand = apply_fn(state, delta)
            rot_c, r_c = whitened(cand)
            cost_c = r_c @ r_c
            if cost_c <= cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        rel_drop = (cost - cost_c) / max(cost, 1e-300)
        state, rot, r, cost = cand, rot_c, r_c, cost_c
        lam = max(lam / 10.0, 1e-12)
        # converged when the cost no longer drops (to machine precision) or the step is tiny
        # in whitened units (a fraction 1e-10 of the parameter's 1σ)
        if rel_drop < 1e-14 or np.max(np.abs(delta) * np.sqrt(JtJ_diag)) < 1e-10:
            break
    return state, r, jacobian(state, rot), it


def _covariance(J):
    """(JᵀJ)⁻¹ by SVD (pseudo-inverse on a rank-deficient problem)."""
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    inv = np.where(s > s[0] * 1e-12, 1.0 / np.maximum(s, 1e-300) ** 2, 0.0)
    return (Vt.T * inv) @ Vt


def _state_change(new, old):
    """Largest rotation (rad) and translation (mm) change between two states."""
    d = np.array([log_pose(n, o) for n, o in zip(new, old)])
    return np.abs(d[:, :3]).max(), np.abs(d[:, 3:]).max()


def _refine(kind, A, B, state, w, comps_user, noise_side):
    """Refine ``state`` (tuple of transforms) for AX=XB (``kind='axxb'``) or AX=YB."""
    used = w > 0
    Au, Bu, wu = A[used], B[used], w[used]
    if kind == "axxb":
        def res_u(s):
            return axxb_residuals(Au, Bu, s[0])

        def jac_u(s, rot):
            return _axxb_jacobian(Au, Bu, s[0], rot)

        def apply(s, d):
            return (exp_pose(d[:6]) @ s[0],)
    else:
        def res_u(s):
            return axyb_residuals(Au, Bu, s[0], s[1])

        def jac_u(s, rot):
            return _axyb_jacobian(Au, Bu, s[0], s[1], rot)

        def apply(s, d):
            return (exp_pose(d[:6]) @ s[0], exp_pose(d[6:]) @ s[1])
    n_params = 6 * len(state)

    def skews(s):
        p, q = _lever_arms(kind, Au, Bu, s, noise_side)
        return _skew_stack(p), _skew_stack(q)

    def stacked(s):
        return np.concatenate(res_u(s), axis=1)

    P, Q = skews(state)
    if comps_user is not None:
        comps = comps_user
    else:
        comps = _initial_components(*res_u(state), wu, P, Q)
        comps = _update_components(stacked(state), jac_u(state, res_u(state)[0]), P, Q, wu,
                                   comps)
    # iteratively reweighted: the weights depend on X (lever arms) and on the estimated noise;
    # alternate pose updates at fixed weights with weight updates until both settle (a fixed
    # point: the result does not depend on the closed form it started from)
    iterations = 0
    for _ in range(40):
        white = _whitening(_residual_cov(P, Q, comps), wu)
        new_state, r, J, it = _lm(res_u, jac_u, state, apply, white)
        iterations += it
        d_rot, d_trans = _state_change(new_state, state)
        state = new_state
        P, Q = skews(state)
        new_comps = comps
        if comps_user is None:
            new_comps = _update_components(stacked(state), jac_u(state, res_u(state)[0]), P, Q,
                                           wu, comps)
        settled = (d_rot < 1e-12 and d_trans < 1e-9
                   and np.all(np.abs(np.log(new_comps / comps)) < 1e-6))
        comps = new_comps
        if settled:
            break
    white = _whitening(_residual_cov(P, Q, comps), wu)
    r = np.einsum("nij,nj->ni", white, stacked(state)).reshape(-1)
    J = (white @ jac_u(state, res_u(state)[0])).reshape(-1, n_params)
    dof = max(r.size - n_params, 1)
    chi2_red = float(r @ r / dof)
    return state, {"components": comps, "covariance": _covariance(J), "chi2_reduced": chi2_red,
                   "iterations": iterations,
                   "log_likelihood": _restricted_log_likelihood(P, Q, comps, wu, r, J)}


def _restricted_log_likelihood(P, Q, comps, w, r_white, J_white) -> float:
    """Restricted (REML) log-likelihood of a noise model, constants dropped, from its lever-arm
    skews ``P``, ``Q``, components ``comps``, weights ``w`` and the residuals and Jacobian
    whitened by it (flattened): the same residuals under another ``noise_side`` compare by it
    (the same number of parameters)."""
    cov = _residual_cov(P, Q, comps) / w[:, None, None]
    return -0.5 * (float(np.sum(np.linalg.slogdet(cov)[1])) + float(r_white @ r_white)
                   + float(np.linalg.slogdet(J_white.T @ J_white)[1]))


# --------------------------------------------------------------------------------------------
# robust consensus
def _robust_scale(r_norm, n, m):
    """Per-component σ from the median norm of 3-vector residuals (LMedS small-sample factor)."""
    return float(np.median(r_norm)) / _CHI3_MEDIAN * (1.0 + 5.0 / max(n - m, 1))


def _angles(E):
    """Geodesic angles (rad) of rotation matrices ``E`` (..., 3, 3), accurate near 0 and π."""
    vee = np.stack([E[..., 2, 1] - E[..., 1, 2], E[..., 0, 2] - E[..., 2, 0],
                    E[..., 1, 0] - E[..., 0, 1]], -1)
    return np.arctan2(0.5 * np.linalg.norm(vee, axis=-1),
                      0.5 * (np.trace(E, axis1=-2, axis2=-1) - 1.0))


def _batched_orthonormalize(M):
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def _line_angles_deg(u, v):
    """Angle (deg) between the lines along unit vectors ``u`` and ``v`` (rows)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1),
                                 np.abs(np.sum(u * v, axis=-1))))


def _hypotheses_axxb(A, B, subsets):
    """Park's closed form on each pair of motions (K, 2); degenerate pairs dropped."""
    RA, tA = _split(A)
    RB, tB = _split(B)
    alpha = Rotation.from_matrix(RA).as_rotvec()
    beta = Rotation.from_matrix(RB).as_rotvec()
    ang = np.linalg.norm(alpha, axis=1)
    axes = alpha / np.maximum(ang, 1e-300)[:, None]
    i, j = subsets[:, 0], subsets[:, 1]
    thr = np.radians(MIN_MOTION_ANGLE_DEG)
    ok = (ang[i] > thr) & (ang[j] > thr) & (_line_angles_deg(axes[i], axes[j]) > AXIS_SPREAD_DEG)
    i, j = i[ok], j[ok]
    H = alpha[i][:, :, None] * beta[i][:, None, :] + alpha[j][:, :, None] * beta[j][:, None, :]
    RX = _batched_orthonormalize(H)
    M = np.concatenate([RA[i] - np.eye(3), RA[j] - np.eye(3)], axis=1)
    rhs = np.concatenate([np.einsum("kab,kb->ka", RX, tB[i]) - tA[i],
                          np.einsum("kab,kb->ka", RX, tB[j]) - tA[j]], axis=1)
    tX = np.linalg.solve(np.swapaxes(M, 1, 2) @ M, np.einsum("kba,kb->ka", M, rhs)[..., None])
    return RX, tX[..., 0]


def _hypotheses_axyb(A, B, subsets):
    """Shah's closed form on each triple of poses (K, 3); degenerate triples dropped."""
    RA, tA = _split(A)
    RB, tB = _split(B)
    i0, i1, i2 = subsets.T
    rel1 = np.swapaxes(RA[i0], 1, 2) @ RA[i1]
    rel2 = np.swapaxes(RA[i0], 1, 2) @ RA[i2]
    r1 = Rotation.from_matrix(rel1).as_rotvec()
    r2 = Rotation.from_matrix(rel2).as_rotvec()
    a1, a2 = np.linalg.norm(r1, axis=1), np.linalg.norm(r2, axis=1)
    thr = np.radians(MIN_MOTION_ANGLE_DEG)
    ok = (a1 > thr) & (a2 > thr)
    ok[ok] = _line_angles_deg(r1[ok] / a1[ok, None], r2[ok] / a2[ok, None]) > AXIS_SPREAD_DEG
    sub = subsets[ok]
    K = np.einsum("hnij,hnkl->hikjl", RB[sub], RA[sub]).reshape(-1, 9, 9)
    U, _, Vt = np.linalg.svd(K)

    def to_rotation(v):
        V = np.swapaxes(v.reshape(-1, 3, 3), 1, 2)  # column-major vec
        det = np.linalg.det(V)
        V = V * (np.sign(det) / np.maximum(np.abs(det), 1e-300) ** (1.0 / 3.0))[:, None, None]
        return _batched_orthonormalize(V), np.abs(det) > 1e-12

    RX, okx = to_rotation(Vt[:, 0, :])
    RY, oky = to_rotation(U[:, :, 0])
    keep = okx & oky
    sub, RX, RY = sub[keep], RX[keep], RY[keep]
    m = sub.shape[1]
    M = np.concatenate([RA[sub], -np.broadcast_to(np.eye(3), (sub.shape[0], m, 3, 3))], axis=3)
    M = M.reshape(-1, 3 * m, 6)
    rhs = (np.einsum("kab,knb->kna", RY, tB[sub]) - tA[sub]).reshape(-1, 3 * m)
    sol = np.linalg.solve(np.swapaxes(M, 1, 2) @ M, np.einsum("kba,kb->ka", M, rhs)[..., None])
    return RX, sol[:, :3, 0], RY, sol[:, 3:, 0]


def _consensus(kind, A, B, w, rng, n_hyp):
    """Best minimal-subset hypothesis by normalised median residuals (LMedS-like)."""
    used = np.flatnonzero(w > 0)
    n = used.size
    m = 2 if kind == "axxb" else 3
    if comb(n, m) <= n_hyp:
        subsets = np.array(list(combinations(range(n), m)), dtype=int).reshape(-1, m)
    else:
        subsets = np.sort(np.array([rng.choice(n, size=m, replace=False)
                                    for _ in range(n_hyp)]), axis=1)
    Au, Bu = A[used], B[used]
    RA, tA = _split(Au)
    RB, tB = _split(Bu)
    RBt = np.swapaxes(RB, 1, 2)[None]
    if kind == "axxb":
        RX, tX = _hypotheses_axxb(Au, Bu, subsets)
        E = RA[None] @ RX[:, None] @ RBt @ np.swapaxes(RX, 1, 2)[:, None]
        trans = (np.einsum("nab,kb->kna", RA, tX) + tA[None]
                 - np.einsum("kab,nb->kna", RX, tB) - tX[:, None])
    else:
        RX, tX, RY, tY = _hypotheses_axyb(Au, Bu, subsets)
        E = RA[None] @ RX[:, None] @ RBt @ np.swapaxes(RY, 1, 2)[:, None]
        trans = (np.einsum("nab,kb->kna", RA, tX) + tA[None]
                 - np.einsum("kab,nb->kna", RY, tB) - tY[:, None])
    if RX.shape[0] == 0:
        raise DegenerateError(f"robust {kind.upper()}: no minimal subset of {m} "
                              f"{'motions' if kind == 'axxb' else 'poses'} has rotations about "
                              "two different axes: add motions about a second axis.")
    med_r = np.median(_angles(E), axis=1)
    med_t = np.median(np.linalg.norm(trans, axis=2), axis=1)
    # each channel normalised by its best achievable median, so neither unit dominates
    score = (med_r / max(med_r.min(), _SIGMA_ROT_FLOOR)
             + med_t / max(med_t.min(), _SIGMA_TRANS_FLOOR))
    k = int(np.argmin(score))
    if kind == "axxb":
        return (transform_from(RX[k], tX[k]),)
    return transform_from(RX[k], tX[k]), transform_from(RY[k], tY[k])


def _inliers(kind, A, B, state, w, m):
    rot, trans = (axxb_residuals(A, B, state[0]) if kind == "axxb"
                  else axyb_residuals(A, B, *state))
    rn, tn = np.linalg.norm(rot, axis=1), np.linalg.norm(trans, axis=1)
    used = w > 0
    n = int(np.count_nonzero(used))
    s_r = max(_robust_scale(rn[used], n, m), _SIGMA_ROT_FLOOR)
    s_t = max(_robust_scale(tn[used], n, m), _SIGMA_TRANS_FLOOR)
    d2 = (rn / s_r) ** 2 + (tn / s_t) ** 2
    return used & (d2 < _INLIER_CHI2)


def _robust_fit(kind, A, B, w, method, rng, n_hyp, refine, sigma, noise_side):
    """Consensus, then refit on inliers and re-classify until the inlier set is stable."""
    m = 2 if kind == "axxb" else 3
    state = _consensus(kind, A, B, w, rng, n_hyp)
    inl = _inliers(kind, A, B, state, w, m)
    info = {}
    for _ in range(5):
        wi = np.where(inl, w, 0.0)
        check = _check_axxb_motion if kind == "axxb" else _check_axyb_motion
        check(A, wi)
        used = wi > 0
        if kind == "axxb":
            state = (_closed_form_axxb(A[used], B[used], wi[used], method),)
        else:
            state = _closed_form_axyb(A[used], B[used], wi[used], method)
        if refine:
            state, info = _refine(kind, A, B, state, wi, sigma, noise_side)
        new_inl = _inliers(kind, A, B, state, w, m)
        if np.array_equal(new_inl, inl):
            break
        inl = new_inl
    return state, inl, info


# --------------------------------------------------------------------------------------------
# public API
def _summary(kind, A, B, state, w, inliers, method_label, refine_info):
    rot, trans = (axxb_residuals(A, B, state[0]) if kind == "axxb"
                  else axyb_residuals(A, B, *state))
    rot_deg = np.degrees(np.linalg.norm(rot, axis=1))
    trans_mm = np.linalg.norm(trans, axis=1)
    sel = inliers & (w > 0)
    info = {
        "method": method_label,
        "n": int(A.shape[0]),
        "n_inliers": int(np.count_nonzero(sel)),
        "inliers": inliers.copy(),
        "residual_rotation_deg": rot_deg,
        "residual_translation_mm": trans_mm,
        "residual_rms_deg": float(np.sqrt(np.mean(rot_deg[sel] ** 2))),
        "residual_rms_mm": float(np.sqrt(np.mean(trans_mm[sel] ** 2))),
        "refined": bool(refine_info),
    }
    if refine_info:
        cov = refine_info["covariance"]
        info.update({
            "covariance": cov,
            # the pose-noise model used: per-axis 1σ of A's and B's left perturbations (the
            # translation noise is split evenly: only the sum of the variances is identifiable)
            "noise_rotation_deg_A": float(np.degrees(np.sqrt(refine_info["components"][0]))),
            "noise_rotation_deg_B": float(np.degrees(np.sqrt(refine_info["components"][1]))),
            "noise_translation_mm": float(np.sqrt(refine_info["components"][2] / 2.0)),
            "chi2_reduced": refine_info["chi2_reduced"],
            "iterations": refine_info["iterations"],
            "log_likelihood": refine_info["log_likelihood"],
        })
        names = ("X", "Y")
        for k, T in enumerate(state):
            info[f"std_{names[k]}"] = pose_std(T, cov[6 * k:6 * k + 6, 6 * k:6 * k + 6])
    return info


def _check_problem(A, B, method, methods, problem: str, noun: str, weights, sigma, noise_side):
    """Validated ``(A, B, weights, sigma, noise_side)`` of an AX=XB / AX=YB call."""
    A = _check_stack(A, "A")
    B = _check_stack(B, "B")
    if A.shape[0] != B.shape[0]:
        raise InputError(f"A has {A.shape[0]} {noun} but B has {B.shape[0]}; expected one B "
                         "per A.")
    if method not in methods:
        raise InputError(f"method '{method}' is unknown for {problem}, expected one of "
                         f"{', '.join(methods)}.")
    return (A, B, _check_weights(weights, A.shape[0]), _check_sigma(sigma),
            _check_noise_side(noise_side))


def solve_axxb(A, B, method: str = "park", robust: bool = False, refine: bool = True,
               weights=None, return_info: bool = False, sigma=None,
               noise_side=("left", "right"), rng: np.random.Generator | None = None,
               robust_hypotheses: int = 300):
    """Solve ``A_i X = X B_i`` for the rigid transform ``X`` from relative motions.

    Parameters
    ----------
    A : ndarray, shape (N, 4, 4)
        Motions of the first rigid body, ``gripper_i2gripper_j = inv(gripper2base_j) @
        gripper2base_i`` for a camera on the gripper (see :func:`handeye_motions`).
    B : ndarray, shape (N, 4, 4)
        Corresponding motions of the second body, ``cam_i2cam_j = target2cam_j @
        inv(target2cam_i)``.
    method : {"tsai", "park", "horaud", "andreff", "daniilidis"}
        Closed-form solver that gives the estimate (and the start of the refinement).
    robust : bool
        Reject outlier motions: best of up to ``robust_hypotheses`` minimal subsets (2 motions,
        Park) by normalised median residual, inliers within the 99.9 % χ²(6) gate of the
        whitened residual with the scale taken from the median (LMedS), then refit on the
        inliers and re-classify until the inlier set is stable.
    refine : bool
        Refine by nonlinear least squares over SE(3) (left perturbation of X, analytic
        Jacobian) of the residuals ``log(R_A R_X R_B^T R_X^T)`` (rad) and
        ``R_A t_X + t_A - R_X t_B - t_X`` (mm), each motion's 6-vector whitened by its full
        covariance propagated from the pose-noise model (``sigma``, ``noise_side``): rotation
        noise reaches the translation residual through lever arms, so the weighting is
        errors-in-variables, not a fixed rotation/translation ratio.
    weights : ndarray, shape (N,), optional
        Non-negative relative weight of each motion (inverse relative variance).
    return_info : bool
        Also return a dictionary: ``method``, ``inliers`` (N,) bool, per-motion residuals
        ``residual_rotation_deg``/``residual_translation_mm`` (N,), ``residual_rms_deg``,
        ``residual_rms_mm`` (inliers), and after refinement ``covariance`` (6, 6) of X's left
        perturbation ``[rad, mm]``, ``std_X`` (:func:`~flangecal.geometry.transforms.pose_std`),
        the noise model used (``noise_rotation_deg_A``, ``noise_rotation_deg_B``,
        ``noise_translation_mm`` per axis, the translation variance split evenly between A
        and B because only their sum is identifiable) and ``chi2_reduced``.
    sigma : (float, float) or ((float, float), (float, float)), optional
        Pose-noise model: per-axis 1σ of the rotation (deg) and translation (mm) perturbation
        of every ``A_i`` and ``B_i`` (one pair for both, or one pair each). ``None`` estimates
        the rotation variances of A and B and the summed translation variance by maximum
        likelihood (variance components, alternated with the pose update to a fixed point, so
        the result does not depend on the closed form it started from).
    noise_side : (str, str) or "auto"
        Where the noise enters A and B: ``"left"`` for ``A_meas = exp(δ) @ A`` (noise in the
        destination frame, e.g. a ``target2cam`` measured by the camera), ``"right"`` for
        ``A_meas = A @ exp(δ)`` (noise in the source frame, e.g. the inverse of a controller
        pose). The default ``("left", "right")`` fits the motions of :func:`handeye_motions`
        best in simulation; it only moves the lever arms of the rotation noise. ``"auto"``
        chooses among ``NOISE_SIDES`` by the restricted likelihood of the refined fit, as
        :func:`solve_axyb` does by default (for motions, whose noise comes from two poses each,
        no side is exact, and on Tabb's real data the default predicts held-out poses better).
    rng : numpy.random.Generator, optional
        Source of the random minimal subsets when ``robust`` and there are more than
        ``robust_hypotheses`` pairs; ``None`` uses ``np.random.default_rng(0)`` (reproducible).
    robust_hypotheses : int
        Number of minimal subsets tried by the robust option.

    Returns
    -------
    X : ndarray, shape (4, 4)
        ``cam2gripper`` for the eye-in-hand motions above (generally: the transform with
        ``A_i X = X B_i``).
    info : dict
        Only with ``return_info=True``.

    Raises
    ------
    InputError
        Shapes other than (N, 4, 4), different N, non-finite values, or matrices whose rotation
        part is not a proper rotation (orthonormality error > 1e-4 or det < 0).
    DegenerateError
        Fewer than 2 motions, pure translations, or all rotations about one axis (within 2°):
        X is then not determined, and no estimate is returned.

    Convention
    ----------
    ``A`` and ``B`` are relative motions in the ``a2b`` convention, lengths in mm (both in the
    same unit). The linearised covariance treats the motions as independent; motions built
    from shared absolute poses are correlated, so it is optimistic: in simulation (15 poses)
    the mean normalised squared error is ~10 instead of 6 for consecutive pairs (σ ~1.3× too
    small) and ~50 for all pairs (σ ~3× too small). For an uncertainty, prefer
    :func:`solve_axyb` on the absolute poses, whose covariance is consistent. Tsai's method is
    singular for a rotation of X near 180°. cv2 equivalent:
    ``cv2.calibrateHandEye(R_gripper2base, t_gripper2base, R_target2cam, t_target2cam,
    method=cv2.CALIB_HAND_EYE_PARK)`` on the absolute poses equals
    ``solve_axxb(*handeye_motions(gripper2base, target2cam, pairs="all"), method="park",
    refine=False)``.
    """
    A, B, w, sig, side = _check_problem(A, B, method, AXXB_METHODS, "AX=XB", "motions",
                                        weights, sigma, noise_side)
    _check_axxb_motion(A, w)
    (X,), info = _solve("axxb", A, B, w, method, robust, refine, sig, side, rng,
                        robust_hypotheses, return_info)
    return (X, info) if return_info else X


def solve_axyb(A, B, method: str = "shah", robust: bool = False, refine: bool = True,
               weights=None, return_info: bool = False, sigma=None,
               noise_side="auto", rng: np.random.Generator | None = None,
               robust_hypotheses: int = 300):
    """Solve ``A_i X = Y B_i`` for the rigid transforms ``X`` and ``Y`` from absolute poses.

    Parameters
    ----------
    A : ndarray, shape (N, 4, 4)
        ``world2cam_i`` in OpenCV's robot-world/hand-eye form (target pose from the camera);
        ``vbase2vflange_i`` for the dual-robot cell (see :func:`dual_robot_poses`).
    B : ndarray, shape (N, 4, 4)
        ``base2gripper_i`` (inverse of the controller's flange pose); ``tbase2cam_i`` for the
        dual-robot cell.
    method : {"shah", "li"}
        Closed-form solver: Shah's Kronecker/SVD rotation then least-squares translation, or
        Li's single linear system.
    robust, refine, weights, sigma, rng, robust_hypotheses
        As in :func:`solve_axxb`; the minimal subsets here are 3 poses (Shah), the residuals
        ``log(R_A R_X R_B^T R_Y^T)`` (rad) and ``R_A t_X + t_A - R_Y t_B - t_Y`` (mm).
    noise_side : "auto" or (str, str)
        As in :func:`solve_axxb`. ``"auto"`` (default) lets the data choose: the refined fit
        with ``("left", "right")`` (``world2cam`` noisy in the camera frame, ``base2gripper``
        the inverse of a controller reading noisy in the base frame), then the restricted
        (REML) likelihood of the other three pairs of ``NOISE_SIDES`` at that fit, each with its
        own noise levels; every pair scoring at least as high is fitted in its own right and
        the most likely fit wins, a later pair needing ``AUTO_SIDE_MARGIN`` more; noise-free
        data keep the first (``info["noise_side"]``, ``info["noise_side_log_likelihood"]``).
        The choice matters where the poses come from images of a distant target: their image
        position is sharp, so their rotation error turns them about the target, not the
        camera — noise on the right of ``world2cam``. On Tabb & Ahmad Yousef's real data
        (target ≈ 2 m away) the likelihood prefers the camera's noise on the right by 291 log
        units, the held-out camera position error falls from 6.0 to 3.8 mm and
        ``gripper2cam`` moves from 40 to 25 mm of the authors' own estimate
        (docs/handeye.md); on simulated cells whose noise is on the left it keeps
        ``("left", "right")`` (120 of 120 cells). About twice the time of one fixed side.
        Without refinement the side plays no part.
    return_info : bool
        Also return the dictionary described in :func:`solve_axxb`; ``covariance`` is (12, 12)
        over ``[δX (rad, mm), δY (rad, mm)]`` and there are ``std_X`` and ``std_Y``.

    Returns
    -------
    X : ndarray, shape (4, 4)
        ``base2world`` (OpenCV form) / ``tbase2vbase`` (dual-robot form).
    Y : ndarray, shape (4, 4)
        ``gripper2cam`` (OpenCV form) / ``cam2vflange`` (dual-robot form).
    info : dict
        Only with ``return_info=True``.

    Raises
    ------
    InputError
        As in :func:`solve_axxb`.
    DegenerateError
        Fewer than 3 poses, no relative rotation (pure translations), or all relative rotations
        about one axis (within 2°).

    Convention
    ----------
    ``A_i @ X`` and ``Y @ B_i`` are the same transform (``base2cam_i`` in OpenCV's form). cv2
    equivalent: ``cv2.calibrateRobotWorldHandEye(R_world2cam, t_world2cam, R_base2gripper,
    t_base2gripper, method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)`` returns ``(R_X, t_X, R_Y,
    t_Y)`` of ``solve_axyb(world2cam, base2gripper, method="shah", refine=False)``.
    """
    A, B, w, sig, side = _check_problem(A, B, method, AXYB_METHODS, "AX=YB", "poses",
                                        weights, sigma, noise_side)
    _check_axyb_motion(A, w)
    (X, Y), info = _solve("axyb", A, B, w, method, robust, refine, sig, side, rng,
                          robust_hypotheses, return_info)
    return (X, Y, info) if return_info else (X, Y)


#: The noise sides ``noise_side="auto"`` chooses from, in order of preference (the first also
#: taken without refinement).
NOISE_SIDES = (("left", "right"), ("right", "right"), ("left", "left"), ("right", "left"))
#: Log-likelihood units by which a later side of ``NOISE_SIDES`` must beat an earlier one (3:
#: "strong" evidence on Kass & Raftery's scale): a side the data cannot tell (e.g. one pose's
#: noise level estimated at its floor, equal likelihoods to rounding) stays at the earlier one.
AUTO_SIDE_MARGIN = 3.0


def _solve(kind: str, A, B, w, method: str, robust: bool, refine: bool, sig, side, rng,
           robust_hypotheses: int, with_info: bool):
    """:func:`_solve_side` with ``side`` "auto" resolved (see :func:`solve_axyb`): the fit
    with the first of ``NOISE_SIDES``; each other side's restricted likelihood at that fit (its
    own noise levels estimated); every side that scores at least the first's likelihood there
    fitted in its own right; of those fits (the same inliers or more), the most likely, an
    earlier side of ``NOISE_SIDES`` kept unless a later one beats it by ``AUTO_SIDE_MARGIN``
    (a side the data cannot tell, e.g. a noise level at its floor, stays at the first). A closed
    form has no noise model: without refinement the first side."""
    if side != "auto":
        return _solve_side(kind, A, B, w, method, robust, refine, sig, side, rng,
                           robust_hypotheses, with_info)
    if robust and rng is None:
        rng = np.random.default_rng(0)
    seed = None if rng is None else rng.bit_generator.state
    first, first_info = _solve_side(kind, A, B, w, method, robust, refine, sig, NOISE_SIDES[0],
                                    rng, robust_hypotheses, with_info or refine)
    if not refine:
        return first, first_info
    if _at_noise_floor(first_info):
        # exact data: no noise to locate (the floors' likelihoods differ by artefacts only)
        a, b = NOISE_SIDES[0]
        return first, (dict(first_info, noise_side_log_likelihood={
            f"{a}/{b}": first_info["log_likelihood"]}) if with_info else None)
    w_in = np.where(first_info["inliers"], w, 0.0)
    # screening: every side at the first fit
    lik = {NOISE_SIDES[0]: first_info["log_likelihood"]}
    for candidate in NOISE_SIDES[1:]:
        try:
            lik[candidate] = _side_log_likelihood(kind, A, B, first, w_in, sig, candidate)
        except np.linalg.LinAlgError:  # a noise model that cannot be whitened: not a candidate
            lik[candidate] = -np.inf
    best, best_info = first, first_info
    for candidate in NOISE_SIDES[1:]:
        if not lik[candidate] >= first_info["log_likelihood"]:
            continue
        if seed is not None:  # the same minimal subsets as the first fit
            rng.bit_generator.state = seed
        fit, info = _solve_side(kind, A, B, w, method, robust, refine, sig, candidate, rng,
                                robust_hypotheses, True)
        lik[candidate] = info["log_likelihood"]  # at its own optimum
        if (info["n_inliers"] >= first_info["n_inliers"]
                and info["log_likelihood"] > best_info["log_likelihood"] + AUTO_SIDE_MARGIN):
            best, best_info = fit, info
    if not with_info:
        return best, None
    return best, dict(best_info, noise_side_log_likelihood={
        f"{a}/{b}": v for (a, b), v in lik.items()})


def _at_noise_floor(info) -> bool:
    """Every estimated noise level of a refined fit at its floor (noise-free data)."""
    rot_floor = np.degrees(_SIGMA_ROT_FLOOR) * 1.01
    return (info["noise_rotation_deg_A"] <= rot_floor and info["noise_rotation_deg_B"] <= rot_floor
            and info["noise_translation_mm"] <= _SIGMA_TRANS_FLOOR * 1.01)


def _side_log_likelihood(kind, A, B, state, w, comps_user, noise_side) -> float:
    """Restricted log-likelihood (as :func:`_refine` reports it) of the residuals at ``state``
    under ``noise_side``, with the noise levels estimated for that side (or ``comps_user``)."""
    used = w > 0
    Au, Bu, wu = A[used], B[used], w[used]
    rot, trans = (axxb_residuals(Au, Bu, state[0]) if kind == "axxb"
                  else axyb_residuals(Au, Bu, *state))
    J = (_axxb_jacobian(Au, Bu, state[0], rot) if kind == "axxb"
         else _axyb_jacobian(Au, Bu, state[0], state[1], rot))
    p, q = _lever_arms(kind, Au, Bu, state, noise_side)
    P, Q = _skew_stack(p), _skew_stack(q)
    r = np.concatenate([rot, trans], axis=1)
    if comps_user is not None:
        comps = comps_user
    else:
        comps = _update_components(r, J, P, Q, wu, _initial_components(rot, trans, wu, P, Q))
    white = _whitening(_residual_cov(P, Q, comps), wu)
    return _restricted_log_likelihood(P, Q, comps, wu,
                                      np.einsum("nij,nj->ni", white, r).reshape(-1),
                                      (white @ J).reshape(-1, J.shape[-1]))


def _solve_side(kind: str, A, B, w, method: str, robust: bool, refine: bool, sig, side, rng,
                robust_hypotheses: int, with_info: bool):
    """The unknowns of ``kind`` ("axxb": (X,), "axyb": (X, Y)) and, if ``with_info``, the info
    summary (else None): a robust consensus fit, or the closed form on the weighted motions,
    each optionally refined."""
    label = method
    refine_info = {}
    if robust:
        rng = np.random.default_rng(0) if rng is None else rng
        unknowns, inliers, refine_info = _robust_fit(kind, A, B, w, method, rng,
                                                     int(robust_hypotheses), refine, sig, side)
        label += " robust"
    else:
        used = w > 0
        closed_form = _closed_form_axxb if kind == "axxb" else _closed_form_axyb
        unknowns = closed_form(A[used], B[used], w[used], method)
        unknowns = (unknowns,) if kind == "axxb" else tuple(unknowns)
        inliers = used
        if refine:
            unknowns, refine_info = _refine(kind, A, B, unknowns, w, sig, side)
    if refine:
        label += "+refine"
    unknowns = tuple(unknowns)
    if not with_info:
        return unknowns, None
    info = _summary(kind, A, B, unknowns, w, inliers, label, refine_info)
    if refine:
        info["noise_side"] = side
    return unknowns, info


# --------------------------------------------------------------------------------------------
# building the inputs
def _pair_indices(n: int, pairs) -> np.ndarray:
    if isinstance(pairs, str):
        if pairs == "consecutive":
            return np.column_stack([np.arange(n - 1), np.arange(1, n)]).astype(int)
        if pairs == "all":
            idx = np.array(list(combinations(range(n), 2)), dtype=int)
            return idx.reshape(-1, 2)
        raise InputError(f"pairs '{pairs}' is unknown, expected 'consecutive', 'all' or an "
                         "(M, 2) array of pose indices.")
    idx = np.asarray(pairs)
    if idx.ndim != 2 or idx.shape[1] != 2 or not np.issubdtype(idx.dtype, np.integer):
        raise InputError(f"pairs has shape {idx.shape}, expected 'consecutive', 'all' or an "
                         "(M, 2) integer array of pose indices.")
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise InputError(f"pairs refers to pose {int(idx.max())}, but there are {n} poses.")
    return idx.astype(int)


def relative_motions(poses, pairs="consecutive", direction: str = "moving2fixed",
                     return_pairs: bool = False):
    """Relative motions between absolute poses, in the form AX=XB expects.

    Parameters
    ----------
    poses : ndarray, shape (N, 4, 4)
        Absolute poses of a moving frame: ``moving_i2fixed`` (e.g. ``gripper2base``) when
        ``direction="moving2fixed"``, or ``fixed2moving`` (e.g. ``target2cam``) when
        ``direction="fixed2moving"``.
    pairs : {"consecutive", "all"} or ndarray, shape (M, 2)
        Which pose pairs ``(i, j)`` to use: ``(k, k+1)``, every ``i < j`` (OpenCV's choice), or
        explicit indices.
    direction : {"moving2fixed", "fixed2moving"}
        Direction of ``poses`` as above.
    return_pairs : bool
        Also return the (M, 2) index pairs.

    Returns
    -------
    motions : ndarray, shape (M, 4, 4)
        ``moving_i2moving_j``: ``inv(P_j) @ P_i`` for ``moving2fixed`` poses ``P``, and
        ``P_j @ inv(P_i)`` for ``fixed2moving`` poses.
    pairs : ndarray, shape (M, 2)
        Only with ``return_pairs=True``.

    Convention
    ----------
    ``motion @ p_moving_i = p_moving_j`` for a point fixed in the ``fixed`` frame: the motion
    maps the coordinates the point had in the moving frame at pose ``i`` to those at ``j``.
    """
    P = _check_stack(poses, "poses")
    if direction not in ("moving2fixed", "fixed2moving"):
        raise InputError(f"direction '{direction}' is unknown, expected 'moving2fixed' or "
                         "'fixed2moving'.")
    idx = _pair_indices(P.shape[0], pairs)
    if direction == "fixed2moving":
        motions = P[idx[:, 1]] @ invert_transform(P[idx[:, 0]])
    else:
        motions = invert_transform(P[idx[:, 1]]) @ P[idx[:, 0]]
    return (motions, idx) if return_pairs else motions


def handeye_motions(gripper2base, target2cam, pairs="consecutive"):
    """``(A, B)`` for :func:`solve_axxb` from absolute eye-in-hand poses (X = ``cam2gripper``).

    Parameters
    ----------
    gripper2base : ndarray, shape (N, 4, 4)
        Flange (gripper) poses in the robot base, as the controller reports them, mm.
    target2cam : ndarray, shape (N, 4, 4)
        Target (or flange-target) poses in the camera frame, mm.
    pairs : {"consecutive", "all"} or ndarray, shape (M, 2)
        See :func:`relative_motions`.

    Returns
    -------
    A : ndarray, shape (M, 4, 4)
        ``inv(gripper2base_j) @ gripper2base_i``.
    B : ndarray, shape (M, 4, 4)
        ``target2cam_j @ inv(target2cam_i)``.

    Convention
    ----------
    For a camera fixed in the world and the target on the gripper (eye to hand), pass
    ``base2gripper`` as ``gripper2base``; the solution is then ``cam2base``.
    """
    G = _check_stack(gripper2base, "gripper2base")
    C = _check_stack(target2cam, "target2cam")
    if G.shape[0] != C.shape[0]:
        raise InputError(f"gripper2base has {G.shape[0]} poses but target2cam has "
                         f"{C.shape[0]}; expected one camera pose per robot pose.")
    return (relative_motions(G, pairs, "moving2fixed"),
            relative_motions(C, pairs, "fixed2moving"))


def dual_robot_poses(vflange2vbase, tflange2tbase, tflange2cam):
    """``(A, B)`` for :func:`solve_axyb` in the dual-robot cell: X = tbase2vbase, Y = cam2vflange.

    Parameters
    ----------
    vflange2vbase : ndarray, shape (N, 4, 4)
        Vision-robot flange poses (controller readings), mm.
    tflange2tbase : ndarray, shape (N, 4, 4)
        Target-robot flange poses (controller readings), mm.
    tflange2cam : ndarray, shape (N, 4, 4)
        Target flange pose measured in the camera, mm.

    Returns
    -------
    A : ndarray, shape (N, 4, 4)
        ``vbase2vflange_i = inv(vflange2vbase_i)``.
    B : ndarray, shape (N, 4, 4)
        ``tbase2cam_i = tflange2cam_i @ inv(tflange2tbase_i)``.

    Convention
    ----------
    The paper's chain ``cam2vflange = vbase2vflange @ tbase2vbase @ tflange2tbase @
    cam2tflange`` (conventions.md) rearranges to ``vbase2vflange_i @ tbase2vbase = cam2vflange
    @ tbase2cam_i``, i.e. ``A_i X = Y B_i``; both sides are ``tbase2vflange_i``, so the
    residuals are expressed in the vision flange frame. ``A`` inverts a controller reading
    (noise on its right) and ``B`` starts with the camera measurement (noise on its left):
    call ``solve_axyb(A, B, noise_side=("right", "left"))``.
    """
    V = _check_stack(vflange2vbase, "vflange2vbase")
    T = _check_stack(tflange2tbase, "tflange2tbase")
    C = _check_stack(tflange2cam, "tflange2cam")
    if not V.shape[0] == T.shape[0] == C.shape[0]:
        raise InputError(f"vflange2vbase, tflange2tbase and tflange2cam have {V.shape[0]}, "
                         f"{T.shape[0]} and {C.shape[0]} poses; expected one of each per shot.")
    return invert_transform(V), C @ invert_transform(T)
