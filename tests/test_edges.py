"""subpixel_edges on synthetic blurred steps with exactly known edge positions.

Ground truth comes from an independent forward model: a straight step is rendered analytically
(Gaussian-blurred step, integrated over each pixel by 8×8 supersampling); a disc is drawn on a
16× supersampled grid, blurred there and area-averaged down (cv2.INTER_AREA), which is the
continuous "blur, then integrate over the pixel" camera model.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from scipy.special import ndtr

from flangecal.vision.edges import EdgeField, ellipse_samples, gaussian_gradient, subpixel_edges

LOW, HIGH = 40.0, 200.0
FILTER_SIGMA = 1.0  # the default smooth_sigma_px of subpixel_edges


def straight_step(size: int, angle: float, offset: float, sigma: float, ss: int = 8):
    """Image of a blurred straight step: bright where n·(x − c) < offset; returns (img, n, c)."""
    n = np.array([np.cos(angle), np.sin(angle)])
    c = (size - 1) / 2.0
    f = (np.arange(size * ss) + 0.5) / ss - 0.5
    X, Y = np.meshgrid(f, f)
    d = (X - c) * n[0] + (Y - c) * n[1] - offset
    fine = LOW + (HIGH - LOW) * ndtr(-d / sigma)
    return cv2.resize(fine, (size, size), interpolation=cv2.INTER_AREA), n, c


def disc_image(size: int, cx: float, cy: float, r: float, sigma: float, ss: int = 16):
    f = (np.arange(size * ss) + 0.5) / ss - 0.5
    X, Y = np.meshgrid(f, f)
    fine = np.where((X - cx) ** 2 + (Y - cy) ** 2 < r * r, HIGH, LOW).astype(np.float64)
    fine = cv2.GaussianBlur(fine, (0, 0), sigma * ss)
    return cv2.resize(fine, (size, size), interpolation=cv2.INTER_AREA)


def _straight_errors(rng, sigma, noise_dn, n_images=12):
    errs = []
    for _ in range(n_images):
        angle = rng.uniform(0, 2 * np.pi)
        offset = rng.uniform(-0.5, 0.5)
        img, n, c = straight_step(64, angle, offset, sigma)
        if noise_dn > 0:
            img = img + rng.normal(0, noise_dn, img.shape)
        tangent = np.array([-n[1], n[0]])
        s = np.arange(-15, 16)
        # predictions scattered ±2 px along the normal: the result must not depend on them
        pts = c + s[:, None] * tangent + rng.uniform(-2, 2, (len(s), 1)) * n
        found, strength = subpixel_edges(img, pts, np.tile(n, (len(s), 1)), -5, 5, polarity=1)
        assert np.all(np.isfinite(found)) and np.all(strength > 0)
        errs.append((found - c) @ n - offset)
    return np.concatenate(errs)


@pytest.mark.parametrize("sigma", [0.5, 0.8, 1.2, 1.5])
def test_straight_edges_unbiased(sigma):
    rng = np.random.default_rng(int(sigma * 10))
    clean = _straight_errors(rng, sigma, 0.0)
    # no noise: the phase-dependent error (pixel locking) stays small everywhere
    assert abs(clean.mean()) < 0.005
    assert np.abs(clean).max() < 0.025
    noisy = _straight_errors(rng, sigma, 2.0)
    # 2 DN noise on a 160 DN step: mean over ~370 points must stay unbiased to < 0.02 px
    assert abs(noisy.mean()) < 0.02
    assert noisy.std() < 0.08


def test_axis_aligned_phase_sweep():
    # Axis-aligned edges are where interpolation pulls maxima towards pixel centres; sweep the
    # sub-pixel phase and bound the locking error.
    errs = []
    for offset in np.linspace(-0.5, 0.5, 11):
        img, n, c = straight_step(48, 0.0, offset, 0.7)
        pts = c + np.arange(-8, 9)[:, None] * np.array([0.0, 1.0])
        found, _ = subpixel_edges(img, pts, np.tile(n, (len(pts), 1)), -4, 4, polarity=1)
        errs.append(np.mean((found - c) @ n) - offset)
    assert np.abs(errs).max() < 0.02


@pytest.mark.parametrize("sigma", [0.5, 1.0, 1.5])
def test_curvature_bias_and_correction(sigma):
    var_total = sigma ** 2 + 1.0 / 12.0 + FILTER_SIGMA ** 2
    for r in (10.0, 15.0, 25.0, 60.0, 150.0):
        size = int(2 * r + 24)
        cx, cy = (size - 1) / 2 + 0.31, (size - 1) / 2 - 0.17
        img = disc_image(size, cx, cy, r, sigma, ss=16 if r < 80 else 8)
        pts, normals, kappa = ellipse_samples((cx, cy, r, r, 0.0), spacing_px=1.0)
        raw, _ = subpixel_edges(img, pts, normals, -2.5, 2.5, polarity=1)
        raw_bias = np.mean(np.hypot(raw[:, 0] - cx, raw[:, 1] - cy) - r)
        # the gradient maximum of a blurred circle sits σ²/(2r) inside it ...
        assert raw_bias == pytest.approx(-var_total / (2 * r), rel=0.12, abs=0.002)
        # ... and passing the curvature removes that bias, for bright discs and dark holes
        fixed, _ = subpixel_edges(img, pts, normals, -2.5, 2.5, polarity=1, curvature_px=kappa)
        hole, _ = subpixel_edges(HIGH + LOW - img, pts, -normals, -2.5, 2.5, polarity=1,
                                 curvature_px=-kappa)
        for found in (fixed, hole):
            bias = np.mean(np.hypot(found[:, 0] - cx, found[:, 1] - cy) - r)
            assert abs(bias) < 0.006, (r, bias)


def test_polarity_and_search_interval():
    # A bright vertical bar from x = 20 to x = 30: rising edge at 20, falling edge at 30.
    size = 64
    x = np.arange(size)
    f = (np.arange(size * 8) + 0.5) / 8 - 0.5
    fine = LOW + (HIGH - LOW) * (ndtr((f - 20.0) / 0.8) - ndtr((f - 30.0) / 0.8))
    row = cv2.resize(fine[None, :], (size, 1), interpolation=cv2.INTER_AREA)[0]
    img = np.tile(row, (size, 1))
    assert img.shape == (size, size) and x.size == size
    pts = np.array([[25.0, 32.0], [25.0, 33.0]])
    nrm = np.array([[1.0, 0.0], [1.0, 0.0]])
    falling, _ = subpixel_edges(img, pts, nrm, -8, 8, polarity=1)
    rising, _ = subpixel_edges(img, pts, nrm, -8, 8, polarity=-1)
    assert np.allclose(falling[:, 0], 30.0, atol=0.02)
    assert np.allclose(rising[:, 0], 20.0, atol=0.02)
    # either polarity: both are equally strong, the one nearer the prediction wins
    near_fall, _ = subpixel_edges(img, pts + [3.0, 0.0], nrm, -12, 12, polarity=0)
    near_rise, _ = subpixel_edges(img, pts - [3.0, 0.0], nrm, -12, 12, polarity=0)
    assert np.allclose(near_fall[:, 0], 30.0, atol=0.02)
    assert np.allclose(near_rise[:, 0], 20.0, atol=0.02)
    # per-sample intervals: the first sample may only look backwards, the second forwards
    both, _ = subpixel_edges(img, pts, nrm, np.array([-8.0, 1.0]), np.array([-1.0, 8.0]), 0)
    assert both[0, 0] == pytest.approx(20.0, abs=0.02)
    assert both[1, 0] == pytest.approx(30.0, abs=0.02)
    # no edge inside the interval: NaN and zero strength
    none, strength = subpixel_edges(img, pts, nrm, -2, 2, polarity=1)
    assert np.all(np.isnan(none)) and np.all(strength == 0)
    # a peak found, then refused (within 2 px of the border), while the curvature correction
    # would estimate the edge width from the surviving peaks: nothing returned, no failure
    edge_fine = LOW + (HIGH - LOW) * ndtr((61.6 - f) / 0.8)
    edge_row = cv2.resize(edge_fine[None, :], (size, 1), interpolation=cv2.INTER_AREA)[0]
    at_border = np.tile(edge_row, (size, 1))
    refused, strength = subpixel_edges(at_border, pts + [35.0, 0.0], nrm, -3, 3, polarity=1,
                                       curvature_px=0.01)
    assert np.all(np.isnan(refused)) and np.all(strength == 0)
    # the wrong polarity inside a window holding only the falling edge finds nothing
    wrong, _ = subpixel_edges(img, pts + [5.0, 0.0], nrm, -3, 3, polarity=-1)
    assert np.all(np.isnan(wrong))


def test_per_sample_polarity_equals_one_call_per_polarity():
    """A polarity per sample gives, for every sample, the result of one call per polarity value
    with its samples (grids from each group's own lowest bound, curvature correction from each
    group's own peak widths): a ring's outer rim (falling, +1), its inner rim searched rising
    (−1) and a mixed set (0) with other windows, in one call and in three."""
    size = 96
    outer = disc_image(size, 47.3, 48.1, 30.0, 1.2)
    inner = disc_image(size, 47.3, 48.1, 14.0, 0.9)
    img = outer - inner + LOW  # a bright ring on a dark ground, blurred differently per rim
    pts_o, n_o, k_o = ellipse_samples((47.3, 48.1, 30.0, 30.0, 0.0), spacing_px=1.0)
    pts_i, n_i, k_i = ellipse_samples((47.3, 48.1, 14.0, 14.0, 0.0), spacing_px=1.0)
    rng = np.random.default_rng(7)
    groups = [(pts_o[::2], n_o[::2], k_o[::2], -2.0, 2.5, 1),
              (pts_i, n_i, k_i, -1.3, 1.7, -1),
              (pts_o[1::2] + 0.3 * n_o[1::2], n_o[1::2], k_o[1::2], -1.1, 1.9, 0)]
    pts = np.vstack([g[0] for g in groups])
    nrm = np.vstack([g[1] for g in groups])
    kap = np.concatenate([g[2] for g in groups])
    lo = np.concatenate([np.full(len(g[0]), g[3]) + rng.uniform(0, 0.3, len(g[0]))
                         for g in groups])
    hi = np.concatenate([np.full(len(g[0]), g[4]) for g in groups])
    pol = np.concatenate([np.full(len(g[0]), g[5]) for g in groups])
    order = rng.permutation(len(pts))  # the groups interleaved
    # on one gradient field (as the pose pipeline searches): the same numbers; on the bare
    # image each call filters its own crop, whose replicated border reaches a few px into the
    # searched band (1e-7 px here)
    field = EdgeField(img)
    for src, tol in ((field, 1e-12), (img, 1e-6)):
        both, strength = subpixel_edges(src, pts[order], nrm[order], lo[order], hi[order],
                                        polarity=pol[order], curvature_px=kap[order])
        for value in (1, -1, 0):
            rows = pol[order] == value
            alone, alone_strength = subpixel_edges(src, pts[order][rows], nrm[order][rows],
                                                   lo[order][rows], hi[order][rows],
                                                   polarity=value, curvature_px=kap[order][rows])
            assert np.isfinite(alone).all(axis=1).mean() > 0.9
            np.testing.assert_allclose(both[rows], alone, rtol=0, atol=tol)
            np.testing.assert_allclose(strength[rows], alone_strength, rtol=tol)
    # the rising inner rim and the falling outer rim are where the ring's rims are
    r = np.hypot(both[:, 0] - 47.3, both[:, 1] - 48.1)
    assert np.all(np.abs(r[pol[order] == 1] - 30.0) < 0.1)
    assert np.all(np.abs(r[pol[order] == -1] - 14.0) < 0.1)
    with pytest.raises(ValueError):
        subpixel_edges(img, pts[:2], nrm[:2], -1, 1, polarity=np.array([1, 2]))


def test_strength_is_gradient_magnitude_and_inputs_checked():
    img, n, c = straight_step(48, 0.4, 0.2, 1.0)
    pts = c + np.zeros((3, 2))
    _, strength = subpixel_edges(img, pts, np.tile(n, (3, 1)), -3, 3, polarity=1)
    gx, gy = gaussian_gradient(img, FILTER_SIGMA)
    expected = (HIGH - LOW) / np.sqrt(2 * np.pi * (1.0 + 1 / 12 + FILTER_SIGMA ** 2))
    assert np.allclose(strength, expected, rtol=0.03)
    assert np.hypot(gx, gy).max() == pytest.approx(expected, rel=0.05)
    with pytest.raises(ValueError):
        subpixel_edges(img, pts, np.tile(n, (2, 1)), -3, 3, polarity=1)
    with pytest.raises(ValueError):
        subpixel_edges(img, pts, np.tile(n, (3, 1)), -3, 3, polarity=2)
    found, _ = subpixel_edges(img, np.array([[np.nan, 1.0]]), n[None], -3, 3)
    assert np.all(np.isnan(found))


def test_edge_field_same_edges_as_the_image():
    """A precomputed EdgeField gives the image's edges; searches it does not cover fall back."""
    rng = np.random.default_rng(11)
    img = disc_image(160, 80.3, 79.6, 30.0, 1.1) + rng.normal(0, 2.0, (160, 160))
    pts, nrm, kap = ellipse_samples((80.3, 79.6, 30.0, 30.0, 0.0), spacing_px=1.0)
    pts = pts + rng.uniform(-1.0, 1.0, (len(pts), 1)) * nrm
    plain, s_plain = subpixel_edges(img, pts, nrm, -3, 3, 1, curvature_px=kap)
    whole = EdgeField(img)
    near = EdgeField(img, roi=(40, 40, 121, 121))   # just the disc's neighbourhood
    part = EdgeField(img, roi=(0, 0, 80, 160))      # covers only the left half: falls back
    assert near.covers(0, 0, 1, 1) is False and whole.covers(0, 0, 160, 160)
    assert np.isfinite(plain).all()
    for field in (whole, near, part):
        found, strength = subpixel_edges(field, pts, nrm, -3, 3, 1, curvature_px=kap)
        # only the replicated-border context of the filters differs (≥ 8 px away)
        assert np.max(np.abs(found - plain)) < 1e-6
        assert np.allclose(strength, s_plain, rtol=1e-6)
    # another filter scale ignores the field's gradient
    wide, _ = subpixel_edges(near, pts, nrm, -3, 3, 1, smooth_sigma_px=1.5)
    wide_ref, _ = subpixel_edges(img, pts, nrm, -3, 3, 1, smooth_sigma_px=1.5)
    assert np.array_equal(np.isnan(wide), np.isnan(wide_ref))
    assert np.nanmax(np.abs(wide - wide_ref)) < 1e-9


def test_gradient_filters_match_gradient_and_spline_prefilter():
    """The one-pass float32 FIR equals the float64 gradient followed by scipy's exact B-spline
    prefilter (an independent recursive implementation) away from the crop border."""
    from scipy.ndimage import spline_filter

    from flangecal.vision.edges import _gradient_filters

    rng = np.random.default_rng(5)
    img = disc_image(96, 47.2, 48.9, 25.0, 1.2) + rng.normal(0, 2.0, (96, 96))
    packed, cx, cy = _gradient_filters(img, FILTER_SIGMA)
    gx, gy = gaussian_gradient(img, FILTER_SIGMA)
    inner = (slice(16, -16), slice(16, -16))
    scale = np.abs(gx).max()
    assert np.abs(packed[..., 0] - gx).max() < 1e-5 * scale
    assert np.abs(packed[..., 1] - gy).max() < 1e-5 * scale
    for got, g in ((cx, gx), (cy, gy)):
        ref = spline_filter(g, order=3, mode="mirror", output=np.float64)
        assert np.abs(got[inner] - ref[inner]).max() < 1e-5 * scale
        # and they interpolate: the B-spline [1, 4, 1] / 6 of the coefficients is the gradient
        back = cv2.sepFilter2D(got, cv2.CV_64F, np.array([1, 4, 1]) / 6, np.array([1, 4, 1]) / 6)
        assert np.abs(back[inner] - g[inner]).max() < 1e-5 * scale


def test_speed_3000_samples():
    rng = np.random.default_rng(3)
    img = np.full((960, 1280), 60.0)
    cv2.ellipse(img, (640, 480), (170, 120), 17.0, 0, 360, 200.0, -1)
    img = cv2.GaussianBlur(img, (0, 0), 1.0) + rng.normal(0, 2.0, img.shape)
    pts, nrm, kap = ellipse_samples((640, 480, 170, 120, np.radians(17.0)), spacing_px=0.3)
    pts, nrm, kap = pts[:3000], nrm[:3000], kap[:3000]
    subpixel_edges(img, pts, nrm, -5, 5, 1, curvature_px=kap)
    t0 = time.perf_counter()
    found, _ = subpixel_edges(img, pts, nrm, -5, 5, 1, curvature_px=kap)
    elapsed = time.perf_counter() - t0
    assert np.isfinite(found).all()
    # a few ms on a desktop core; generous bound for loaded CI machines
    assert elapsed < 0.15


def test_ellipse_samples_geometry():
    a, b, theta = 80.0, 30.0, 0.4
    pts, normals, kappa = ellipse_samples((100.0, 50.0, a, b, theta), spacing_px=1.0)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    # points lie on the ellipse and normals point outwards
    c, s = np.cos(theta), np.sin(theta)
    local = (pts - [100.0, 50.0]) @ np.array([[c, -s], [s, c]])
    assert np.allclose((local[:, 0] / a) ** 2 + (local[:, 1] / b) ** 2, 1.0)
    assert np.all(np.einsum("ij,ij->i", normals, pts - [100.0, 50.0]) > 0)
    # curvature at the vertices: a/b² at the ends of the major axis, b/a² of the minor one
    assert -kappa.min() == pytest.approx(a / b ** 2, rel=1e-3)
    assert -kappa.max() == pytest.approx(b / a ** 2, rel=1e-3)
    # spacing close to the requested arc length
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert 0.9 < steps.mean() <= 1.01


def test_bicubic_is_the_cubic_b_spline_of_the_coefficients():
    """_bicubic against the B-spline written out tap by tap (β₃ of the distance to each of the
    16 nearest coefficients), at random positions, including integer ones."""
    from flangecal.vision.edges import _bicubic

    def beta3(d):
        d = np.abs(d)
        return np.where(d < 1, 2 / 3 - d ** 2 + d ** 3 / 2,
                        np.where(d < 2, (2 - d) ** 3 / 6, 0.0))

    rng = np.random.default_rng(4)
    coef = [rng.normal(size=(40, 50)), rng.normal(size=(40, 50))]
    x = np.concatenate([rng.uniform(1, 46.9, 200), [5.0, 20.0]])
    y = np.concatenate([rng.uniform(1, 36.9, 200), [7.0, 30.0]])
    got = _bicubic(tuple(coef), x, y)
    for c, g in zip(coef, got):
        ref = np.zeros(len(x))
        for i in range(len(x)):
            ix, iy = int(np.floor(x[i])), int(np.floor(y[i]))
            for dy in range(-1, 3):
                for dx in range(-1, 3):
                    ref[i] += (beta3(x[i] - (ix + dx)) * beta3(y[i] - (iy + dy))
                               * c[iy + dy, ix + dx])
        np.testing.assert_allclose(g, ref, atol=1e-12)


def test_directional_derivative_of_a_ramp():
    """On a linear ramp the Gaussian-derivative gradient is the ramp's slope everywhere (away
    from the border), at any sub-pixel position and direction; with or without an EdgeField."""
    from flangecal.vision.edges import directional_derivative
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:120, 0:160].astype(np.float64)
    gray = 40.0 + 0.7 * xx - 0.4 * yy
    pts = rng.uniform([30, 30], [130, 90], size=(200, 2))
    ang = rng.uniform(0, 2 * np.pi, 200)
    normals = np.column_stack([np.cos(ang), np.sin(ang)])
    expected = 0.7 * normals[:, 0] - 0.4 * normals[:, 1]
    got = directional_derivative(gray, pts, normals, 1.0)
    np.testing.assert_allclose(got, expected, atol=2e-3)
    field = EdgeField(gray, 1.0, roi=(20, 20, 140, 100))
    np.testing.assert_allclose(directional_derivative(field, pts, normals, 1.0), got, atol=1e-4)
    # outside the image or non-finite: 0
    bad = directional_derivative(gray, np.array([[-5.0, 10.0], [np.nan, 3.0]]), normals[:2], 1.0)
    np.testing.assert_array_equal(bad, [0.0, 0.0])


