"""Validation metrics: the paper's published normal angles (§3.3), and the full-pose errors."""

import math

import numpy as np
import pytest

from flangecal.calib.validation import (model_tflange2cam, normal_angle_deg,
                                        predict_tflange2tbase, reprojection_rms_px, validate_shot)
from flangecal.camera import CameraModel
from flangecal.flange import paper_flange
from flangecal.calib.joint import synthetic_observation
from flangecal.geometry.transforms import (exp_pose, invert_transform, matrix_from_rotvec,
                                           random_transform, transform_from)

# NOTES.md: the printed r_L1 = [0.7660, 0, 0.6387] is not a unit vector; it is the 40° normal.
R_L1 = np.array([math.cos(math.radians(40.0)), 0.0, math.sin(math.radians(40.0))])
R_L2 = np.array([0.7071, 0.0, 0.7071])


@pytest.mark.parametrize("normal, reading, paper_deg, tol", [
    ([0.7694, -0.0029, 0.6387], R_L1, 0.345, 0.002),   # single image, pose 1
    ([0.7656, -0.0032, 0.6432], R_L1, 0.187, 0.002),   # five-pose fusion, pose 1
    ([0.7115, -0.0035, 0.7027], R_L2, 0.410, 0.002),   # single image, pose 2 (0.409 computed)
    ([0.7074, -0.0038, 0.7068], R_L2, 0.219, 0.002),   # fusion, pose 2 (printed 0.229: misprint)
])
def test_paper_normal_angles(normal, reading, paper_deg, tol):
    assert normal_angle_deg(normal, reading) == pytest.approx(paper_deg, abs=tol)


def test_misprinted_reading_gives_other_values():
    # With the misprint r_L1 = [0.7660, 0, 0.6387] the printed normals do not give 0.345/0.187:
    # the metric really uses the reading, and the erratum is needed to reproduce the paper.
    bad = np.array([0.7660, 0.0, 0.6387])
    assert normal_angle_deg([0.7694, -0.0029, 0.6387], bad) == pytest.approx(0.208, abs=0.003)
    assert normal_angle_deg([0.7656, -0.0032, 0.6432], bad) == pytest.approx(0.281, abs=0.003)


def _cell(rng):
    cam2vflange = transform_from(matrix_from_rotvec([0.01, -0.02, math.pi / 2]), [60, 1, 104])
    tbase2vbase = transform_from(matrix_from_rotvec([0.0, 0.02, math.pi]), [1900, 20, -10])
    vflange2vbase = random_transform(rng, 500.0)
    tflange2tbase = random_transform(rng, 500.0)
    return cam2vflange, tbase2vbase, vflange2vbase, tflange2tbase


def test_prediction_inverts_the_model():
    rng = np.random.default_rng(4)
    X, Y, V, T = _cell(rng)
    F = model_tflange2cam(X, Y, T, V)
    np.testing.assert_allclose(predict_tflange2tbase(F, V, X, Y), T, atol=1e-9)
    v = validate_shot("a.png", F, T, V, X, Y)
    assert v.normal_error_deg < 1e-6 and v.rotation_error_deg < 1e-6
    assert v.position_error_mm < 1e-9


def test_known_errors_are_reported():
    rng = np.random.default_rng(5)
    X, Y, V, T = _cell(rng)
    F = model_tflange2cam(X, Y, T, V)
    # a hand-eye error of 0.1° about the camera's optical axis: the flange normal in the target
    # base moves by the angle between the axes, the full rotation error is exactly 0.1°
    axis_vflange = X[:3, 2]
    X_bad = transform_from(matrix_from_rotvec(axis_vflange * math.radians(0.1)) @ X[:3, :3],
                           X[:3, 3] + [0.3, 0.0, 0.4])
    v = validate_shot("b.png", F, T, V, X_bad, Y)
    assert v.rotation_error_deg == pytest.approx(0.1, abs=1e-9)
    assert v.normal_error_deg <= v.rotation_error_deg + 1e-12
    # the position error: the flange origin is moved by the rigid change of cam2vflange
    pred = invert_transform(Y) @ V @ X_bad @ F
    assert v.position_error_mm == pytest.approx(np.linalg.norm(pred[:3, 3] - T[:3, 3]), abs=1e-12)
    assert v.position_error_mm > 0.3


def test_normal_error_is_the_angle_of_z_axes():
    rng = np.random.default_rng(6)
    X, Y, V, T = _cell(rng)
    F = model_tflange2cam(X, Y, T, V)
    # a rotation of the target reading about its own z axis does not change the normal
    T_spun = T @ transform_from(matrix_from_rotvec([0, 0, 0.01]), [0, 0, 0])
    v = validate_shot("c.png", F, T_spun, V, X, Y)
    assert v.normal_error_deg < 1e-9
    assert v.rotation_error_deg == pytest.approx(math.degrees(0.01), rel=1e-9)


def test_reprojection_rms_matches_noise():
    rng = np.random.default_rng(7)
    cam = CameraModel(np.array([[1600.0, 0, 640], [0, 1600, 480], [0, 0, 1]]),
                      np.array([-0.12, 0.08, 0, 0, 0]), 1280, 960)
    F = transform_from(matrix_from_rotvec([math.pi, 0.2, 0.1]), [10.0, -20.0, 360.0])
    obs = synthetic_observation(cam, paper_flange(), F, rng, sigma_px=0.2, edge_offset_px=0.4)
    rms = reprojection_rms_px(obs, F, 0.4)
    n = obs.n_points
    assert rms == pytest.approx(0.2, abs=4 * 0.2 / math.sqrt(2 * n))
    # ignoring the offset adds it in quadrature
    assert reprojection_rms_px(obs, F, 0.0) == pytest.approx(math.hypot(0.2, 0.4), abs=0.02)
    # a wrong pose is visible
    assert reprojection_rms_px(obs, exp_pose([0, 0, 0, 0.5, 0, 0]) @ F, 0.4) > 1.0
