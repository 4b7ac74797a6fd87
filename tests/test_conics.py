"""Conic algebra, ellipse fitting and robust refinement against ground-truth ellipses."""

import numpy as np
import pytest

from flangecal.errors import DegenerateError, InputError
from flangecal.geometry.conics import (conic_from_ellipse, conic_of_circle, conic_value,
                                       ellipse_distance, ellipse_from_conic, fit_conic,
                                       fit_conics, fit_conics_trimmed, normalize_conic,
                                       refine_conic, sampson_distance, transform_conic)
from flangecal.geometry.transforms import matrix_from_rotvec, transform_from, transform_points


def ellipse_points(cx, cy, a, b, theta, t):
    c, s = np.cos(theta), np.sin(theta)
    x, y = a * np.cos(t), b * np.sin(t)
    return np.column_stack([cx + c * x - s * y, cy + s * x + c * y])


def ellipse_normals(a, b, theta, t):
    """Outward unit normals at the parameters t."""
    c, s = np.cos(theta), np.sin(theta)
    nx, ny = b * np.cos(t), a * np.sin(t)
    n = np.hypot(nx, ny)
    nx, ny = nx / n, ny / n
    return np.column_stack([c * nx - s * ny, s * nx + c * ny])


def params_close(p, q, atol_center, rtol_axes, atol_theta):
    cx, cy, a, b, th = p
    cx2, cy2, a2, b2, th2 = q
    dth = (th - th2 + np.pi / 2) % np.pi - np.pi / 2
    return (abs(cx - cx2) <= atol_center and abs(cy - cy2) <= atol_center
            and abs(a - a2) <= rtol_axes * a2 and abs(b - b2) <= rtol_axes * b2
            and abs(dth) <= atol_theta)


@pytest.mark.parametrize("theta", np.linspace(-3.0, 6.0, 13))
def test_ellipse_round_trip_canonical(theta):
    C = conic_from_ellipse(12.5, -7.0, 9.0, 4.0, theta)
    cx, cy, a, b, th = ellipse_from_conic(C)
    assert abs(np.linalg.norm(C) - 1) < 1e-12
    assert np.allclose([cx, cy, a, b], [12.5, -7.0, 9.0, 4.0], atol=1e-10)
    assert 0 <= th < np.pi
    assert abs(np.sin(th - theta)) < 1e-10
    # interior negative, exterior positive
    assert conic_value(C, [[12.5, -7.0]])[0] < 0
    assert conic_value(C, [[12.5 + 20.0, -7.0]])[0] > 0
    # b > a on input: canonical output swaps them and turns theta by 90°
    cx, cy, a, b, th = ellipse_from_conic(conic_from_ellipse(0.0, 0.0, 2.0, 5.0, theta))
    assert np.allclose([a, b], [5.0, 2.0]) and abs(np.sin(th - theta - np.pi / 2)) < 1e-10


def test_normalize_conic_sign_and_scale():
    C = conic_from_ellipse(1.0, 2.0, 3.0, 1.0, 0.4)
    assert np.allclose(normalize_conic(-7.3 * C), C)
    with pytest.raises(InputError):
        normalize_conic(np.eye(2))
    with pytest.raises(InputError):
        normalize_conic(np.full((3, 3), np.nan))


@pytest.mark.parametrize("bad", [np.diag([1.0, -1.0, -1.0]),   # hyperbola
                                 np.diag([1.0, 1.0, 1.0]),     # imaginary ellipse
                                 np.diag([1.0, 0.0, -1.0])])   # parallel lines
def test_ellipse_from_non_ellipse_raises(bad):
    with pytest.raises(DegenerateError):
        ellipse_from_conic(bad)


def test_points_on_ellipse_satisfy_conic_and_distance_is_exact():
    t = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    a, b, theta = 30.0, 12.0, 0.9
    P = ellipse_points(5.0, -3.0, a, b, theta, t)
    C = conic_from_ellipse(5.0, -3.0, a, b, theta)
    assert np.abs(conic_value(C, P)).max() < 1e-14
    # points moved along the normal by a known signed offset: orthogonal distance is exact,
    # Sampson distance agrees to first order (error O(offset² × curvature))
    offsets = np.linspace(-0.5, 0.5, 50)
    Q = P + offsets[:, None] * ellipse_normals(a, b, theta, t)
    params = [5.0, -3.0, np.log(a), np.log(b), theta]
    assert np.allclose(ellipse_distance(params, Q), offsets, atol=1e-9)
    max_curvature = a / b ** 2
    assert np.allclose(sampson_distance(C, Q), offsets, atol=2 * 0.25 * max_curvature)
    assert np.all(np.sign(sampson_distance(C, Q[np.abs(offsets) > 1e-3]))
                  == np.sign(offsets[np.abs(offsets) > 1e-3]))