@pytest.mark.parametrize("sigma, scale", [(0.7, 1.0), (1.1, 1.0), (1.1, 1.3), (1.5, 1.3)])
def test_returned_sigma_is_the_total_edge_width(sigma, scale):
    """``return_sigma`` gives the edge profile's total σ: blur, pixel area and filter."""
    img = disc_image(140, 70.2, 69.7, 40.0, sigma)
    pts, nrm, kap = ellipse_samples((70.2, 69.7, 40.0, 40.0, 0.0), spacing_px=1.0)
    found, _, total = subpixel_edges(img, pts, nrm, -3, 3, 1, smooth_sigma_px=scale,
                                     curvature_px=kap, return_sigma=True)
    expected = np.sqrt(sigma ** 2 + 1.0 / 12.0 + scale ** 2)
    assert total == pytest.approx(expected, rel=0.02)
    plain, _ = subpixel_edges(img, pts, nrm, -3, 3, 1, smooth_sigma_px=scale, curvature_px=kap)
    assert np.array_equal(found, plain)
    # without curvature no width is measured
    assert np.isnan(subpixel_edges(img, pts, nrm, -3, 3, 1, return_sigma=True)[2])


def test_edge_field_at_another_scale_is_the_image_filtered_at_it():
    rng = np.random.default_rng(12)
    img = disc_image(160, 80.3, 79.6, 30.0, 1.1) + rng.normal(0, 2.0, (160, 160))
    pts, nrm, kap = ellipse_samples((80.3, 79.6, 30.0, 30.0, 0.0), spacing_px=1.0)
    field = EdgeField(img, roi=(40, 40, 121, 121))
    wide = field.at_scale(1.3)
    assert wide.sigma == 1.3 and field.at_scale(1.3) is wide and field.at_scale(1.0) is field
    assert wide.crop == EdgeField(img, 1.3, roi=(40, 40, 121, 121)).crop
    assert wide._filtered is None
    got, s_got = subpixel_edges(wide, pts, nrm, -3, 3, 1, smooth_sigma_px=1.3, curvature_px=kap)
    assert wide._filtered is not None  # the search used the field, not a crop of its own
    # a region of its own on first use
    small = EdgeField(img).at_scale(1.6, roi=(60, 60, 100, 100))
    assert small.crop == EdgeField(img, 1.6, roi=(60, 60, 100, 100)).crop
    ref, s_ref = subpixel_edges(img, pts, nrm, -3, 3, 1, smooth_sigma_px=1.3, curvature_px=kap)
    assert np.isfinite(ref).all()
    assert np.max(np.abs(got - ref)) < 1e-6 and np.allclose(s_got, s_ref, rtol=1e-6)
