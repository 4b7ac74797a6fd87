"""Transforms, rotations and pose formats against independent paths (cv2, closed forms)."""

import cv2
import numpy as np
import pytest

from flangecal.errors import InputError
from flangecal.geometry import transforms as tf


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_invert_and_compose_round_trip(rng):
    for _ in range(20):
        a2b = tf.random_transform(rng)
        b2c = tf.random_transform(rng)
        np.testing.assert_allclose(a2b @ tf.invert_transform(a2b), np.eye(4), atol=1e-12)
        P_a = rng.normal(size=(5, 3)) * 100
        P_c = tf.transform_points(b2c @ a2b, P_a)
        np.testing.assert_allclose(P_c, tf.transform_points(b2c, tf.transform_points(a2b, P_a)),
                                   atol=1e-9)


def test_quaternion_scalar_first_and_sign(rng):
    # 90° about z: q = (cos45°, 0, 0, sin45°) in (w, x, y, z)
    R = tf.matrix_from_quaternion([np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    for _ in range(20):
        R = tf.random_rotation(rng)
        q = tf.quaternion_from_matrix(R)
        assert q[0] >= 0
        np.testing.assert_allclose(tf.matrix_from_quaternion(q), R, atol=1e-12)
        np.testing.assert_allclose(tf.matrix_from_quaternion(-q), R, atol=1e-12)


def test_rotvec_matches_cv2_rodrigues(rng):
    for _ in range(10):
        rv = rng.normal(size=3)
        np.testing.assert_allclose(tf.matrix_from_rotvec(rv), cv2.Rodrigues(rv)[0], atol=1e-12)


def test_geodesic_angle_small_and_large():
    R = tf.matrix_from_rotvec([0, 0, np.radians(1e-4)])
    assert tf.rotation_angle_deg(np.eye(3), R) == pytest.approx(1e-4, rel=1e-6)
    R = tf.matrix_from_rotvec([0, np.radians(170.0), 0])
    assert tf.rotation_angle_deg(np.eye(3), R) == pytest.approx(170.0, rel=1e-9)
    assert tf.angle_between_deg([1, 0, 0], [0, 1, 0]) == pytest.approx(90.0)


def test_exp_log_pose_round_trip(rng):
    a2b = tf.random_transform(rng)
    delta = np.array([1e-3, -2e-3, 5e-4, 0.3, -0.1, 0.2])
    np.testing.assert_allclose(tf.log_pose(tf.exp_pose(delta) @ a2b, a2b), delta, atol=1e-12)


def test_translation_covariance_propagation_matches_monte_carlo(rng):
    a2b = tf.transform_from(tf.random_rotation(rng), [800.0, -300.0, 500.0])
    cov = np.diag([1e-4, 2e-4, 1e-4, 0.01, 0.02, 0.03]) ** 1
    L = np.linalg.cholesky(cov)
    t = np.array([(tf.exp_pose(L @ rng.normal(size=6)) @ a2b)[:3, 3] for _ in range(20000)])
    mc = np.cov(t.T)
    pred = tf.translation_cov_from_pose_cov(a2b, cov)
    np.testing.assert_allclose(mc, pred, atol=0.05 * np.abs(pred).max())


@pytest.mark.parametrize("fmt", ["abb", "kuka", "ur", "matrix"])
def test_pose_formats_round_trip(rng, fmt):
    for _ in range(10):
        T = tf.transform_from(tf.random_rotation(rng), rng.uniform(-1500, 1500, 3))
        values = tf.pose_from_transform(T, fmt)
        np.testing.assert_allclose(tf.transform_from_pose(values, fmt), T, atol=1e-9)


def test_pose_format_known_values():
    # KUKA A, B, C = 90, 0, 0 is a rotation of 90° about z
    T = tf.transform_from_pose([1, 2, 3, 90, 0, 0], "kuka")
    np.testing.assert_allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # UR is in metres and a rotation vector
    T = tf.transform_from_pose([0.1, 0.2, 0.3, 0, 0, np.pi / 2], "ur")
    np.testing.assert_allclose(T[:3, 3], [100, 200, 300])
    np.testing.assert_allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # KUKA order is Rz(A) Ry(B) Rx(C)
    T = tf.transform_from_pose([0, 0, 0, 30, 20, 10], "kuka")
    Rz = tf.matrix_from_rotvec([0, 0, np.radians(30)])
    Ry = tf.matrix_from_rotvec([0, np.radians(20), 0])
    Rx = tf.matrix_from_rotvec([np.radians(10), 0, 0])
    np.testing.assert_allclose(T[:3, :3], Rz @ Ry @ Rx, atol=1e-12)


def test_non_unit_quaternion_is_an_error_small_deviation_normalised():
    with pytest.raises(InputError, match="norm"):
        tf.transform_from_pose([0, 0, 0, 0.5, 0.5, 0.5, 0.6], "abb")
    T = tf.transform_from_pose([0, 0, 0, 1.0004, 0, 0, 0], "abb")
    np.testing.assert_allclose(T, np.eye(4), atol=1e-12)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(InputError, match="NaN"):
        tf.transform_from_pose([np.nan, 0, 0, 1, 0, 0, 0], "abb")
    with pytest.raises(InputError, match="pose_format"):
        tf.transform_from_pose([0] * 6, "fanuc")
    with pytest.raises(InputError, match="expected 7"):
        tf.transform_from_pose([0] * 6, "abb")
    with pytest.raises(InputError, match="not a rotation"):
        tf.check_transform(np.diag([1, 1, 2, 1.0]))
    with pytest.raises(InputError, match="not a rotation"):
        tf.transform_from_pose([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1.0], "matrix")


def test_look_at_is_opencv_camera():
    cam2world = tf.look_at([0, 0, 0], [1000, 0, 0], up=[0, 0, 1])
    # z forward, y down (world -z), x right (world -y)
    np.testing.assert_allclose(cam2world[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(cam2world[:3, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(cam2world[:3, 0], [0, -1, 0], atol=1e-12)


@pytest.mark.parametrize("fmt, values", [
    ("abb", [1e6, 0, 900, 1, 0, 0, 0]),
    ("kuka", [800, 1e12, 900, 0, 90, 0]),
    ("matrix", [1, 0, 0, 800, 0, 1, 0, 0, 0, 0, 1, 1e308]),
])
def test_a_millimetre_position_beyond_100_m_is_a_corrupt_number(fmt, values):
    """No robot reaches 100 m: such a reading (or one whose norm would overflow) is refused,
    naming its fields, where it would otherwise wreck the fit; 50 m (a gantry) is accepted."""
    with pytest.raises(InputError, match="coordinate of .* mm, expected a robot pose within"):
        tf.transform_from_pose(values, fmt, "shots line 2")
    ok = [50000.0 if abs(v) > 1e5 else v for v in values]
    assert np.isfinite(tf.transform_from_pose(ok, fmt)).all()
