"""Eq. (1) and the paper's five-pose fusion (§2.2.4, eqs. 19–21 with the erratum)."""

import math

import cv2
import numpy as np
import pytest

from flangecal.calib.closure import (cam2vflange_from_shot, ellipse_center_px, fuse_normals,
                                     gaussian_sigma_px, paper_fusion, paper_weights,
                                     weighted_rotation_mean)
from flangecal.camera import CameraModel
from flangecal.errors import InputError
from flangecal.geometry.transforms import (angle_between_deg, exp_pose, invert_transform,
                                           matrix_from_rotvec, random_rotation,
                                           rotation_angle_deg, transform_from)

PAPER_WEIGHTS = (0.9686, 0.2846, 0.2745, 0.2131, 0.2475)


def test_gaussian_sigma_meets_eq19():
    # F(384, 0) = 0.04 F(0, 0) for the paper's 768-px-wide image
    s = gaussian_sigma_px(768)
    assert math.exp(-0.5 * 384.0 ** 2 / s ** 2) == pytest.approx(0.04, rel=1e-12)
    w = paper_weights([[383.5 + 384.0, 287.5], [383.5, 287.5]], 768, 576)
    assert w[0] / w[1] == pytest.approx(0.04, rel=1e-12)
    assert w[1] == pytest.approx(1.0)


def test_paper_weights_behaviour():
    """The printed weights are F on the F(0, 0) = 1 scale: the first pose sits ~38 px from the
    centre, the other four ~240–266 px out towards the corners (Fig. 7), all inside the image."""
    W, H = 768, 576
    s = gaussian_sigma_px(W)
    radii = [s * math.sqrt(-2.0 * math.log(k)) for k in PAPER_WEIGHTS]
    assert radii[0] == pytest.approx(38.0, abs=1.0)
    assert all(235.0 < r < 270.0 for r in radii[1:])
    assert max(radii) < math.hypot(W / 2, H / 2)
    # placing ellipse centres at those radii (towards the four corners) gives the printed values
    c = np.array([(W - 1) / 2, (H - 1) / 2])
    dirs = [(1, 0)] + [(math.cos(a), math.sin(a)) for a in np.radians([37, 143, 217, 323])]
    centers = [c + r * np.array(d) for r, d in zip(radii, dirs)]
    np.testing.assert_allclose(paper_weights(centers, W, H), PAPER_WEIGHTS, atol=1e-12)
    # weights depend on the distance only
    moved = [c + r * np.array([0.0, -1.0]) for r in radii]
    np.testing.assert_allclose(paper_weights(moved, W, H), PAPER_WEIGHTS, atol=1e-12)


def test_fused_normal_is_weighted_sum_normalised():
    rng = np.random.default_rng(0)
    base = np.array([0.0122, -0.7005, -0.7136])
    base /= np.linalg.norm(base)
    normals = [matrix_from_rotvec(rng.normal(scale=0.01, size=3)) @ base for _ in range(5)]
    k = np.array(PAPER_WEIGHTS)
    expected = sum(ki * ni for ki, ni in zip(k, normals))
    expected /= np.linalg.norm(expected)
    np.testing.assert_allclose(fuse_normals(normals, k), expected, atol=1e-15)
    # scale invariance of the weights (the paper's k do not sum to 1)
    np.testing.assert_allclose(fuse_normals(normals, 7.0 * k), expected, atol=1e-15)
    # the heavy centre shot dominates
    assert angle_between_deg(fuse_normals(normals, k), normals[0]) < \
        angle_between_deg(fuse_normals(normals, np.ones(5)), normals[0])
    with pytest.raises(InputError):
        fuse_normals([[0, 0, 1], [0, 0, -1]], [1.0, 1.0])
    with pytest.raises(InputError):
        fuse_normals([[0, 0, 1]], [1.0, 1.0])


def test_ellipse_center_matches_fitted_ellipse():
    cam = CameraModel(np.array([[1500.0, 0, 640], [0, 1500, 480], [0, 0, 1]]), np.zeros(5),
                      1280, 960)
    F = transform_from(matrix_from_rotvec([math.pi + 0.6, 0.3, 0.0]), [80.0, -40.0, 380.0])
    phi = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    P = np.column_stack([25 * np.cos(phi), 25 * np.sin(phi), np.zeros_like(phi)])
    px = cam.project(P @ F[:3, :3].T + F[:3, 3])
    (cx, cy), _, _ = cv2.fitEllipse(px.astype(np.float32))
    e = ellipse_center_px(cam, F, 25.0)
    np.testing.assert_allclose(e, [cx, cy], atol=0.02)
    # and it is not the image of the circle's centre (perspective)
    assert np.linalg.norm(e - cam.project(F[:3, 3][None])[0]) > 0.2