def test_ellipse_distance_jacobian_matches_finite_differences():
    rng = np.random.default_rng(5)
    params = np.array([1.0, 2.0, np.log(7.0), np.log(3.0), 0.3])
    # points everywhere: inside (incl. the evolute region), outside, on the axes; the centre
    # itself is a kink of the distance (its foot point jumps), so it is checked only for value
    # (and so is the part of the major axis inside the evolute, |u| < (a² − b²)/a = 5.71)
    major = np.array([np.cos(0.3), np.sin(0.3)])
    minor = np.array([-np.sin(0.3), np.cos(0.3)])
    on_axes = np.vstack([[1.0, 2.0] + np.outer([6.0, -9.0], major),
                         [1.0, 2.0] + np.outer([4.0, -2.0], minor)])
    kinks = [1.0, 2.0] + np.outer([0.0, 2.0, -5.0], major)
    P = np.vstack([rng.uniform(-10, 12, size=(200, 2)), on_axes])
    _, J = ellipse_distance(params, P, return_jacobian=True)
    h = 1e-6
    for k in range(5):
        dp = np.zeros(5)
        dp[k] = h
        numeric = (ellipse_distance(params + dp, P) - ellipse_distance(params - dp, P)) / (2 * h)
        assert np.allclose(J[:, k], numeric, atol=1e-5), k
    # the distance itself against brute force over a dense parameter grid
    tt = np.linspace(0, 2 * np.pi, 200001)
    E = ellipse_points(1.0, 2.0, 7.0, 3.0, 0.3, tt)
    Q = np.vstack([P[:40], on_axes, kinks])
    brute = np.array([np.min(np.hypot(*(E - p).T)) for p in Q])
    assert np.allclose(np.abs(ellipse_distance(params, Q)), brute, atol=1e-6)
    assert ellipse_distance(params, kinks[:1])[0] == pytest.approx(-3.0, abs=1e-12)


@pytest.mark.parametrize("b", [10.0, 9.99, 2.0, 0.1])
def test_ellipse_distance_near_centre_and_axes_against_brute_force(b):
    """The foot-point solver where it is hardest: at and near the centre, within 1e-6 of the
    axes (inside the evolute), for a circle, a near-circle and eccentric ellipses."""
    rng = np.random.default_rng(3)
    a = 10.0
    P = np.vstack([rng.uniform(-a, a, (20, 2)) * [1, 1e-6], rng.uniform(-a, a, (20, 2)) * [1e-6, 1],
                   rng.normal(0, 1e-9, (5, 2)), [[0.0, 0.0], [a / 2, 0.0], [0.0, b / 2]],
                   rng.uniform(-2 * a, 2 * a, (20, 2))])
    d = ellipse_distance([0.0, 0.0, np.log(a), np.log(b), 0.0], P)
    t = np.linspace(0, 2 * np.pi, 40001)
    E = np.column_stack([a * np.cos(t), b * np.sin(t)])
    for p, dist in zip(P, d):
        k = np.argmin(np.hypot(*(E - p).T))
        tt = np.linspace(t[k] - 3e-4, t[k] + 3e-4, 6001)  # refine around the grid minimum
        brute = np.min(np.hypot(a * np.cos(tt) - p[0], b * np.sin(tt) - p[1]))
        assert abs(abs(dist) - brute) < 1e-9 * a
        assert (dist < 0) == ((p[0] / a) ** 2 + (p[1] / b) ** 2 < 1)


def test_transform_conic_maps_points():
    rng = np.random.default_rng(1)
    H = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    C = conic_from_ellipse(0.3, 0.1, 1.0, 0.5, 0.2)
    t = np.linspace(0, 2 * np.pi, 20)
    P = ellipse_points(0.3, 0.1, 1.0, 0.5, 0.2, t)
    Ph = np.column_stack([P, np.ones(len(P))]) @ H.T
    Q = Ph[:, :2] / Ph[:, 2:]
    assert np.abs(conic_value(transform_conic(C, H), Q)).max() < 1e-12


