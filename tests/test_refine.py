"""Refined flange pose on synthetic edge points: unbiased, covariance honest, outliers rejected."""

import numpy as np
import pytest

from flangecal.errors import DegenerateError
from flangecal.flange import paper_flange
from flangecal.geometry.transforms import exp_pose, log_pose, transform_points
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.vision.observation import FlangeObservation, edge_residuals, make_contour_edges
from flangecal.vision.refine import (FitAbandoned, noise_correlation_factor, refine_flange_pose,
                                     robust_sigma)


def _contour_samples(camera, flange2cam, center, radius, z=0.0, spacing_px=1.5):
    """Points on the projected circle and their unit normals pointing away from its centre."""
    probe = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    P = np.column_stack([center[0] + radius * np.cos(probe), center[1] + radius * np.sin(probe),
                         np.full(64, z)])
    ring = camera.project(transform_points(flange2cam, P))
    perimeter = np.sum(np.linalg.norm(np.diff(np.vstack([ring, ring[:1]]), axis=0), axis=1))
    n = int(perimeter / spacing_px)
    theta = np.linspace(0, 2 * np.pi, n, endpoint=False)
    h = 1e-6
    pts = []
    for th in (theta, theta + h):
        P = np.column_stack([center[0] + radius * np.cos(th), center[1] + radius * np.sin(th),
                             np.full(n, z)])
        pts.append(camera.project(transform_points(flange2cam, P)))
    tangent = pts[1] - pts[0]
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centre_px = camera.project(transform_points(flange2cam, [[center[0], center[1], z]]))[0]
    flip = np.sum((pts[0] - centre_px) * normal, axis=1) < 0
    normal[flip] *= -1
    return pts[0], normal, theta


def _synthetic_observation(rng, camera, flange, flange2cam, sigma_px, offset_px,
                           outlier_fraction=0.10, wall_mm=8.0, hole_extra_px=0.0):
    """Edge points with Gaussian noise, a common dark-side shift (the holes' ``hole_extra_px``
    further), outliers and a side-wall arc.

    Returns the observation and, per contour, a boolean mask of the injected bad points.
    """
    contours, bad_masks = [], []
    for name, center, radius in flange.circles():
        pts, outward, theta = _contour_samples(camera, flange2cam, center, radius)
        bright_inside = name == "outer"
        to_dark = outward if bright_inside else -outward
        shift = offset_px + (0.0 if bright_inside else hole_extra_px)
        pts = pts + to_dark * (shift + rng.normal(0, sigma_px, len(pts)))[:, None]
        bad = rng.random(len(pts)) < outlier_fraction
        pts[bad] += outward[bad] * (rng.choice([-1, 1], bad.sum())
                                    * rng.uniform(4, 12, bad.sum()))[:, None]
        if bright_inside and wall_mm > 0:
            # The side wall's silhouette: the back rim (z = -wall) where it shows outside the face.
            back, _, _ = _contour_samples(camera, flange2cam, center, radius, z=-wall_mm)
            centre_px = camera.project(transform_points(flange2cam, [[0.0, 0.0, 0.0]]))[0]
            face_r = np.interp(np.arctan2(*(back - centre_px).T[::-1]),
                               *_polar(pts[~bad], centre_px))
            shows = np.linalg.norm(back - centre_px, axis=1) > face_r + 2.0
            wall = back[shows] + rng.normal(0, sigma_px, (shows.sum(), 2))
            pts = np.vstack([pts, wall])
            bad = np.concatenate([bad, np.ones(len(wall), dtype=bool)])
        contours.append(make_contour_edges(camera, name, center, radius, pts, bright_inside))
        bad_masks.append(bad)
    return FlangeObservation("synthetic", tuple(contours), np.nan), bad_masks


def _polar(points, centre):
    ang = np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0])
    rad = np.linalg.norm(points - centre, axis=1)
    order = np.argsort(ang)
    return ang[order], rad[order]