def _chain(rng, n, still_vision=True, coplanar=True):
    X = transform_from(matrix_from_rotvec([0.01, -0.004, math.pi / 2]), [60.0, 1.0, 104.0])
    Y = transform_from(matrix_from_rotvec([0.0, 0.01, math.pi]), [1900.0, 10.0, -5.0])
    V0 = transform_from(random_rotation(rng), [750.0, 0.0, 1100.0])
    F, T, V = [], [], []
    R_common = matrix_from_rotvec([math.pi, 0.0, 0.0]) @ matrix_from_rotvec([0.3, 0.2, 0.0])
    for i in range(n):
        Vi = V0 if still_vision else exp_pose(np.r_[rng.normal(scale=0.1, size=3),
                                                    rng.normal(scale=30.0, size=3)]) @ V0
        R = R_common if coplanar else matrix_from_rotvec(rng.normal(scale=0.2, size=3)) @ R_common
        Fi = transform_from(R, [rng.uniform(-60, 60), rng.uniform(-40, 40), 360.0])
        Ti = invert_transform(Y) @ Vi @ X @ Fi
        F.append(Fi)
        T.append(Ti)
        V.append(Vi)
    return X, Y, np.array(F), np.array(T), np.array(V)


def test_eq1_on_truth():
    rng = np.random.default_rng(1)
    X, Y, F, T, V = _chain(rng, 3, still_vision=False, coplanar=False)
    for i in range(3):
        np.testing.assert_allclose(cam2vflange_from_shot(F[i], T[i], V[i], Y), X, atol=1e-9)


def test_paper_fusion_exact_and_normal_alignment():
    rng = np.random.default_rng(2)
    cam = CameraModel(np.array([[1600.0, 0, 640], [0, 1600, 480], [0, 0, 1]]),
                      np.array([-0.1, 0.05, 0, 0, 0]), 1280, 960)
    X, Y, F, T, V = _chain(rng, 5)
    fus = paper_fusion(F, T, V, Y, cam, 25.0)
    np.testing.assert_allclose(fus.cam2vflange, X, atol=1e-9)
    assert fus.normal_aligned
    # noisy flange poses: the fused rotation maps the fused camera normal r_P exactly onto the
    # robots' common normal in the vision flange frame (eq. 21 fixes the tilt)
    Fn = np.array([exp_pose(np.r_[rng.normal(scale=0.003, size=3), rng.normal(scale=0.3, size=3)])
                   @ f for f in F])
    fus = paper_fusion(Fn, T, V, Y, cam, 25.0)
    n_vf = (invert_transform(V[0]) @ Y @ T[0])[:3, 2]
    np.testing.assert_allclose(fus.cam2vflange[:3, :3] @ fus.fused_normal_cam, n_vf, atol=1e-12)
    # the fused translation is the k-weighted mean of eq. (1) per shot
    k = fus.weights / fus.weights.sum()
    np.testing.assert_allclose(fus.cam2vflange[:3, 3], k @ fus.per_shot[:, :3, 3], atol=1e-12)
    # fusion is no worse than the average single shot
    err_single = np.mean([rotation_angle_deg(p, X) for p in fus.per_shot])
    assert rotation_angle_deg(fus.cam2vflange, X) < err_single


def test_paper_fusion_without_common_orientation_uses_rotation_mean():
    rng = np.random.default_rng(3)
    cam = CameraModel(np.array([[1600.0, 0, 640], [0, 1600, 480], [0, 0, 1]]), np.zeros(5),
                      1280, 960)
    X, Y, F, T, V = _chain(rng, 4, still_vision=False, coplanar=False)
    Fn = np.array([exp_pose(np.r_[rng.normal(scale=0.002, size=3), np.zeros(3)]) @ f for f in F])
    fus = paper_fusion(Fn, T, V, Y, cam, 25.0)
    assert not fus.normal_aligned
    R_mean = weighted_rotation_mean(fus.per_shot[:, :3, :3], fus.weights)
    np.testing.assert_allclose(fus.cam2vflange[:3, :3], R_mean, atol=1e-12)


def test_weighted_rotation_mean_is_geodesic_centre():
    rng = np.random.default_rng(4)
    R0 = random_rotation(rng)
    w = rng.uniform(0.2, 1.0, size=6)
    offsets = rng.normal(scale=0.05, size=(6, 3))
    offsets -= (w @ offsets) / w.sum()     # weighted tangent mean zero at R0
    Rs = [R0 @ matrix_from_rotvec(o) for o in offsets]
    # the Karcher mean solves Σ w_i log(Mᵀ R_i) = 0; for small offsets that is R0 to 2nd order
    M = weighted_rotation_mean(Rs, w)
    assert rotation_angle_deg(M, R0) < 0.02
    np.testing.assert_allclose(weighted_rotation_mean([R0] * 3, [1, 2, 3]), R0, atol=1e-12)


def test_paper_fusion_rejects_mismatched_inputs():
    cam = CameraModel(np.eye(3), np.zeros(5), 100, 100)
    with pytest.raises(InputError):
        paper_fusion(np.eye(4)[None], np.stack([np.eye(4)] * 2), np.eye(4)[None], np.eye(4),
                     cam, 25.0)