def test_conic_of_circle_contains_projected_circle():
    R = matrix_from_rotvec([0.5, -0.3, 0.1]) @ np.diag([1.0, -1.0, -1.0])
    flange2cam = transform_from(R, [30.0, -20.0, 400.0])
    t = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    center_xy, radius = np.array([14.0, -3.0]), 3.0
    P_flange = np.column_stack([center_xy[0] + radius * np.cos(t),
                                center_xy[1] + radius * np.sin(t), np.zeros_like(t)])
    P_cam = transform_points(flange2cam, P_flange)
    x = P_cam[:, :2] / P_cam[:, 2:]
    C = conic_of_circle(flange2cam, center_xy, radius)
    assert abs(np.linalg.norm(C) - 1) < 1e-12
    # residual in normalised units (≈ 1e-2 wide image): exact to rounding
    assert np.abs(sampson_distance(C, x)).max() < 1e-13
    center_cam = transform_points(flange2cam, [[14.0, -3.0, 0.0]])[0]
    assert conic_value(C, [center_cam[:2] / center_cam[2]])[0] < 0


@pytest.mark.parametrize("scale", [1.0, 1e-3])
def test_fit_conic_exact_points_far_from_origin(scale):
    # scale 1: pixels far from the origin; 1e-3: normalised-coordinate magnitudes
    truth = (3000.0 * scale, -2000.0 * scale, 80.0 * scale, 50.0 * scale, 0.7)
    t = np.sort(np.random.default_rng(0).uniform(0, 2 * np.pi, 40))
    C = fit_conic(ellipse_points(*truth, t))
    assert params_close(ellipse_from_conic(C), truth, 1e-9 * 3000 * scale, 1e-9, 1e-9)


def test_fit_conic_noise_is_unbiased_and_at_the_predicted_level():
    """Centre error of a full-ellipse fit: σ_c ≈ σ sqrt(2/N) per coordinate (circle limit);
    over many fits the mean error (the bias) must be below the Monte-Carlo resolution."""
    rng = np.random.default_rng(42)
    sigma, n_points, trials = 0.3, 120, 120
    errs = []
    axes = []
    for k in range(trials):
        theta = np.pi * k / trials
        truth = (4000.0, 2500.0, 60.0, 45.0, theta)
        t = np.linspace(0, 2 * np.pi, n_points, endpoint=False) + rng.uniform(0, 1)
        P = ellipse_points(*truth, t) + sigma * ellipse_normals(60.0, 45.0, theta, t) * \
            rng.normal(size=(n_points, 1))
        cx, cy, a, b, _ = ellipse_from_conic(fit_conic(P))
        errs.append([cx - truth[0], cy - truth[1]])
        axes.append([a - 60.0, b - 45.0])
    errs, axes = np.array(errs), np.array(axes)
    sigma_c = sigma * np.sqrt(2.0 / n_points)
    rms = np.sqrt(np.mean(errs ** 2, axis=0))
    assert np.all(rms < 1.5 * sigma_c) and np.all(rms > 0.5 * sigma_c)
    mc_resolution = 4 * sigma_c / np.sqrt(trials)
    assert np.all(np.abs(errs.mean(axis=0)) < mc_resolution)
    # semi-axes: σ_a ≈ σ sqrt(2/N); the direct fit's bias O(σ²/a) ≈ 1e-3 px is far below that
    assert np.all(np.abs(axes.mean(axis=0)) < 4 * sigma * np.sqrt(2.0 / n_points) /
                  np.sqrt(trials) + 2 * sigma ** 2 / 45.0)


def test_fit_conic_weights_ignore_zero_weight_points():
    t = np.linspace(0, 2 * np.pi, 30, endpoint=False)
    P = ellipse_points(10.0, 5.0, 8.0, 3.0, 1.1, t)
    P_bad = np.vstack([P, [[40.0, 40.0], [-30.0, 2.0]]])
    w = np.r_[np.ones(30), 0.0, 0.0]
    assert params_close(ellipse_from_conic(fit_conic(P_bad, w)), (10.0, 5.0, 8.0, 3.0, 1.1),
                        1e-9, 1e-9, 1e-9)


@pytest.mark.parametrize("points", [
    np.zeros((3, 2)) + [[0, 0], [1, 0], [0, 1]],                        # too few
    np.column_stack([np.arange(10.0), 2 * np.arange(10.0) + 1]),        # collinear
    np.ones((8, 2)),                                                    # coincident
    np.column_stack([np.linspace(1, 5, 20), 1 / np.linspace(1, 5, 20)]),  # hyperbola branch
])
def test_fit_conic_degenerate_raises(points):
    with pytest.raises(DegenerateError):
        fit_conic(points)