def test_refine_monte_carlo_unbiased_and_covariance_consistent():
    rng = np.random.default_rng(2024)
    camera = default_camera()
    flange = paper_flange(thickness=8.0)
    sigma_px, offset_px = 0.15, 0.2
    normalised, errors, offsets, rejected_ok = [], [], [], []
    for _ in range(40):
        truth = sample_flange2cam(rng, camera, flange)
        obs, bad = _synthetic_observation(rng, camera, flange, truth, sigma_px, offset_px)
        # a start like the paper method's: a few 0.1° and 0.1 mm about the flange centre
        start = truth @ exp_pose(np.concatenate([rng.normal(0, 0.004, 3), rng.normal(0, 0.3, 3)]))
        fit = refine_flange_pose(obs, start)
        err = log_pose(truth, fit.flange2cam)
        errors.append(err)
        normalised.append(err @ np.linalg.solve(fit.cov6, err))
        offsets.append(fit.edge_offset_px)
        kept_bad = sum(int(np.count_nonzero(ce.inliers & b))
                       for ce, b in zip(fit.observation.contours, bad))
        rejected_ok.append(kept_bad)
        assert abs(fit.sigma_px - sigma_px) < 0.2 * sigma_px
    errors = np.array(errors)
    chi2 = np.array(normalised)
    # χ²₆: mean 6, the mean of 40 has σ ≈ sqrt(12/40) ≈ 0.55
    assert 6 - 2.0 < chi2.mean() < 6 + 2.0, chi2.mean()
    # unbiased: mean error within 3 standard errors on every component
    se = errors.std(axis=0, ddof=1) / np.sqrt(len(errors))
    assert np.all(np.abs(errors.mean(axis=0)) < 3.5 * se)
    assert abs(np.mean(offsets) - offset_px) < 0.02
    assert max(rejected_ok) == 0


def test_refine_without_noise_is_exact_and_rejects_wall():
    rng = np.random.default_rng(7)
    camera = default_camera()
    flange = paper_flange(thickness=8.0)
    truth = sample_flange2cam(rng, camera, flange)
    obs, bad = _synthetic_observation(rng, camera, flange, truth, 0.0, 0.0, outlier_fraction=0.1)
    start = truth @ exp_pose([0.01, -0.005, 0.004, 0.5, -0.4, 1.0])
    fit = refine_flange_pose(obs, start)
    err = log_pose(truth, fit.flange2cam)
    assert np.linalg.norm(err[:3]) < 1e-7 and np.linalg.norm(err[3:]) < 1e-5
    for ce, b in zip(fit.observation.contours, bad):
        assert np.array_equal(ce.inliers, ~b)


def _larger_holes(seed):
    """(rng, camera, flange, truth, observation, start): noise-free edge points of a thin plate
    with a common offset of 0.3 px and holes 0.5 px larger than that predicts (a lit bore),
    and a start a few tenths of a mm and degrees off."""
    rng = np.random.default_rng(seed)
    camera = default_camera()
    flange = paper_flange(thickness=0.0)
    truth = sample_flange2cam(rng, camera, flange)
    obs, _ = _synthetic_observation(rng, camera, flange, truth, 0.0, 0.3, outlier_fraction=0.0,
                                    wall_mm=0.0, hole_extra_px=-0.5)
    start = truth @ exp_pose([0.002, -0.001, 0.001, 0.2, -0.1, 0.5])
    return rng, camera, flange, truth, obs, start


