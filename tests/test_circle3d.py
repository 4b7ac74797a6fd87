"""3-D circle fit: exact recovery far from the origin, no bias on short arcs, covariance vs
Monte Carlo, normal orientation, arc span, and clear failures for degenerate point sets."""

import numpy as np
import pytest

from flangecal.errors import DegenerateError
from flangecal.geometry import transforms as tf
from flangecal.geometry.circle3d import fit_circle_3d, fit_circle_hyper_2d


def _arc(R, center, radius, start_deg, span_deg, n):
    t = np.radians(start_deg + np.linspace(0, span_deg, n))
    local = np.column_stack([radius * np.cos(t), radius * np.sin(t), np.zeros(n)])
    return center + local @ R.T


def test_exact_points_far_from_origin():
    rng = np.random.default_rng(0)
    for _ in range(10):
        R = tf.random_rotation(rng)
        center = rng.uniform(-3000, 3000, size=3)
        radius = rng.uniform(20, 1200)
        P = _arc(R, center, radius, rng.uniform(0, 360), rng.uniform(30, 300), 12)
        c, warnings = fit_circle_3d(P)
        np.testing.assert_allclose(c.center, center, atol=1e-7 * (1 + radius))
        assert c.radius == pytest.approx(radius, rel=1e-10)
        # counter-clockwise about R's z in the point order → normal = +z
        np.testing.assert_allclose(c.normal, R[:, 2], atol=1e-9)
        assert c.rms_mm < 1e-7
        assert not warnings


def test_normal_follows_point_order_and_arc_span():
    R = np.eye(3)
    P = _arc(R, np.zeros(3), 100.0, 10, 137.0, 20)
    c, _ = fit_circle_3d(P[::-1])
    np.testing.assert_allclose(c.normal, [0, 0, -1], atol=1e-12)
    assert c.arc_deg == pytest.approx(137.0, abs=1e-9)
    np.testing.assert_allclose(np.cross(c.basis[:, 0], c.basis[:, 1]), c.normal, atol=1e-12)


def test_hyper_2d_exact():
    t = np.radians(np.linspace(0, 25, 9))
    xy = np.column_stack([5 + 40 * np.cos(t), -3 + 40 * np.sin(t)])
    center, radius = fit_circle_hyper_2d(xy)
    np.testing.assert_allclose(center, [5, -3], atol=1e-9)
    assert radius == pytest.approx(40, rel=1e-12)


def test_unbiased_on_a_20_degree_arc_and_covariance_matches_scatter():
    """On a 20° arc a Kåsa fit shrinks the radius by many σ/√M; this fit must not."""
    rng = np.random.default_rng(1)
    R = tf.random_rotation(rng)
    center, radius, sigma, n = np.array([1500.0, -300.0, 700.0]), 300.0, 0.02, 25
    truth = _arc(R, center, radius, 0, 20, n)
    errs, stds = [], []
    for _ in range(400):
        c, _ = fit_circle_3d(truth + rng.normal(scale=sigma, size=truth.shape), sigma)
        errs.append(np.r_[c.center - center, c.radius - radius])
        stds.append(np.r_[np.sqrt(np.diag(c.cov[:3, :3])), c.radius_std_mm])
    errs, stds = np.array(errs), np.array(stds).mean(axis=0)
    sem = errs.std(axis=0) / np.sqrt(len(errs))
    # mean error consistent with zero, and far below the per-fit σ
    assert np.all(np.abs(errs.mean(axis=0)) < 4 * sem)
    assert np.all(np.abs(errs.mean(axis=0)) < 0.2 * stds)
    # predicted 1σ within 15 % of the scatter
    np.testing.assert_allclose(errs.std(axis=0), stds, rtol=0.15)
    assert stds[3] > 5 * sigma  # the test has teeth: the radius is genuinely uncertain


def test_normal_covariance_matches_scatter():
    rng = np.random.default_rng(2)
    R = tf.random_rotation(rng)
    truth = _arc(R, np.array([200.0, 900.0, -400.0]), 120.0, 0, 180, 30)
    tilts, pred = [], []
    for _ in range(300):
        c, _ = fit_circle_3d(truth + rng.normal(scale=0.02, size=truth.shape), 0.02)
        tilts.append(c.basis.T @ (R[:, 2] - c.normal))
        pred.append(np.trace(c.cov[3:5, 3:5]))
    rms = np.sqrt(np.mean(np.sum(np.array(tilts) ** 2, axis=1)))
    assert rms == pytest.approx(np.sqrt(np.mean(pred)), rel=0.15)


def test_short_arc_warns_but_fits():
    rng = np.random.default_rng(4)
    P = _arc(np.eye(3), np.zeros(3), 800.0, 0, 10, 20) + rng.normal(scale=0.01, size=(20, 3))
    c, warnings = fit_circle_3d(P, 0.01, label="sweep 'j3'")
    assert len(warnings) == 1 and "sweep 'j3'" in warnings[0] and "10.0°" in warnings[0]
    assert abs(c.radius - 800) < 5 * c.radius_std_mm


@pytest.mark.parametrize("points, match", [
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]), "4 points"),
    (np.zeros((10, 3)) + [100, 200, 300], "too short"),
    (np.column_stack([np.linspace(0, 100, 10), np.zeros(10), np.zeros(10)]), "too flat"),
    (_arc(np.eye(3), np.zeros(3), 500.0, 0, 0.5, 10), "too"),
])
def test_degenerate_sets_raise_naming_the_label(points, match):
    rng = np.random.default_rng(5)
    noisy = points + rng.normal(scale=0.01, size=points.shape)
    with pytest.raises(DegenerateError, match=match) as exc:
        fit_circle_3d(noisy, 0.01, label="sweep 'bad'")
    assert "sweep 'bad'" in str(exc.value)
