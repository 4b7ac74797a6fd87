"""Rigid transforms in the project's ``a2b`` convention, rotations, and robot pose formats.

Convention
----------
A transform ``a2b`` is a 4×4 homogeneous matrix mapping point coordinates from frame ``a`` into
frame ``b`` (``p_b = a2b @ p_a``); compose along the path, ``a2c = b2c @ a2b``. Lengths are mm.
Quaternions are ``(w, x, y, z)``, scalar first, returned with ``w >= 0``. Internally angles are
radians; the ``*_deg`` helpers and the pose-format readers convert at the boundary.
A pose perturbation ``delta = [rotation vector (rad), translation (mm)]`` acts on the left:
``a2b_true = exp_pose(delta) @ a2b_est`` with ``exp_pose(delta) = [[Exp(w), v], [0, 1]]``.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError

#: Fields of each robot pose format (formats.md), in file order.
POSE_FORMATS: dict[str, tuple[str, ...]] = {
    "abb": ("x", "y", "z", "q1", "q2", "q3", "q4"),
    "kuka": ("x", "y", "z", "a", "b", "c"),
    "ur": ("x", "y", "z", "rx", "ry", "rz"),
    "matrix": tuple(f"m{r}{c}" for r in range(3) for c in range(4)),
}

QUATERNION_NORM_TOL = 1e-3
#: Orthonormality error ``max|RᵀR − I|`` accepted in a ``matrix`` reading (or a given
#: ``tbase2vbase`` matrix) before it is projected onto SO(3): the quaternion's tolerance, so that
#: a matrix printed with 4 decimals (error ≈ 1e-4) reads like a quaternion printed with 3.
MATRIX_ORTHONORMAL_TOL = 1e-3
#: A ``ur`` reading farther than this from the base (metres) is millimetres written by mistake:
#: UR arms reach under 2 m, and a flange within 0.1 m of the base is no real pose either.
UR_MAX_TRANSLATION_M = 100.0
#: A millimetre reading (abb, kuka, matrix) farther than this from the base (mm, 100 m) is no
#: robot pose but a corrupt number (robots reach a few metres, gantries tens).
MAX_TRANSLATION_MM = 1.0e5


# --------------------------------------------------------------------------------------------
# validation and construction
def check_rotation(R, name: str = "rotation", tol: float = 1e-6) -> np.ndarray:
    """Return ``R`` as float64 (3, 3), or raise ValueError if it is not a proper rotation."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise InputError(f"{name} has shape {R.shape}, expected (3, 3).")
    if not np.all(np.isfinite(R)):
        raise InputError(f"{name} contains NaN or infinite values.")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise InputError(f"{name} is not a rotation matrix (orthonormality error {err:.2g}, "
                         f"det {np.linalg.det(R):.4f}).")
    return R


def check_transform(a2b, name: str = "transform", tol: float = 1e-6) -> np.ndarray:
    """Return ``a2b`` as float64 (4, 4), or raise ValueError naming what is wrong."""
    T = np.asarray(a2b, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f"{name} has shape {T.shape}, expected (4, 4).")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name} contains NaN or infinite values.")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InputError(f"{name} has last row {T[3].tolist()}, expected [0, 0, 0, 1].")
    check_rotation(T[:3, :3], f"{name} rotation part", tol)
    return T