def test_holes_own_edge_offset_removes_the_range_bias_of_holes_that_look_larger():
    """Holes whose edges sit 0.5 px further out than the rim's offset predicts (a lit bore):
    the common-offset fit trades that against the distance (the flange too near), the fit with the
    holes' own offset recovers the pose exactly and measures the 0.5 px."""
    rng, camera, flange, truth, obs, start = _larger_holes(11)
    common = refine_flange_pose(obs, start)
    ray = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
    assert (common.flange2cam[:3, 3] - truth[:3, 3]) @ ray < -0.5  # too near, 0.75 mm here
    own = refine_flange_pose(obs, start, hole_edge_offset=True)
    err = log_pose(truth, own.flange2cam)
    assert np.linalg.norm(err[:3]) < 1e-7 and np.linalg.norm(err[3:]) < 1e-4
    assert own.edge_offset_px == pytest.approx(0.3, abs=1e-5)
    assert own.hole_edge_offset_px == pytest.approx(-0.5, abs=1e-5)
    assert common.hole_edge_offset_px == 0.0 and common.hole_edge_offset_std_px == 0.0
    # the holes' offset travels with their points: the common offset alone reproduces the fit
    # (what the joint calibration evaluates), which it does not on the raw observation
    assert np.max(np.abs(edge_residuals(own.flange2cam, own.observation,
                                        own.edge_offset_px))) < 1e-6
    assert np.max(np.abs(edge_residuals(own.flange2cam, obs, own.edge_offset_px))) > 0.4
    assert [c.extra_offset_px for c in own.observation.contours][1:] == \
        pytest.approx([-0.5] * len(flange.holes), abs=1e-5)


def test_holes_own_edge_offset_covariance_is_consistent_and_wider():
    """With noise the fit stays unbiased, its covariance describes its scatter (χ²₆), and it
    is wider along the line of sight than the common-offset fit's: the holes' sizes no longer
    fix the offset against the distance."""
    rng = np.random.default_rng(5)
    camera = default_camera()
    flange = paper_flange(thickness=0.0)
    chi2, wider, extra = [], [], []
    for _ in range(25):
        truth = sample_flange2cam(rng, camera, flange)
        obs, _ = _synthetic_observation(rng, camera, flange, truth, 0.15, 0.2,
                                        outlier_fraction=0.0, wall_mm=0.0, hole_extra_px=-0.4)
        own = refine_flange_pose(obs, truth, hole_edge_offset=True)
        err = log_pose(truth, own.flange2cam)
        chi2.append(err @ np.linalg.solve(own.cov6, err))
        extra.append((own.hole_edge_offset_px + 0.4) / own.hole_edge_offset_std_px)
        # on sound holes (no extra shift) the common offset's fit is the narrower one
        sound, _ = _synthetic_observation(rng, camera, flange, truth, 0.15, 0.2,
                                          outlier_fraction=0.0, wall_mm=0.0)
        common = refine_flange_pose(sound, truth)
        ray = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
        wider.append(ray @ own.cov6[3:, 3:] @ ray > 1.5 * ray @ common.cov6[3:, 3:] @ ray)
    assert 6 - 2.2 < np.mean(chi2) < 6 + 2.2, np.mean(chi2)
    assert abs(np.mean(extra)) < 3.0 / np.sqrt(len(extra)) * 1.5 and 0.5 < np.std(extra) < 1.6
    assert all(wider)


def test_held_common_offset_with_the_holes_own_and_its_uncertainty_in_the_covariance():
    """The common offset held (``fit_edge_offset=False``) and the holes' own offset fitted: at
    the true common offset the pose and the holes' extra 0.5 px come out exact; with noise,
    ``edge_offset_std_px`` adds std² (dθ/dδ)(dθ/dδ)ᵀ to the covariance, dθ/dδ as refits
    held at δ ± h measure it, and leaves the estimate as it was."""
    rng, camera, flange, truth, exact, start = _larger_holes(23)
    held = refine_flange_pose(exact, start, init_edge_offset_px=0.3, fit_edge_offset=False,
                              hole_edge_offset=True)
    err = log_pose(truth, held.flange2cam)
    assert np.linalg.norm(err[:3]) < 1e-7 and np.linalg.norm(err[3:]) < 1e-4
    assert held.edge_offset_px == 0.3 and held.edge_offset_std_px == 0.0
    assert held.hole_edge_offset_px == pytest.approx(-0.5, abs=1e-5)
    assert held.hole_edge_offset_std_px > 0

    obs, _ = _synthetic_observation(rng, camera, flange, truth, 0.1, 0.3, outlier_fraction=0.0,
                                    wall_mm=0.0, hole_extra_px=-0.5)
    h, std = 0.02, 0.08

    def held_at(offset, offset_std=0.0):
        return refine_flange_pose(obs, truth, init_edge_offset_px=offset, fit_edge_offset=False,
                                  hole_edge_offset=True, edge_offset_std_px=offset_std)

    moved = log_pose(held_at(0.3 + h).flange2cam, held_at(0.3 - h).flange2cam) / (2 * h)
    assert np.linalg.norm(moved[3:]) > 1.0  # mm per px of offset: the distance follows it
    plain, with_std = held_at(0.3), held_at(0.3, std)
    assert np.allclose(with_std.flange2cam, plain.flange2cam)
    assert with_std.edge_offset_std_px == std
    added = with_std.cov6 - plain.cov6
    assert np.allclose(added, std ** 2 * np.outer(moved, moved),
                       atol=0.01 * std ** 2 * float(moved @ moved))