def test_fit_conic_bad_input_raises():
    with pytest.raises(InputError):
        fit_conic(np.full((10, 2), np.nan))
    with pytest.raises(InputError):
        fit_conic(np.zeros((10, 3)))
    with pytest.raises(InputError):
        fit_conic(np.random.default_rng(0).normal(size=(10, 2)), weights=-np.ones(10))


def _trimmed_one_by_one(P, rounds=3, k_sigma=3.5, min_points=8):
    """The rejection rounds of fit_conics_trimmed written out for one set (the reference)."""
    try:
        C = fit_conic(P)
        keep = np.ones(len(P), dtype=bool)
        for _ in range(rounds):
            d = sampson_distance(C, P)
            new = np.abs(d) < k_sigma * (1.4826 * np.median(np.abs(d[keep])) + 1e-12)
            if new.sum() < min_points or np.array_equal(new, keep):
                break
            keep = new
            C = fit_conic(P[keep])
    except (DegenerateError, InputError):
        return None
    return C


def test_batched_fits_equal_the_single_fits_and_keep_each_sets_error():
    rng = np.random.default_rng(21)
    truths = [(10.0, 5.0, 8.0, 3.0, 1.1), (-0.3, 0.2, 0.05, 0.04, 0.3),
              (300.0, 200.0, 90.0, 60.0, 2.0)]
    sets = []
    for truth in truths:
        t = rng.uniform(0, 2 * np.pi, 128)
        sets.append(ellipse_points(*truth, t) + 1e-3 * truth[2] * rng.normal(size=(128, 2)))
    # gross outliers: 8 of 128 points anywhere within twice the ellipse's extent
    gross = sets[2].copy()
    gross[rng.choice(len(gross), 8, replace=False)] = truths[2][:2] + rng.uniform(-180, 180, (8, 2))
    sets.append(gross)
    degenerate = [np.column_stack([np.arange(10.0), 2 * np.arange(10.0) + 1]),  # collinear
                  np.ones((8, 2)),                                             # coincident
                  np.zeros((3, 2)),                                            # too few
                  np.full((10, 2), np.nan)]                                    # not finite
    sets = sets[:2] + degenerate[:2] + sets[2:] + degenerate[2:]
    results = fit_conics(sets)
    assert len(results) == len(sets)
    for P, C in zip(sets, results):
        try:
            expected = fit_conic(P)
        except (DegenerateError, InputError) as exc:
            assert type(C) is type(exc) and str(C) == str(exc)
            continue
        assert np.array_equal(C, expected)  # the batched eigen-solvers give the same bits
    for truth, C in zip(truths[:2], results[:2]):
        assert params_close(ellipse_from_conic(C), truth, 1e-2 * truth[2], 1e-2, 2e-2)
    trimmed = fit_conics_trimmed(sets)
    for P, C in zip(sets, trimmed):
        expected = _trimmed_one_by_one(P)
        assert (C is None) == (expected is None)
        if C is not None:
            assert np.array_equal(C, expected)
    # the rejection rounds remove the gross outliers: the fit is back at the truth (to the
    # noise, 0.09 px here), which the plain fit is not
    assert params_close(ellipse_from_conic(trimmed[5]), truths[2], 0.1, 2e-3, 2e-3)
    assert not params_close(ellipse_from_conic(results[5]), truths[2], 0.1, 2e-3, 2e-3)
    assert fit_conics([]) == [] and fit_conics_trimmed([]) == []


def _contaminated(rng, truth, sigma, n_in, outlier_fraction):
    """Noisy ellipse points plus outliers: a second, concentric contour 12 % larger along an
    arc (a neighbouring edge) and a compact highlight blob just inside the rim."""
    cx, cy, a, b, theta = truth
    t = rng.uniform(0, 2 * np.pi, n_in)
    P = ellipse_points(*truth, t) + sigma * rng.normal(size=(n_in, 1)) * \
        ellipse_normals(a, b, theta, t)
    n_out = int(round(outlier_fraction * n_in / (1 - outlier_fraction)))
    n_arc = n_out // 2
    ta = rng.uniform(0.3, 1.5, n_arc)
    arc = ellipse_points(cx, cy, 1.12 * a, 1.12 * b, theta, ta) + \
        sigma * rng.normal(size=(n_arc, 2))
    tb = 3.5 + 0.05 * rng.normal(size=n_out - n_arc)
    blob = ellipse_points(cx, cy, 0.93 * a, 0.93 * b, theta, tb) + \
        0.5 * sigma * rng.normal(size=(n_out - n_arc, 2))
    return np.vstack([P, arc, blob]), n_in