def orthonormalize(R) -> np.ndarray:
    """Nearest rotation matrix (SVD projection)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def transform_from(R, t) -> np.ndarray:
    """4×4 transform from rotation ``R`` (3, 3) and translation ``t`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(a2b) -> np.ndarray:
    """``b2a`` from ``a2b`` (exact rigid inverse). Works on (..., 4, 4) stacks."""
    T = np.asarray(a2b, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(a2b, P_a) -> np.ndarray:
    """Apply ``a2b`` to points ``P_a`` of shape (N, 3); returns ``P_b`` (N, 3)."""
    T = np.asarray(a2b, dtype=np.float64)
    P = np.asarray(P_a, dtype=np.float64).reshape(-1, 3)
    return P @ T[:3, :3].T + T[:3, 3]


# --------------------------------------------------------------------------------------------
# rotation parametrisations
def skew(v) -> np.ndarray:
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def matrix_from_rotvec(rotvec) -> np.ndarray:
    """Rotation matrix from a rotation vector (rad). Accepts (3,) or (N, 3)."""
    rv = np.asarray(rotvec, dtype=np.float64)
    return Rotation.from_rotvec(rv).as_matrix()


def rotvec_from_matrix(R) -> np.ndarray:
    """Rotation vector (rad) of a rotation matrix, angle in [0, π]."""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def matrix_from_quaternion(q) -> np.ndarray:
    """Rotation matrix from a unit quaternion ``(w, x, y, z)`` (scalar first)."""
    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1)).as_matrix()


def quaternion_from_matrix(R) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of ``R``, sign normalised to ``w >= 0``."""
    xyzw = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    q = np.concatenate([xyzw[..., 3:], xyzw[..., :3]], axis=-1)
    sign = np.where(q[..., :1] < 0, -1.0, 1.0)
    return q * sign


def matrix_from_euler_zyx_deg(a, b, c) -> np.ndarray:
    """KUKA's ``R = Rz(A) · Ry(B) · Rx(C)``, angles in degrees."""
    return Rotation.from_euler("ZYX", [a, b, c], degrees=True).as_matrix()


def euler_zyx_deg_from_matrix(R) -> np.ndarray:
    """Inverse of :func:`matrix_from_euler_zyx_deg`: ``(A, B, C)`` in degrees.

    At B = ±90° (gimbal lock) only A ∓ C is defined; scipy then sets C = 0 and the angles still
    give the rotation exactly, so its warning about it is not passed on."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_euler("ZYX",
                                                                              degrees=True)


def exp_pose(delta) -> np.ndarray:
    """Left perturbation ``[[Exp(w), v], [0, 1]]`` of ``delta = [w (rad), v (mm)]`` (6,)."""
    d = np.asarray(delta, dtype=np.float64).reshape(6)
    return transform_from(matrix_from_rotvec(d[:3]), d[3:])


def log_pose(a2b_true, a2b_est) -> np.ndarray:
    """``delta`` with ``a2b_true = exp_pose(delta) @ a2b_est`` (inverse of :func:`exp_pose`)."""
    D = np.asarray(a2b_true, dtype=np.float64) @ invert_transform(a2b_est)
    return np.concatenate([rotvec_from_matrix(D[:3, :3]), D[:3, 3]])


def adjoint(a2b) -> np.ndarray:
    """6×6 adjoint of ``a2b`` for ``[w, v]`` left perturbations: ``a2b exp(ε) = exp(Ad ε) a2b``.

    ``Ad = [[R, 0], [[t]× R, R]]``; it carries a perturbation (or covariance, ``Ad C Adᵀ``) given
    in frame ``a`` into frame ``b``.
    """
    T = np.asarray(a2b, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, 3:] = R
    out[3:, :3] = skew(t) @ R
    return out


def translation_cov_from_pose_cov(a2b, cov6) -> np.ndarray:
    """3×3 covariance of the translation of ``a2b`` from its 6×6 left-perturbation covariance.

    To first order ``t_true = t + w × t + v``, i.e. ``δt = [-[t]×, I] δ``.
    """
    t = np.asarray(a2b, dtype=np.float64)[:3, 3]
    J = np.hstack([-skew(t), np.eye(3)])
    return J @ np.asarray(cov6) @ J.T


def pose_std(a2b, cov6) -> dict:
    """1σ summary of a pose covariance: RMS rotation error (deg), RMS position error (mm).

    ``rotation_deg = sqrt(trace(cov_w))`` in degrees and ``translation_mm = sqrt(trace(cov_t))``
    with ``cov_t`` the covariance of the translation vector itself; per-axis values beside them.
    """
    cov6 = np.asarray(cov6, dtype=np.float64)
    cov_t = translation_cov_from_pose_cov(a2b, cov6)
    return {
        "rotation_deg": float(np.degrees(np.sqrt(max(np.trace(cov6[:3, :3]), 0.0)))),
        "translation_mm": float(np.sqrt(max(np.trace(cov_t), 0.0))),
        "rotation_deg_xyz": np.degrees(np.sqrt(np.clip(np.diag(cov6[:3, :3]), 0, None))).tolist(),
        "translation_mm_xyz": np.sqrt(np.clip(np.diag(cov_t), 0, None)).tolist(),
    }


# --------------------------------------------------------------------------------------------
# error metrics (conventions.md: geodesic angles, Euclidean distances)
def rotation_angle(Ra, Rb) -> float:
    """Geodesic angle (rad) between two rotations: ``arccos((trace(Ra.T @ Rb) - 1) / 2)``."""
    Ra = np.asarray(Ra, dtype=np.float64)[:3, :3]
    Rb = np.asarray(Rb, dtype=np.float64)[:3, :3]
    # arccos is ill-conditioned near 0; the rotation-vector norm is the same angle, accurately.
    return float(np.linalg.norm(rotvec_from_matrix(Ra.T @ Rb)))


def rotation_angle_deg(Ra, Rb) -> float:
    """Geodesic angle in degrees between two rotations (or the rotation parts of transforms)."""
    return float(np.degrees(rotation_angle(Ra, Rb)))


def angle_between_deg(u, v) -> float:
    """Angle in degrees between two 3-vectors (robust near 0 and 180°)."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v)), np.dot(u, v))))


def transform_errors(a2b_est, a2b_true) -> tuple[float, float]:
    """(rotation error deg, translation error mm) between two transforms."""
    return (rotation_angle_deg(a2b_est, a2b_true),
            float(np.linalg.norm(np.asarray(a2b_est)[:3, 3] - np.asarray(a2b_true)[:3, 3])))


# --------------------------------------------------------------------------------------------
# robot pose formats (formats.md): controller readings of ``flange2base``
def pose_fields(pose_format: str) -> tuple[str, ...]:
    try:
        return POSE_FORMATS[pose_format]
    except KeyError:
        raise InputError(f"pose_format '{pose_format}' is unknown, expected one of "
                         f"{', '.join(POSE_FORMATS)}.") from None


def transform_from_pose(values: Sequence[float] | Mapping[str, float], pose_format: str,
                        where: str = "pose") -> np.ndarray:
    """``flange2base`` (4×4, mm) from a controller reading in ``pose_format``.

    Convention
    ----------
    ``abb``: x y z mm, q1..q4 = (w, x, y, z); ``kuka``: x y z mm, A B C deg with
    ``R = Rz(A) Ry(B) Rx(C)``; ``ur``: x y z **metres**, rotation vector (rad); ``matrix``: the
    top three rows of the 4×4, row-major, mm. A quaternion whose norm is off by more than 1e-3 is
    an error; smaller deviations are normalised (a matrix: orthonormality error
    ``MATRIX_ORTHONORMAL_TOL``, then projected). A ``ur`` position farther than
    ``UR_MAX_TRANSLATION_M`` from the base (millimetres by mistake) or a rotation vector longer
    than 2π (degrees by mistake) is an error, as is a millimetre position farther than
    ``MAX_TRANSLATION_MM`` (100 m).
    """
    fields = pose_fields(pose_format)
    if isinstance(values, Mapping):
        v = np.array([values[f] for f in fields], dtype=np.float64)
    else:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.size != len(fields):
            raise InputError(f"{where}: {v.size} values, expected {len(fields)} for pose_format "
                             f"'{pose_format}' ({' '.join(fields)}).")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{where}: a pose field is NaN or infinite.")
    if pose_format != "ur":
        position = v[[3, 7, 11]] if pose_format == "matrix" else v[:3]
        largest = float(np.max(np.abs(position)))  # (a norm of 1e308s overflows)
        if largest > MAX_TRANSLATION_MM:
            names = "m03 m13 m23" if pose_format == "matrix" else "x y z"
            raise InputError(f"{where}: position {names} has a coordinate of {largest:.4g} mm, "
                             f"expected a robot pose within {MAX_TRANSLATION_MM:.0f} mm of the "
                             f"base (a corrupt number?).")
    if pose_format == "abb":
        q = v[3:7]
        n = np.linalg.norm(q)
        if abs(n - 1.0) > QUATERNION_NORM_TOL:
            raise InputError(f"{where}: quaternion q1..q4 has norm {n:.6f}, expected a unit "
                             f"quaternion (w, x, y, z) within {QUATERNION_NORM_TOL:g}.")
        return transform_from(matrix_from_quaternion(q / n), v[:3])
    if pose_format == "kuka":
        return transform_from(matrix_from_euler_zyx_deg(*v[3:6]), v[:3])
    if pose_format == "ur":
        # Unit slips, not rounding: UR reports metres and a rotation vector of norm <= pi rad.
        if np.linalg.norm(v[:3]) > UR_MAX_TRANSLATION_M:
            raise InputError(f"{where}: position x y z is {np.linalg.norm(v[:3]):.4g} m from "
                             f"the base, expected metres for pose_format 'ur' (millimetres by "
                             f"mistake?).")
        if np.linalg.norm(v[3:6]) > 2.0 * np.pi:
            raise InputError(f"{where}: rotation vector rx ry rz has norm "
                             f"{np.linalg.norm(v[3:6]):.4g}, expected radians (at most pi) for "
                             f"pose_format 'ur' (degrees by mistake?).")
        return transform_from(matrix_from_rotvec(v[3:6]), v[:3] * 1000.0)
    # matrix
    M = np.vstack([v.reshape(3, 4), [0, 0, 0, 1]])
    R = M[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > MATRIX_ORTHONORMAL_TOL or np.linalg.det(R) < 0:
        raise InputError(f"{where}: the rotation part m00..m22 is not a rotation matrix "
                         f"(orthonormality error {err:.2g}, det {np.linalg.det(R):.4f}), expected "
                         f"orthonormal within {MATRIX_ORTHONORMAL_TOL:g} with det +1.")
    M[:3, :3] = orthonormalize(R)
    return M


def pose_from_transform(a2b, pose_format: str) -> np.ndarray:
    """Inverse of :func:`transform_from_pose`: the reading's values in file order."""
    T = check_transform(a2b)
    fields = pose_fields(pose_format)
    if pose_format == "abb":
        return np.concatenate([T[:3, 3], quaternion_from_matrix(T[:3, :3])])
    if pose_format == "kuka":
        return np.concatenate([T[:3, 3], euler_zyx_deg_from_matrix(T[:3, :3])])
    if pose_format == "ur":
        return np.concatenate([T[:3, 3] / 1000.0, rotvec_from_matrix(T[:3, :3])])
    assert len(fields) == 12
    return T[:3, :4].reshape(-1).copy()


# --------------------------------------------------------------------------------------------
# random generators for tests and simulation (explicit rng only)
def random_rotation(rng: np.random.Generator, max_angle: float | None = None) -> np.ndarray:
    """A random rotation; uniform on SO(3), or with angle uniform in [0, max_angle] (rad)."""
    if max_angle is None:
        q = rng.normal(size=4)
        return matrix_from_quaternion(q / np.linalg.norm(q))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return matrix_from_rotvec(axis * rng.uniform(0, max_angle))


def random_transform(rng: np.random.Generator, translation_scale: float = 100.0) -> np.ndarray:
    return transform_from(random_rotation(rng), rng.normal(scale=translation_scale, size=3))


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``cam2world`` of an OpenCV camera at ``eye`` looking at ``target`` (z forward, y down)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return transform_from(np.column_stack([x, y, z]), eye)