def _larger_tips(seed, tip_shift_px=-0.3, hole_extra_px=0.0):
    """(camera, flange, truth, observation, start): noise-free edge points of a thin plate
    with a common offset of 0.3 px whose holes' tips — the samples whose outward normal lies
    within 45° of the perpendicular to the face's tilt there — sit ``tip_shift_px`` further
    (a lit wall seen edge-on: the edge outside the mouth), flagged as tips."""
    from flangecal.vision.flange_pose import LIT_TIP_COS, _tilt_directions_px

    rng = np.random.default_rng(seed)
    camera = default_camera()
    flange = paper_flange(thickness=0.0)
    truth = sample_flange2cam(rng, camera, flange)
    tilt = _tilt_directions_px(camera, truth, [c for _, c, _ in flange.circles()])
    contours = []
    for (name, center, radius), direction in zip(flange.circles(), tilt):
        pts, outward, _ = _contour_samples(camera, truth, center, radius)
        hole = name != "outer"
        tip = (np.abs(outward @ direction) < LIT_TIP_COS) if hole else None
        shift = 0.3 + (hole_extra_px + tip_shift_px * tip if hole else 0.0)
        pts = pts + (-outward if hole else outward) * np.asarray(shift).reshape(-1, 1)
        contours.append(make_contour_edges(camera, name, center, radius, pts, not hole,
                                           tip=tip))
    start = truth @ exp_pose([0.002, -0.001, 0.001, 0.2, -0.1, 0.5])
    return camera, flange, truth, FlangeObservation("tips", tuple(contours), np.nan), start


