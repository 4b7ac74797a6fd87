"""The paper's chain: eq. (1) per shot and the five-pose fusion of §2.2.4.

Eq. (1) closes the loop camera → target flange → target base → vision base → vision flange::

    cam2vflange = inv(vflange2vbase) @ tbase2vbase @ tflange2tbase @ inv(tflange2cam)

The fusion (§2.2.4, eqs. 19–21 with the erratum of NOTES.md) weights each shot by a 2-D Gaussian
of its ellipse centre's distance from the image centre, ``k_i = F(e_Pi)`` with
``F(W/2, 0) = 0.04 F(0, 0)``, and fuses the flange normals ``r_P = Σ k_i r_Pi / ‖Σ k_i r_Pi‖``.

How the fused normal becomes one ``cam2vflange`` (the paper does not say; this module's rule):

1. rotation: the ``k``-weighted Karcher (geodesic) mean of the per-shot rotations of
   ``cam2vflange_i``; then, when the shots show the target flange with one orientation in the
   vision-flange frame (the paper's coplanar poses: the robots' predicted normals agree within
   ``COMMON_NORMAL_TOL_DEG``), the smallest rotation that maps the fused camera-frame normal
   ``r_P`` onto the ``k``-weighted robot-predicted normal is applied on the left, so the fused
   rotation honours eq. (21) exactly while the spin about the normal is the weighted mean spin;
2. translation: the ``k``-weighted mean of the per-shot translations.

Convention
----------
Transforms are ``a2b`` 4×4 matrices in mm (conventions.md); ellipse centres and image sizes in
pixels with the centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..camera import CameraModel
from ..errors import InputError
from ..geometry.transforms import (angle_between_deg, invert_transform, matrix_from_rotvec,
                                   rotvec_from_matrix, transform_from)
from ..vision.observation import circle_conic_normalised

log = logging.getLogger(__name__)

#: F(W/2, 0) / F(0, 0) in eq. (19).
EDGE_WEIGHT_RATIO = 0.04
#: Robot-predicted normals within this angle (deg) count as one orientation (the paper's layout).
COMMON_NORMAL_TOL_DEG = 0.5


def cam2vflange_from_shot(tflange2cam, tflange2tbase, vflange2vbase, tbase2vbase) -> np.ndarray:
    """Eq. (1): ``cam2vflange`` from one shot.

    Parameters
    ----------
    tflange2cam : ndarray, shape (4, 4)
        Target flange pose in the camera (vision), mm.
    tflange2tbase : ndarray, shape (4, 4)
        Target robot reading.
    vflange2vbase : ndarray, shape (4, 4)
        Vision robot reading.
    tbase2vbase : ndarray, shape (4, 4)
        Base link.

    Returns
    -------
    ndarray, shape (4, 4)
        ``inv(vflange2vbase) @ tbase2vbase @ tflange2tbase @ inv(tflange2cam)``.
    """
    return (invert_transform(vflange2vbase) @ np.asarray(tbase2vbase, dtype=np.float64)
            @ np.asarray(tflange2tbase, dtype=np.float64) @ invert_transform(tflange2cam))


def gaussian_sigma_px(width: int) -> float:
    """σ (px) of the isotropic Gaussian with ``F(W/2, 0) = 0.04 F(0, 0)``:
    ``(W/2)/sqrt(2 ln 25)``."""
    return 0.5 * float(width) / math.sqrt(-2.0 * math.log(EDGE_WEIGHT_RATIO))


def paper_weights(centers_px, width: int, height: int) -> np.ndarray:
    """Eqs. (19)–(20): ``k_i = F(e_Pi)``, a Gaussian of the distance from the image centre.

    Parameters
    ----------
    centers_px : array_like, shape (N, 2)
        Ellipse centres ``e_Pi`` in pixels.
    width, height : int
        Image size in pixels.

    Returns
    -------
    ndarray, shape (N,)
        Weights with ``F(0, 0) = 1`` at the image centre (the paper's printed weights,
        0.9686 … 0.2131, are on that scale).

    Convention
    ----------
    OpenCV pixels: the image centre is ``((W − 1)/2, (H − 1)/2)``.
    """
    e = np.asarray(centers_px, dtype=np.float64).reshape(-1, 2)
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    s = gaussian_sigma_px(width)
    r2 = np.sum((e - c) ** 2, axis=1)
    return np.exp(-0.5 * r2 / (s * s))


def fuse_normals(normals, weights) -> np.ndarray:
    """Eq. (21) with the erratum: ``r_P = Σ k_i r_Pi / ‖Σ k_i r_Pi‖``.

    Parameters
    ----------
    normals : array_like, shape (N, 3)
        Unit normals ``r_Pi`` (camera frame).
    weights : array_like, shape (N,)
        ``k_i``.

    Returns
    -------
    ndarray, shape (3,)
    """
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    k = np.asarray(weights, dtype=np.float64).reshape(-1)
    if n.shape[0] != k.shape[0] or n.shape[0] == 0:
        raise InputError(f"fuse_normals: {n.shape[0]} normals and {k.shape[0]} weights, expected "
                         f"the same positive number.")
    s = k @ n
    norm = np.linalg.norm(s)
    if not np.isfinite(norm) or norm < 1e-12:
        raise InputError("fuse_normals: the weighted normals cancel out, expected normals on one "
                         "side of the flange.")
    return s / norm


def ellipse_center_px(camera: CameraModel, flange2cam, radius: float,
                      center_xy=(0.0, 0.0)) -> np.ndarray:
    """Pixel position (2,) of the centre of the image ellipse of a flange circle (the paper's e_P).

    The centre of the conic in normalised coordinates, distorted into pixels (not the image of
    the circle's centre, which differs under perspective).
    """
    C = circle_conic_normalised(flange2cam, center_xy, radius)
    xy = -np.linalg.solve(C[:2, :2], C[:2, 2])
    return camera.distort(xy[None, :])[0]


def weighted_rotation_mean(rotations, weights, iterations: int = 20) -> np.ndarray:
    """Weighted Karcher (geodesic L2) mean of rotations (N, 3, 3); the first is the start."""
    Rs = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    k = np.asarray(weights, dtype=np.float64).reshape(-1)
    k = k / k.sum()
    M = Rs[int(np.argmax(k))].copy()
    for _ in range(iterations):
        step = sum(ki * rotvec_from_matrix(M.T @ Ri) for ki, Ri in zip(k, Rs))
        M = M @ matrix_from_rotvec(step)
        if np.linalg.norm(step) < 1e-15:
            break
    return M


def _align(a, b) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` onto ``b``."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    if s < 1e-15:
        return np.eye(3)
    angle = math.atan2(s, float(np.dot(a, b)))
    return matrix_from_rotvec(axis / s * angle)


@dataclass(frozen=True)
class PaperFusion:
    """Result of the paper's chain over several shots.

    Parameters
    ----------
    cam2vflange : ndarray, shape (4, 4)
        Fused hand-eye transform.
    per_shot : ndarray, shape (N, 4, 4)
        Eq. (1) for each shot.
    weights : ndarray, shape (N,)
        ``k_i`` (F(0, 0) = 1).
    centers_px : ndarray, shape (N, 2)
        Ellipse centres ``e_Pi`` used for the weights.
    fused_normal_cam : ndarray, shape (3,)
        ``r_P`` of eq. (21), camera frame.
    normal_aligned : bool
        Whether the shots shared one flange orientation, so that ``r_P`` fixed the rotation.
    """

    cam2vflange: np.ndarray
    per_shot: np.ndarray
    weights: np.ndarray
    centers_px: np.ndarray
    fused_normal_cam: np.ndarray
    normal_aligned: bool


def paper_fusion(tflange2cam: Sequence, tflange2tbase: Sequence, vflange2vbase: Sequence,
                 tbase2vbase, camera: CameraModel, outer_radius: float) -> PaperFusion:
    """The paper's chain over N shots: eq. (1) per shot and the weighted fusion of §2.2.4.

    Parameters
    ----------
    tflange2cam : sequence of ndarray, shape (4, 4)
        Vision's flange pose per shot.
    tflange2tbase, vflange2vbase : sequence of ndarray, shape (4, 4)
        The robots' readings per shot.
    tbase2vbase : ndarray, shape (4, 4)
        The base link.
    camera : CameraModel
        For the image size and the ellipse centres.
    outer_radius : float
        Outer flange radius, mm (its ellipse centre is ``e_Pi``).

    Returns
    -------
    PaperFusion
        With one shot, the fused value is eq. (1) of that shot.

    Convention
    ----------
    See the module docstring for how the fused normal fixes the rotation.
    """
    F = np.asarray(tflange2cam, dtype=np.float64).reshape(-1, 4, 4)
    T = np.asarray(tflange2tbase, dtype=np.float64).reshape(-1, 4, 4)
    V = np.asarray(vflange2vbase, dtype=np.float64).reshape(-1, 4, 4)
    if not (F.shape[0] == T.shape[0] == V.shape[0]) or F.shape[0] == 0:
        raise InputError(f"paper_fusion: {F.shape[0]} flange poses, {T.shape[0]} target and "
                         f"{V.shape[0]} vision readings, expected the same positive number.")
    Y = np.asarray(tbase2vbase, dtype=np.float64)
    per_shot = np.stack([cam2vflange_from_shot(F[i], T[i], V[i], Y) for i in range(len(F))])
    centers = np.stack([ellipse_center_px(camera, F[i], outer_radius) for i in range(len(F))])
    k = paper_weights(centers, camera.width, camera.height)
    if not np.all(np.isfinite(k)) or k.sum() <= 0:
        raise InputError("paper_fusion: the image weights are not finite, expected ellipse "
                         "centres inside the image.")
    R = weighted_rotation_mean(per_shot[:, :3, :3], k)
    normals_cam = F[:, :3, 2]
    r_P = fuse_normals(normals_cam, k)
    # Robot-predicted target normal in the vision-flange frame: inv(V) Y T e_z.
    normals_vf = np.stack([(invert_transform(V[i]) @ Y @ T[i])[:3, 2] for i in range(len(F))])
    n_vf = fuse_normals(normals_vf, k)
    aligned = bool(max(angle_between_deg(n, n_vf) for n in normals_vf) <= COMMON_NORMAL_TOL_DEG)
    if aligned:
        R = _align(R @ r_P, n_vf) @ R
    else:
        log.debug("paper fusion: target orientations differ between shots; rotation is the "
                  "weighted mean without the normal alignment of eq. (21).")
    t = (k @ per_shot[:, :3, 3]) / k.sum()
    return PaperFusion(transform_from(R, t), per_shot, k, centers, r_P, aligned)