@pytest.mark.parametrize("fraction", [0.15, 0.25])
@pytest.mark.parametrize("seed", range(4))
def test_refine_conic_with_structured_outliers(seed, fraction):
    rng = np.random.default_rng(seed)
    truth = (640.0 + 50 * seed, 480.0, 120.0, 70.0, 0.4 + 0.7 * seed)
    sigma, n_in = 0.25, 400
    P, n_in = _contaminated(rng, truth, sigma, n_in, fraction)
    C0 = fit_conic(P)
    C, inliers = refine_conic(P, C0)
    # a least-squares fit of the inliers alone: σ_c ≈ σ sqrt(2/N); 5σ bounds
    sigma_c = sigma * np.sqrt(2.0 / n_in)
    assert params_close(ellipse_from_conic(C), truth, 5 * sigma_c, 5 * sigma_c / 70.0,
                        5 * sigma_c / 50.0)
    # the algebraic start is clearly worse (shows the test can fail)
    assert not params_close(ellipse_from_conic(C0), truth, 5 * sigma_c, 5 * sigma_c / 70.0,
                            5 * sigma_c / 50.0)
    # Gaussian inliers beyond the ~3σ̂ threshold are lost (≈ 0.3–1 %); all outliers rejected
    assert inliers[:n_in].mean() > 0.98
    assert not inliers[n_in:].any()


def test_refine_conic_with_uniform_clutter():
    rng = np.random.default_rng(21)
    truth = (500.0, 400.0, 90.0, 60.0, 2.5)
    sigma, n_in = 0.3, 300
    t = rng.uniform(0, 2 * np.pi, n_in)
    P = ellipse_points(*truth, t) + sigma * rng.normal(size=(n_in, 1)) * \
        ellipse_normals(90.0, 60.0, 2.5, t)
    clutter = rng.uniform([380.0, 280.0], [620.0, 520.0], (120, 2))  # 29 % of all points
    C, inliers = refine_conic(np.vstack([P, clutter]), fit_conic(np.vstack([P, clutter])))
    sigma_c = sigma * np.sqrt(2.0 / n_in)
    assert params_close(ellipse_from_conic(C), truth, 5 * sigma_c, 5 * sigma_c / 60.0,
                        5 * sigma_c / 30.0)
    assert inliers[:n_in].mean() > 0.98
    # clutter that happens to lie within 3σ of the rim is indistinguishable from edge points
    d = np.abs(ellipse_distance([500.0, 400.0, np.log(90.0), np.log(60.0), 2.5], clutter))
    assert not inliers[n_in:][d > 5 * sigma].any()


def test_refine_conic_exact_and_weighted_and_linear_loss():
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    truth = (0.12, -0.05, 0.06, 0.025, 2.0)  # normalised-coordinate magnitudes
    P = ellipse_points(*truth, t)
    C0 = conic_from_ellipse(0.121, -0.049, 0.058, 0.026, 1.95)
    for loss in ("huber", "linear", "soft_l1"):
        C, inliers = refine_conic(P, C0, loss=loss)
        assert inliers.all()
        assert params_close(ellipse_from_conic(C), truth, 1e-12, 1e-10, 1e-10)
    C, _ = refine_conic(P, C0, weights=np.linspace(0.5, 2, 60), f_scale=1e-4,
                        inlier_threshold=1e-3)
    assert params_close(ellipse_from_conic(C), truth, 1e-12, 1e-10, 1e-10)


def test_refine_conic_rejects_bad_arguments():
    t = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    P = ellipse_points(0.0, 0.0, 2.0, 1.0, 0.0, t)
    C0 = conic_from_ellipse(0.0, 0.0, 2.0, 1.0, 0.0)
    with pytest.raises(InputError):
        refine_conic(P, C0, loss="tukey")
    with pytest.raises(DegenerateError):
        refine_conic(P[:4], C0)
    with pytest.raises(DegenerateError):
        refine_conic(P, np.diag([1.0, -1.0, -1.0]))
    with pytest.raises(InputError):
        refine_conic(P, C0, f_scale=-1.0)


def test_is_ellipse_is_unit_independent():
    from flangecal.geometry.conics import is_ellipse
    big_px = conic_from_ellipse(3000.0, 2000.0, 1500.0, 900.0, 0.2)  # det(A) ≈ 1e-13 here
    assert is_ellipse(big_px) and is_ellipse(-5 * big_px)
    assert is_ellipse(conic_from_ellipse(1e-3, 2e-3, 4e-4, 1e-4, 1.0))
    assert not is_ellipse(np.diag([1.0, -1.0, -1.0])) and not is_ellipse(np.eye(3))