def test_tips_own_edge_offset_removes_the_range_bias_of_tips_that_look_larger():
    """Holes whose tips alone sit 0.3 px further out: a common-offset fit that keeps every
    point (in noise of their size it does) takes the holes for larger and the flange for
    nearer (noise-free, the robust fit would reject the tips instead); with the tips' own
    offset the pose comes out exact,
    the 0.3 px is measured and stored with the tips (the common offset alone then reproduces
    the fit), and it combines with the holes' own offset."""
    camera, flange, truth, obs, start = _larger_tips(31)
    ray = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
    common = refine_flange_pose(obs, start, loss="linear", reject_sigma=1e9, max_warmup=0)
    assert (common.flange2cam[:3, 3] - truth[:3, 3]) @ ray < -0.1
    assert common.tip_edge_offset_px == 0.0
    tips = refine_flange_pose(obs, start, tip_edge_offset=True)
    err = log_pose(truth, tips.flange2cam)
    assert np.linalg.norm(err[:3]) < 1e-7 and np.linalg.norm(err[3:]) < 1e-4
    assert tips.edge_offset_px == pytest.approx(0.3, abs=1e-5)
    assert tips.tip_edge_offset_px == pytest.approx(-0.3, abs=1e-5)
    assert np.max(np.abs(edge_residuals(tips.flange2cam, tips.observation,
                                        tips.edge_offset_px))) < 1e-4
    assert np.max(np.abs(edge_residuals(tips.flange2cam, obs, tips.edge_offset_px))) > 0.25
    assert [c.tip_offset_px for c in tips.observation.contours] == \
        pytest.approx([0.0] + [-0.3] * len(flange.holes), abs=1e-5)
    # with the holes' own offset too (lit bores whose mouths are weak all round)
    camera, flange, truth, obs, start = _larger_tips(32, hole_extra_px=-0.2)
    both = refine_flange_pose(obs, start, hole_edge_offset=True, tip_edge_offset=True)
    err = log_pose(truth, both.flange2cam)
    assert np.linalg.norm(err[:3]) < 1e-7 and np.linalg.norm(err[3:]) < 1e-4
    assert both.hole_edge_offset_px == pytest.approx(-0.2, abs=1e-5)
    assert both.tip_edge_offset_px == pytest.approx(-0.3, abs=1e-5)
    assert both.hole_edge_offset_std_px > 0
    # the common offset held: the tips' offset is still measured
    held = refine_flange_pose(obs, start, init_edge_offset_px=0.3, fit_edge_offset=False,
                              hole_edge_offset=True, tip_edge_offset=True)
    assert held.tip_edge_offset_px == pytest.approx(-0.3, abs=1e-5)
    assert held.hole_edge_offset_px == pytest.approx(-0.2, abs=1e-5)
    assert both.tip_edge_offset_std_px > 0 and common.tip_edge_offset_std_px == 0.0
    # without tip points the option is ignored, not a singular fit
    plain, _ = _synthetic_observation(np.random.default_rng(3), camera, flange, truth, 0.0,
                                      0.3, outlier_fraction=0.0, wall_mm=0.0)
    fit = refine_flange_pose(plain, start, tip_edge_offset=True)
    assert fit.tip_edge_offset_px == 0.0
    assert np.linalg.norm(log_pose(truth, fit.flange2cam)[3:]) < 1e-4


def test_abandon_score_stops_after_the_warm_up():
    """The warm-up's score estimates the result's σ · points / inliers: a threshold below it
    stops the fit, one above it leaves the fit exactly as without a threshold."""
    rng = np.random.default_rng(11)
    camera = default_camera()
    flange = paper_flange()
    truth = sample_flange2cam(rng, camera, flange)
    sigma_px, outliers = 0.15, 0.10
    obs, _ = _synthetic_observation(rng, camera, flange, truth, sigma_px, 0.2,
                                    outlier_fraction=outliers, wall_mm=0.0)
    start = truth @ exp_pose([0.004, -0.003, 0.002, 0.3, -0.2, 0.5])
    full = refine_flange_pose(obs, start, max_warmup=1, max_rounds=1)
    full_score = full.sigma_px * full.n_points / full.n_inliers
    # ~1200 points: the MAD σ is good to a few %; a share ~ (outlier share, minus the
    # outliers' 4-12 px that land inside 3.5 σ) of the points lies outside
    expected = sigma_px / (1.0 - outliers)
    assert abs(full_score / expected - 1.0) < 0.15
    with pytest.raises(FitAbandoned) as caught:
        refine_flange_pose(obs, start, max_warmup=1, max_rounds=1,
                           abandon_score=0.5 * expected)
    # the warm-up stops 1 σ of the estimate short of the optimum: its score is a little
    # higher (1.0-1.23 over 20 seeds), never below the 0.8 the branch comparison allows for
    assert 0.8 * full_score <= caught.value.score <= 1.5 * full_score
    kept = refine_flange_pose(obs, start, max_warmup=1, max_rounds=1,
                              abandon_score=2.0 * expected)
    assert np.array_equal(kept.flange2cam, full.flange2cam)
    assert np.array_equal(kept.cov6, full.cov6)


def test_fixed_offset_and_degenerate_input():
    rng = np.random.default_rng(3)
    camera = default_camera()
    flange = paper_flange()
    truth = sample_flange2cam(rng, camera, flange)
    obs, _ = _synthetic_observation(rng, camera, flange, truth, 0.1, 0.0, outlier_fraction=0.0,
                                    wall_mm=0.0)
    fit = refine_flange_pose(obs, truth, fit_edge_offset=False)
    assert fit.edge_offset_px == 0.0 and fit.edge_offset_std_px == 0.0
    assert fit.cov6.shape == (6, 6) and np.all(np.linalg.eigvalsh(fit.cov6) > 0)
    tiny = FlangeObservation("tiny", (make_contour_edges(
        camera, "outer", [0, 0], 25.0, obs.contours[0].points_px[:5], True),), np.nan)
    with pytest.raises(DegenerateError):
        refine_flange_pose(tiny, truth)


def test_robust_sigma():
    rng = np.random.default_rng(0)
    r = rng.normal(0, 0.3, 20000)
    assert abs(robust_sigma(r) - 0.3) < 0.01
    # 10 % gross outliers on both sides: the median of |r| is then σ·Φ⁻¹(0.5 + 0.5·(0.5/0.9)),
    # 0.765σ, so the MAD scale reads 1.134σ, not ∞
    r[:1000], r[1000:2000] = 50.0, -50.0
    assert abs(robust_sigma(r) / 0.3 - 1.134) < 0.03


def test_noise_correlation_factor():
    rng = np.random.default_rng(4)
    white = [rng.normal(size=4000) for _ in range(3)]
    assert 1.0 <= noise_correlation_factor(white) < 1.1
    # a moving average of 4 white samples: ρ_k = (4 − k)/4, factor 1 + 2·(3+2+1)/4 = 4
    smooth = [np.convolve(rng.normal(size=20000), np.ones(4) / 4, mode="valid")]
    assert abs(noise_correlation_factor(smooth) - 4.0) < 0.3


def test_noise_correlation_factor_per_contour_mixture():
    """Contours of different lengths and correlations pool as the point-weighted mean of each
    contour's own ``1 + 2 Σ ρ_k`` (lags up to min(10, n // 4), stopping at the first ρ ≤ 0);
    contours of < 8 points or without variance do not count."""
    rng = np.random.default_rng(9)

    def one(r):
        r = r - r.mean()
        var = np.mean(r * r)
        total = 0.0
        for k in range(1, min(10, r.size // 4) + 1):
            rho = np.mean(r[:-k] * r[k:]) / var
            if rho <= 0:
                break
            total += rho
        return 1.0 + 2.0 * total

    parts = [np.convolve(rng.normal(size=n + 4), np.ones(w), mode="valid")[:n]
             for n, w in ((300, 4), (41, 1), (90, 3), (23, 2), (9, 2))]
    short, flat = rng.normal(size=5), np.full(30, 0.7)
    expected = sum(p.size * one(p) for p in parts) / sum(p.size for p in parts)
    got = noise_correlation_factor(parts[:2] + [short] + parts[2:] + [flat])
    assert abs(got - max(expected, 1.0)) < 1e-9, (got, expected)


@pytest.mark.parametrize("loss", ["linear", "huber", "cauchy"])
def test_fit_reaches_the_optimum_of_scipy_least_squares(loss):
    """The Levenberg–Marquardt of refine._fit (noise-scaled stopping) lands on the optimum that
    scipy's least_squares (trust-region reflective, its own robust-loss handling) finds for the
    same objective, to a small fraction of the estimate's standard deviation."""
    from scipy.optimize import least_squares

    from flangecal.vision.observation import PreparedEdges
    from flangecal.vision.refine import _FINAL_TOL_SIGMA, _fit

    rng = np.random.default_rng(11)
    camera = default_camera()
    flange = paper_flange(thickness=8.0)
    truth = sample_flange2cam(rng, camera, flange)
    obs, _ = _synthetic_observation(rng, camera, flange, truth, 0.15, 0.2, outlier_fraction=0.05)
    prepared = PreparedEdges(obs, inliers_only=False)
    start = exp_pose(np.concatenate([rng.normal(0, 0.003, 3), rng.normal(0, 0.3, 3)])) @ truth
    f_scale = 0.25

    def evaluate(T, extra):
        res, J6 = prepared.residuals_and_jacobian(T, extra[0])
        return res, np.hstack([J6, -prepared.offset_weight[:, None]])

    mask = np.ones(prepared.n, dtype=bool)
    res0, jac0 = evaluate(start, np.array([0.0]))
    T, extra, res, jac = _fit(evaluate, mask, start, np.array([0.0]), res0, jac0, loss, f_scale,
                              50, _FINAL_TOL_SIGMA)
    # the same objective for scipy, parametrised about the start
    sol = least_squares(lambda x: prepared.residuals(exp_pose(x[:6]) @ start, x[6]),
                        np.zeros(7), method="trf", loss=loss, f_scale=f_scale, x_scale="jac",
                        xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=500)
    T_ref = exp_pose(sol.x[:6]) @ start
    # difference in units of the estimate's standard deviation (σ² (JᵀJ)⁻¹ of the fit)
    delta = np.concatenate([log_pose(T_ref, T), [sol.x[6] - extra[0]]])
    sigma2 = np.sum(res ** 2) / (res.size - 7)
    mahalanobis = float(np.sqrt(delta @ (jac.T @ jac) @ delta / sigma2))
    assert mahalanobis < 0.02, mahalanobis


def test_written_out_step_exponential_equals_exp_pose():
    """The fits' Rodrigues step equals exp_pose (scipy's rotation) from 1e-12 rad to 3 rad,
    through the series branch below 1e-8 rad."""
    from flangecal.vision.refine import _exp_pose_small

    rng = np.random.default_rng(21)
    for scale in (1e-12, 1e-9, 1e-7, 1e-4, 0.1, 1.0, 3.0):
        for _ in range(50):
            delta = rng.normal(size=6) * scale
            np.testing.assert_allclose(_exp_pose_small(delta), exp_pose(delta), rtol=0,
                                       atol=2e-15 * max(1.0, float(np.abs(delta).max())))


def _heteroscedastic_observation(rng, camera, flange, flange2cam, sigma_by_kind, wall_mm=8.0):
    """Edge points of the face contours and of the side wall's back rim (its own contour at
    z = −wall_mm, where it shows outside the face), each kind with its own Gaussian noise σ
    along the contour normal (``sigma_by_kind``: ``outer``, ``hole``, ``wall``); no offset, no
    outliers, independent noise."""
    contours = []
    centre_px = camera.project(transform_points(flange2cam, [[0.0, 0.0, 0.0]]))[0]
    for name, center, radius in flange.circles():
        pts, outward, _ = _contour_samples(camera, flange2cam, center, radius)
        outer = name == "outer"
        sigma = sigma_by_kind["outer" if outer else "hole"]
        noisy = pts + outward * rng.normal(0, sigma, len(pts))[:, None]
        contours.append(make_contour_edges(camera, name, center, radius, noisy, outer))
        if outer:
            back, back_out, _ = _contour_samples(camera, flange2cam, center, radius, z=-wall_mm)
            face_r = np.interp(np.arctan2(*(back - centre_px).T[::-1]), *_polar(pts, centre_px))
            shows = np.linalg.norm(back - centre_px, axis=1) > face_r + 2.0
            wall = back[shows] + back_out[shows] * rng.normal(0, sigma_by_kind["wall"],
                                                               shows.sum())[:, None]
            wall_contour = make_contour_edges(camera, "outer_wall", center, radius, wall, True,
                                              plane_z_mm=-wall_mm)
    return FlangeObservation("heteroscedastic", tuple(contours) + (wall_contour,), np.nan)


def _gls_covariance(observation, flange2cam, sigma_of_contour):
    """(Jᵀ Σ⁻¹ J)⁻¹ of pose and edge offset at the truth for independent noise of the given σ
    per contour: the covariance of the maximum-likelihood estimate, and the sandwich
    covariance of the equal-weight least-squares estimate under the same noise."""
    from flangecal.vision.observation import PreparedEdges

    prepared = PreparedEdges(observation, inliers_only=False)
    _, J6 = prepared.residuals_and_jacobian(flange2cam, 0.0)
    J = np.hstack([J6, -prepared.offset_weight[:, None]])
    var = np.repeat(np.asarray(sigma_of_contour, dtype=np.float64) ** 2, prepared.counts)
    gls = np.linalg.inv(J.T @ (J / var[:, None]))
    bread = np.linalg.inv(J.T @ J)
    ols = bread @ (J.T @ (J * var[:, None])) @ bread
    return gls[:6, :6], ols[:6, :6]


def test_contour_noise_levels_weights_and_covariance():
    """With unequal edge noise per contour kind (a noisy side-wall back rim), the fit finds each
    kind's σ, weights by it, and reports the maximum-likelihood covariance; the estimate's
    scatter matches that covariance and is below the equal-weight fit's."""
    rng = np.random.default_rng(77)
    camera = default_camera()
    flange = paper_flange(thickness=8.0)
    sigma_by_kind = {"outer": 0.06, "hole": 0.09, "wall": 0.30}
    chi2_weighted, err_weighted, err_equal = [], [], []
    trials = 0
    while trials < 40:
        truth = sample_flange2cam(rng, camera, flange)
        obs = _heteroscedastic_observation(rng, camera, flange, truth, sigma_by_kind)
        if obs.contour("outer_wall").n_points < 40:
            continue  # a near-frontal view shows no wall band
        trials += 1
        kinds = ["wall" if c.plane_z_mm != 0 else "outer" if c.name == "outer" else "hole"
                 for c in obs.contours]
        start = truth @ exp_pose(np.concatenate([rng.normal(0, 0.002, 3),
                                                 rng.normal(0, 0.2, 3)]))
        fit = refine_flange_pose(obs, start, account_correlation=False, noise_model="class")
        equal = refine_flange_pose(obs, start, account_correlation=False,
                                   noise_model="common")
        # each kind's σ from its own points (holes pooled: 5 × ≈ 90 points, the wall ≥ 40):
        # the RMS of n points is within ≈ 3/√(2n) relative, the prior of 30 pooled points
        # moves the wall's by < 20 %
        for kind, sigma in zip(kinds, fit.contour_sigma_px):
            n = sum(c.n_points for c, k in zip(obs.contours, kinds) if k == kind)
            tol = 3.0 / np.sqrt(2 * n) + (0.2 if kind == "wall" else 0.05)
            assert abs(sigma / sigma_by_kind[kind] - 1.0) < tol, (kind, sigma)
        gls, ols = _gls_covariance(obs, truth, [sigma_by_kind[k] for k in kinds])
        # the reported covariance is the maximum-likelihood one (up to the σ estimates)
        ratio = np.trace(fit.cov6[:3, :3]) / np.trace(gls[:3, :3])
        assert 0.7 < ratio < 1.4, ratio
        err_w, err_e = log_pose(truth, fit.flange2cam), log_pose(truth, equal.flange2cam)
        chi2_weighted.append(err_w @ np.linalg.solve(fit.cov6, err_w))
        err_weighted.append(err_w @ np.linalg.solve(gls, err_w))
        err_equal.append(err_e @ np.linalg.solve(gls, err_e))
    # χ²₆ of 40 trials: mean 6 ± 0.55
    assert 6 - 2.0 < np.mean(chi2_weighted) < 6 + 2.0, np.mean(chi2_weighted)
    # measured against the maximum-likelihood covariance, the weighted estimate scatters as
    # χ²₆ and the equal-weight estimate more (its covariance exceeds the Cramér–Rao bound)
    assert 6 - 2.0 < np.mean(err_weighted) < 6 + 2.0, np.mean(err_weighted)
    assert np.mean(err_equal) > np.mean(err_weighted) + 2.0, (np.mean(err_equal),
                                                              np.mean(err_weighted))
