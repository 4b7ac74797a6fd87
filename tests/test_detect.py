"""detect_flange on images from flangecal.sim.render, checked against render_truth.

The bulk runs (≥ 30 random renders per kind) use a 640×480 crop of the default sensor with the
same lens (f = 1600 px), so the flange has its real size in pixels (Ø ≈ 150–290 px) while a
render costs a quarter of a full frame; a few full 1280×960 frames check the real image size.
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import lru_cache

import cv2
import numpy as np
import pytest

from flangecal.camera import CameraModel
from flangecal.errors import DetectionError
from flangecal.flange import FlangeModel, Hole, paper_flange
from flangecal.geometry.transforms import angle_between_deg
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.sim.render import RenderOptions, render_flange, render_truth
from flangecal.vision.detect import (Detection, _sampson_px, conic_of_ellipse, detect_flange,
                                     ellipse_of_conic, fit_ellipse_robust, to_gray)
from flangecal.vision.flange_pose import estimate_flange_pose
from flangecal.vision.overlay import draw_overlay

N_PER_KIND = 30


def crop_camera(width: int = 640, height: int = 480) -> CameraModel:
    full = default_camera()
    K = full.K.copy()
    K[0, 2] = (width - 1) / 2 + 3.7
    K[1, 2] = (height - 1) / 2 - 2.9
    return CameraModel(K, full.dist, width, height, source="crop")


KINDS = {
    "thin": (0.0, RenderOptions.realistic()),
    "thick": (8.0, RenderOptions.thick()),
    "clutter": (0.0, replace(RenderOptions.realistic(), clutter=12)),
    "colour": (8.0, replace(RenderOptions.thick(), color=True)),
}
# Largest rim error (px) of the coarse ellipse: gamma moves a thin plate's edge by ~0.3 px; a
# side wall thinner than the blur merges with the rim and can pull it by ~1-2 px.
RIM_TOL = {"thin": 0.8, "thick": 1.5, "clutter": 0.8, "colour": 1.5}


@lru_cache(maxsize=None)
def scenes(kind: str, n: int = N_PER_KIND, full_size: bool = False):
    thickness, options = KINDS[kind]
    camera = default_camera() if full_size else crop_camera()
    flange = paper_flange(thickness)
    rng = np.random.default_rng({"thin": 11, "thick": 12, "clutter": 13, "colour": 14}[kind]
                                + 100 * full_size)
    out = []
    for _ in range(n):
        pose = sample_flange2cam(rng, camera, flange)
        image = render_flange(camera, flange, pose, options, rng)
        out.append((image, pose, render_truth(camera, flange, pose)))
    return camera, flange, out


def check_detection(det: Detection, truth: dict, flange: FlangeModel, rim_tol: float) -> None:
    """Every found hole carries the right name; the rim ellipse lies on the true rim."""
    centers = truth["centers_px"]
    for name, ell in det.holes.items():
        err = math.hypot(ell[0] - centers[name][0], ell[1] - centers[name][1])
        # far closer to its own true centre than to any other hole (≥ 40 px apart)
        assert err < 0.35 * ell[3] + 0.5, (name, err)
        others = [math.hypot(ell[0] - c[0], ell[1] - c[1]) for k, c in centers.items()
                  if k not in (name, "outer")]
        assert err < min(others)
    assert set(det.holes) | set(det.missing) == {h.name for h in flange.holes}
    assert flange.pin.name in det.holes
    rim_err = np.abs(_sampson_px(det.outer, truth["outer"])).max()
    assert rim_err < rim_tol, rim_err


@pytest.mark.parametrize("kind", list(KINDS))
def test_detection_rate_random_renders(kind):
    camera, flange, items = scenes(kind)
    for image, _, truth in items:
        det = detect_flange(image, camera, flange)
        check_detection(det, truth, flange, RIM_TOL[kind])
        assert det.missing == ()
        assert det.gray.shape == image.shape[:2] and det.gray.dtype == np.float64
        assert det.runner_up_error_mm > det.assignment_error_mm


@pytest.mark.parametrize("kind", ["thin", "thick", "clutter", "colour"])
def test_full_frames(kind):
    camera, flange, items = scenes(kind, 2, True)
    for image, _, truth in items:
        det = detect_flange(image, camera, flange)
        check_detection(det, truth, flange, RIM_TOL[kind])
        # contour points are real boundary points of the right contours
        rim = det.contour_points["outer"]
        assert len(rim) > 100
        assert np.median(np.abs(_sampson_px(det.outer, rim))) < 0.5
        for name in det.holes:
            pts = det.contour_points[name]
            assert pts.shape[1] == 2 and len(pts) >= 6


def test_uint16_input_and_grey_conversion():
    camera = crop_camera()
    flange = paper_flange()
    rng = np.random.default_rng(5)
    pose = sample_flange2cam(rng, camera, flange)
    options = replace(RenderOptions.realistic(), bit_depth=12)
    image = render_flange(camera, flange, pose, options, rng)
    assert image.dtype == np.uint16 and image.max() > 255
    det = detect_flange(image, camera, flange)
    check_detection(det, render_truth(camera, flange, pose), flange, 0.8)
    assert det.gray.max() <= 255.0 + 1e-9
    bgr = np.dstack([np.full((4, 4), 10, np.uint8), np.full((4, 4), 20, np.uint8),
                     np.full((4, 4), 30, np.uint8)])
    assert np.allclose(to_gray(bgr), 0.114 * 10 + 0.587 * 20 + 0.299 * 30)


# --------------------------------------------------------------------------------------------
# failures that must be reported, never guessed
def test_empty_and_decoy_images_raise():
    camera = crop_camera()
    flange = paper_flange()
    rng = np.random.default_rng(2)
    empty = np.clip(90 + rng.normal(0, 3, (480, 640)), 0, 255).astype(np.uint8)
    with pytest.raises(DetectionError, match="no flange"):
        detect_flange(empty, camera, flange)
    # a bright disc with five dark dots on a regular pentagon: hole-like, but not this pattern
    decoy = np.full((480, 640), 60.0)
    cv2.circle(decoy, (320, 240), 110, 200.0, -1, cv2.LINE_AA)
    for k in range(5):
        a = 2 * math.pi * k / 5
        cv2.circle(decoy, (int(320 + 85 * math.cos(a)), int(240 + 85 * math.sin(a))), 12, 30.0,
                   -1, cv2.LINE_AA)
    decoy = cv2.GaussianBlur(decoy, (0, 0), 1.0) + rng.normal(0, 2, decoy.shape)
    with pytest.raises(DetectionError):
        detect_flange(np.clip(decoy, 0, 255).astype(np.uint8), camera, flange)


def _shifted_pose(camera, flange, rng, rim_min_x):
    """A pose whose rim's leftmost point is at ``rim_min_x`` px (holes all inside)."""
    pose = sample_flange2cam(rng, camera, flange)
    for _ in range(6):
        rim = render_truth(camera, flange, pose)["outer"]
        z = pose[2, 3]
        pose = pose.copy()
        pose[0, 3] -= (rim[:, 0].min() - rim_min_x) * z / camera.K[0, 0]
    return pose


@pytest.mark.parametrize("rim_min_x", [-12.0, 1.0])
def test_flange_cut_by_border_raises(rim_min_x):
    camera = crop_camera()
    flange = paper_flange()
    pose = _shifted_pose(camera, flange, np.random.default_rng(8), rim_min_x)
    truth = render_truth(camera, flange, pose)
    assert truth["outer"][:, 0].min() == pytest.approx(rim_min_x, abs=0.5)
    image = render_flange(camera, flange, pose, RenderOptions.realistic(),
                          np.random.default_rng(1))
    with pytest.raises(DetectionError, match="border"):
        detect_flange(image, camera, flange)


def _cover_holes(image, truth, names, rng):
    """Paint the named holes over with the surrounding face level (a highlight / a sticker)."""
    out = image.astype(np.float64).copy()
    face = truth["face_coverage"] > 0.999
    for name in names:
        mask = np.zeros(image.shape[:2], np.uint8)
        cv2.fillPoly(mask, [np.round(truth[name] * 16).astype(np.int32)], 255, cv2.LINE_8, 4)
        mask = cv2.dilate(mask, np.ones((7, 7), np.uint8))
        ring = cv2.dilate(mask, np.ones((15, 15), np.uint8)) & ~mask
        level = np.median(out[(ring > 0) & face])
        out[mask > 0] = level + rng.normal(0, 1.5, int((mask > 0).sum()))
    return np.clip(out, 0, 255).astype(np.uint8)


def test_hidden_holes():
    camera, flange, items = scenes("thin")
    rng = np.random.default_rng(4)
    image, _, truth = items[0]
    # one bolt hidden: still a detection, the bolt is listed as missing
    det = detect_flange(_cover_holes(image, truth, ["bolt2"], rng), camera, flange)
    assert det.missing == ("bolt2",)
    check_detection(det, truth, flange, 0.8)
    # two bolts hidden: pin + 2 bolts remain, enough
    det = detect_flange(_cover_holes(image, truth, ["bolt1", "bolt3"], rng), camera, flange)
    assert set(det.missing) == {"bolt1", "bolt3"}
    check_detection(det, truth, flange, 0.8)
    # the pin hidden: the x axis is unknown, a clear error
    with pytest.raises(DetectionError, match="pin"):
        detect_flange(_cover_holes(image, truth, ["pin"], rng), camera, flange)
    # three bolts hidden: pin + 1 bolt is too little
    with pytest.raises(DetectionError):
        detect_flange(_cover_holes(image, truth, ["bolt1", "bolt2", "bolt3"], rng), camera,
                      flange)


@pytest.mark.parametrize("kind", ["thin", "thick"])
def test_random_hidden_holes_never_misassigned(kind):
    # Random holes painted over on the cached scenes: either the right names (and the hidden
    # ones listed as missing) or a DetectionError, never a wrong assignment.
    camera, flange, items = scenes(kind)
    names = [h.name for h in flange.holes]
    rng = np.random.default_rng(31 if kind == "thin" else 32)
    solvable = solved = 0
    for image, _, truth in items:
        hide = list(rng.choice(names, size=int(rng.integers(1, 4)), replace=False))
        covered = _cover_holes(image, truth, hide, rng)
        expect = "pin" not in hide and sum(h != "pin" for h in hide) <= 2
        solvable += expect
        try:
            det = detect_flange(covered, camera, flange)
        except DetectionError:
            continue
        assert expect, f"hidden {hide} but detected {sorted(det.holes)}"
        check_detection(det, truth, flange, RIM_TOL[kind] + 1.0)
        assert set(det.missing) == set(hide)
        solved += 1
    assert solved >= 0.85 * solvable


def _flange(name, pin, bolts, outer=60.0, d_pin=5.0, d_bolt=6.0):
    holes = [Hole("pin", pin[0], pin[1], d_pin, "pin")]
    holes += [Hole(f"bolt{k + 1}", r * math.cos(math.radians(a)), r * math.sin(math.radians(a)),
                   d_bolt, "bolt") for k, (r, a) in enumerate(bolts)]
    return FlangeModel(name, outer, tuple(holes))


def test_generic_flange_layout_and_mirror():
    # an irregular, chiral layout: the pin inside the bolt circle, bolts unevenly spaced
    flange = _flange("odd", (13.0, 0.0), [(21, 50), (21, 115), (21, 190), (21, 262)])
    camera = crop_camera()
    rng = np.random.default_rng(21)
    for _ in range(3):
        pose = sample_flange2cam(rng, camera, flange)
        image = render_flange(camera, flange, pose, RenderOptions.realistic(), rng)
        truth = render_truth(camera, flange, pose)
        check_detection(detect_flange(image, camera, flange), truth, flange, 0.8)
        # the mirror image shows no possible pose of this flange (it would face away)
        with pytest.raises(DetectionError):
            detect_flange(np.ascontiguousarray(image[:, ::-1]), camera, flange)


def _close_up_views(camera, flange, seed: int, n: int):
    """``n`` (pose, image) pairs of ``flange`` 340–390 mm away, tilted 50–55°."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        pose = sample_flange2cam(rng, camera, flange, distance_mm=(340.0, 390.0),
                                 tilt_deg=(50.0, 55.0))
        yield pose, render_flange(camera, flange, pose, RenderOptions.realistic(), rng)


def test_large_flange_close_up_needs_perspective_not_an_affinity():
    # A Ø160 face with 6 bolts on a Ø125 pitch circle, 340–390 mm away and tilted 50–55°: the
    # face spans ~45 % of the image and perspective changes its scale by ±15 %, so the affine
    # hole assignment leaves the right assignment no better than a wrong one (the detector
    # refused 11 of these 12 views before the perspective check); the pose through the camera
    # model tells them apart, and every hole gets its own name
    flange = _flange("iso125", (62.5, 0.0), [(62.5, 30 + 60 * k) for k in range(6)],
                     outer=160.0, d_pin=10.0, d_bolt=11.0)
    camera = default_camera(1280, 960)
    for pose, image in _close_up_views(camera, flange, seed=125, n=12):
        det = detect_flange(image, camera, flange)
        # the coarse rim of a 500–700 px face is good to ~1.6 px here (measured), inside the
        # 3 px window of the sub-pixel stage that follows
        check_detection(det, render_truth(camera, flange, pose), flange, 2.0)
        est = estimate_flange_pose(image, camera, flange)
        assert angle_between_deg(est.flange2cam[:3, 2], pose[:3, 2]) < 0.1
        assert angle_between_deg(est.flange2cam[:3, 0], pose[:3, 0]) < 0.1   # the right pin


def test_symmetric_layout_is_refused_not_guessed():
    # six equal holes at 60°: the pin cannot be told from the bolts by geometry
    flange = _flange("hex", (20.0, 0.0), [(20, 60 * k) for k in range(1, 6)], d_pin=6.0)
    camera = crop_camera()
    rng = np.random.default_rng(22)
    pose = sample_flange2cam(rng, camera, flange)
    image = render_flange(camera, flange, pose, RenderOptions.realistic(), rng)
    with pytest.raises(DetectionError, match="ambiguous"):
        detect_flange(image, camera, flange)



def test_symmetric_layout_seen_close_up_is_refused_as_ambiguous():
    # the same refusal when the face fills half the image and the affinities' rims miss the
    # outline: perspective cannot tell equal holes apart either, and the message says why
    flange = _flange("hex160", (62.5, 0.0), [(62.5, 60 * k) for k in range(1, 6)],
                     outer=160.0, d_pin=11.0, d_bolt=11.0)
    camera = default_camera(1280, 960)
    for _, image in _close_up_views(camera, flange, seed=160, n=3):
        with pytest.raises(DetectionError, match="ambiguous"):
            detect_flange(image, camera, flange)


# --------------------------------------------------------------------------------------------
def test_ellipse_helpers_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        ell = (rng.uniform(0, 800), rng.uniform(0, 600), rng.uniform(50, 150), 0.0,
               rng.uniform(0, math.pi))
        ell = (ell[0], ell[1], ell[2], ell[2] * rng.uniform(0.3, 1.0), ell[4])
        back = ellipse_of_conic(conic_of_ellipse(ell))
        assert np.allclose(back[:4], ell[:4], atol=1e-6)
        if ell[3] < 0.99 * ell[2]:
            assert abs(((back[4] - ell[4]) + math.pi / 2) % math.pi - math.pi / 2) < 1e-6
        s = np.linspace(0, 2 * math.pi, 200, endpoint=False)
        c, si = math.cos(ell[4]), math.sin(ell[4])
        pts = np.column_stack([ell[0] + c * ell[2] * np.cos(s) - si * ell[3] * np.sin(s),
                               ell[1] + si * ell[2] * np.cos(s) + c * ell[3] * np.sin(s)])
        noisy = pts + rng.normal(0, 0.2, pts.shape)
        radial = (pts[:20] - ell[:2]) / np.linalg.norm(pts[:20] - ell[:2], axis=1)[:, None]
        noisy[:20] += 15.0 * radial  # a contiguous arc of outliers, 15 px outside
        fit, inl = fit_ellipse_robust(noisy)
        assert not inl[:20].any() and inl[20:].mean() > 0.95
        assert np.abs(_sampson_px(fit, pts)).max() < 0.25


def test_overlay_draws_on_a_copy(tmp_path):
    camera, flange, items = scenes("thick", 2, True)
    image, pose, _ = items[0]
    det = detect_flange(image, camera, flange)
    rejected = det.contour_points["outer"][:10] + 3.0
    out = draw_overlay(image, camera, flange, pose, detection=det,
                       edges=det.contour_points["outer"], rejected=rejected)
    assert out.shape == image.shape + (3,) and out.dtype == np.uint8
    assert out is not image and np.array_equal(image, items[0][0])
    diff = np.any(out != cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), axis=2)
    assert diff.sum() > 2000
    # the x axis (red) is drawn from the face centre towards the pin
    center = camera.project(pose[:3, 3][None])[0]
    pin = camera.project((pose @ [20.0, 0.0, 0.0, 1.0])[:3][None])[0]
    mid = np.round(0.5 * (center + pin)).astype(int)
    b, g, r = out[mid[1], mid[0]].astype(int)
    assert r > 180 and g < 120 and b < 120
    cv2.imwrite(str(tmp_path / "overlay.png"), out)


def test_to_bgr8_conversions():
    from flangecal.vision.overlay import to_bgr8
    grey16 = np.array([[0, 4095]], np.uint16)
    assert to_bgr8(grey16).tolist() == [[[0, 0, 0], [255, 255, 255]]]
    bgr = np.zeros((2, 2, 3), np.uint8)
    bgr[..., 2] = 200
    out = to_bgr8(bgr)
    assert out is not bgr and out[0, 0].tolist() == [0, 0, 200]
    assert to_bgr8(np.full((2, 2), 300.0)).max() == 255


def test_percentile_u8_equals_numpy():
    from flangecal.vision.detect import _percentile_u8

    rng = np.random.default_rng(12)
    for n in (50, 51, 1000, 77777):
        values = (rng.integers(0, 256, n) * (rng.random(n) < 0.4)).astype(np.uint8)
        for q in (0.0, 37.3, 50.0, 99.5, 100.0):
            assert _percentile_u8(values, q) == pytest.approx(np.percentile(values, q), abs=1e-9)


def test_percentiles_quantized_equal_numpy_bit_for_bit():
    """Histogram percentiles of quarter-integer data (2×2 means of 8-bit pixels) are
    np.percentile's values exactly; other data go to np.percentile itself."""
    from flangecal.vision.detect import _percentiles_quantized

    rng = np.random.default_rng(14)
    for n in (1, 2, 7, 1000, 76800):
        values = rng.integers(0, 1021, n) / 4.0
        qs = [0.0, 0.5, 37.3, 50.0, 99.8, 100.0, float(rng.uniform(0, 100))]
        assert _percentiles_quantized(values, qs) == list(np.percentile(values, qs))
    # a 2×2-mean image of 8-bit data, strided as the detector reads it
    img = rng.integers(0, 256, (96, 128)).astype(np.float64)
    half = 0.25 * (img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2] + img[1::2, 1::2])
    sub = half[::2, ::2]
    assert _percentiles_quantized(sub, [0.5, 99.8]) == list(np.percentile(sub, [0.5, 99.8]))
    # not on the grid (or negative): the same values through np.percentile
    for values in (rng.uniform(0, 255, 500), rng.integers(-8, 8, 300) / 4.0):
        assert _percentiles_quantized(values, [3.0, 97.0]) == list(np.percentile(values,
                                                                               [3.0, 97.0]))


def test_components_equal_32_bit_labels_and_survive_label_overflow():
    """16-bit component labels are OpenCV's 32-bit ones; a binary image with more components
    than 16 bits can count (a 2-px grid of dots: 76 800) still gets all of them."""
    from flangecal.vision.detect import _components

    rng = np.random.default_rng(15)
    for density in (0.3, 0.6):
        binary = ((cv2.GaussianBlur(rng.random((240, 320)), (0, 0), 1.0) > 0.6 - 0.1 * density)
                  * 255).astype(np.uint8)
        n_ref, labels_ref, stats_ref, _ = cv2.connectedComponentsWithStats(binary,
                                                                           connectivity=8)
        n_lab, labels, stats = _components(binary)
        assert n_lab == n_ref and n_lab > 20
        assert np.array_equal(labels, labels_ref) and np.array_equal(stats, stats_ref)
    dots = np.zeros((480, 640), np.uint8)
    dots[::2, ::2] = 255
    n_lab, labels, stats = _components(dots)
    assert n_lab == 240 * 320 + 1 and labels.max() == 240 * 320
    assert np.all(stats[1:, cv2.CC_STAT_AREA] == 1)


def test_half_resolution_is_opencvs_bilinear_halving():
    """The detector's banded halving is cv2.resize's half-size bilinear image of the whole
    image bit for bit: 8-bit grey, BGR and 16-bit data, odd sizes cropped the same way, bands
    of one row and more."""
    from flangecal.vision.detect import _half_resolution

    rng = np.random.default_rng(16)
    cases = [to_gray(rng.integers(0, 256, (961, 1283)).astype(np.uint8)),
             to_gray(rng.integers(0, 256, (120, 161, 3)).astype(np.uint8)),
             to_gray(rng.integers(0, 4096, (768, 1024)).astype(np.uint16)),
             rng.uniform(0, 255, (7, 2 ** 18 + 3))]  # more than 2¹⁶ pixels in one output row
    for gray in cases:
        h, w = gray.shape
        ref = cv2.resize(gray[:2 * (h // 2), :2 * (w // 2)], (w // 2, h // 2),
                         interpolation=cv2.INTER_LINEAR)
        assert np.array_equal(_half_resolution(gray), ref)


def test_noise_sigma_histogram_median_equals_numpy_median():
    from flangecal.vision.detect import _noise_sigma

    rng = np.random.default_rng(13)
    for shape in ((256, 256), (255, 256), (3, 3), (40, 37)):
        for img in (rng.integers(0, 256, shape).astype(np.float64), rng.uniform(0, 255, shape)):
            lap = (img[:-2, 1:-1] + img[2:, 1:-1] + img[1:-1, :-2] + img[1:-1, 2:]
                   - 4 * img[1:-1, 1:-1])
            expected = 1.4826 * np.median(np.abs(lap)) / np.sqrt(20.0)
            assert _noise_sigma(img) == pytest.approx(expected, rel=1e-12)


def test_noise_sigma_of_integer_data_outside_the_8_bit_path():
    """Integer images the int32 path does not take (negative, ≥ 2²⁰, |Δ| > 4096) and
    non-integer ones give the same value as the float64 second differences."""
    from flangecal.vision.detect import _noise_sigma

    rng = np.random.default_rng(17)
    for img in (rng.integers(-300, 256, (60, 70)).astype(np.float64),
                rng.integers(0, 1 << 22, (60, 70)).astype(np.float64),
                rng.integers(0, 40000, (60, 70)).astype(np.float64),
                rng.integers(0, 256, (60, 70)) + 0.5):
        lap = (img[:-2, 1:-1] + img[2:, 1:-1] + img[1:-1, :-2] + img[1:-1, 2:]
               - 4 * img[1:-1, 1:-1])
        expected = 1.4826 * np.median(np.abs(lap)) / np.sqrt(20.0)
        assert _noise_sigma(img) == pytest.approx(expected, rel=1e-12)


def test_partial_sort_median_equals_numpy_median():
    from flangecal.vision.detect import _median

    rng = np.random.default_rng(18)
    for n in (1, 2, 3, 10, 11, 1000, 1001):
        values = rng.normal(size=n)
        assert _median(values) == np.median(values)  # the same value, not only close
        values[rng.integers(0, n)] = np.nan
        assert math.isnan(_median(values))
    assert math.isnan(_median(np.zeros(0)))


def test_histogram_percentile_of_a_masked_image_equals_numpy():
    """The black-hat level of a region from OpenCV's masked histogram is np.percentile of the
    masked values."""
    from flangecal.vision.detect import _percentile_of_histogram

    rng = np.random.default_rng(19)
    img = (rng.random((211, 173)) ** 3 * 90).astype(np.uint8)
    mask = np.zeros_like(img)
    cv2.ellipse(mask, (86, 105), (70, 90), 20.0, 0, 360, 255, -1)
    counts = cv2.calcHist([img], [0], mask, [256], [0, 256]).reshape(-1)
    assert counts.sum() == np.count_nonzero(mask)
    for q in (0.0, 50.0, 99.5, 100.0):
        assert _percentile_of_histogram(counts, q) == pytest.approx(
            np.percentile(img[mask > 0], q), abs=1e-9)


def test_8_bit_source_path_gives_the_same_detection_and_half_image():
    """The coarse stages on the 8-bit source's bytes (2×2 sums, level table) find what they
    find on its float64 copy: every field of the detection the same, bit for bit; the sums
    are the float64 halving exactly, also for odd sizes and non-contiguous input."""
    from flangecal.vision.detect import (_detect_gray, _half_resolution,
                                         _half_resolution_sums_u8, _noise_sigma)

    rng = np.random.default_rng(20)
    for shape in ((961, 1283), (7, 9), (2, 2), (480, 640)):
        img = rng.integers(0, 256, shape).astype(np.uint8)
        assert np.array_equal(_half_resolution_sums_u8(img) * 0.25,
                              _half_resolution(img.astype(np.float64)))
        if min(shape) >= 3:  # (smaller ones have no second differences)
            assert _noise_sigma(img) == _noise_sigma(img.astype(np.float64))
    view = rng.integers(0, 256, (300, 500)).astype(np.uint8)[:, 50:451]
    assert np.array_equal(_half_resolution_sums_u8(view) * 0.25,
                          _half_resolution(view.astype(np.float64)))
    camera = crop_camera()
    for seed, options in ((1, RenderOptions.thick()), (2, RenderOptions.realistic()),
                          (3, RenderOptions.randomized(np.random.default_rng(3)))):
        rng = np.random.default_rng(seed)
        flange = paper_flange(thickness=float(options.thickness))
        image = render_flange(camera, flange, sample_flange2cam(rng, camera, flange), options,
                              rng)
        assert image.dtype == np.uint8 and image.ndim == 2
        gray = to_gray(image)
        with_source = _detect_gray(gray, flange, 3.0, source=image)
        without = _detect_gray(gray, flange, 3.0)
        assert with_source.outer == without.outer and with_source.holes == without.holes
        assert with_source.missing == without.missing
        assert with_source.rim_support == without.rim_support
        assert np.array_equal(with_source.model2image, without.model2image)
        for name, pts in without.contour_points.items():
            assert np.array_equal(with_source.contour_points[name], pts)


def test_perspective_growth_adds_only_a_blob_where_and_as_large_as_the_hole():
    # the pose of six found holes predicts the seventh; a dark blob 3.5 mm from it (the hole
    # itself covered) is not that hole, one on the spot with the hole's size is
    from flangecal.vision.detect import _Blob, _Match, _extend_by_pose
    flange = _flange("iso125", (62.5, 0.0), [(62.5, 30 + 60 * k) for k in range(6)],
                     outer=160.0, d_pin=10.0, d_bolt=11.0)
    camera = default_camera(1280, 960)
    a = math.radians(40.0)
    R = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]]) \
        @ np.diag([1.0, -1.0, -1.0])
    t = np.array([0.0, 0.0, 370.0])

    def blob_at(x, y, hole):
        c = camera.project((R @ np.array([x, y, 0.0]) + t)[None])[0]
        # the hole's image: semi-axes from the projection of its rim
        ring = [camera.project((R @ np.array([x + hole.radius * math.cos(u),
                                              y + hole.radius * math.sin(u), 0.0]) + t)[None])[0]
                for u in np.linspace(0, 2 * math.pi, 36, endpoint=False)]
        (cx, cy), (w, h), ang = cv2.fitEllipse(np.array(ring, np.float32))
        big, small = max(w, h) / 2, min(w, h) / 2
        return _Blob(c, (c[0], c[1], big, small, 0.0), np.zeros((0, 2)), math.pi * big * small)

    holes = flange.holes
    spacing = min(math.hypot(p.x - q.x, p.y - q.y) for i, p in enumerate(holes)
                  for q in holes[i + 1:])
    covered = [h.name for h in holes].index("bolt4")
    assign = tuple(-1 if k == covered else k for k in range(len(holes)))
    for offset_mm, grown in ((3.5, False), (0.0, True)):
        blobs = [blob_at(h.x + (offset_mm if k == covered else 0.0), h.y, h)
                 for k, h in enumerate(holes)]
        match, error_mm, _ = _extend_by_pose(_Match(assign, 6, 0.0, np.zeros((2, 3))), blobs,
                                             flange, camera, spacing)
        assert (match.assignment[covered] == covered) is grown
        assert error_mm < 0.01


# --------------------------------------------------------------------------------------------
# images of the independent ray-cast renderer, whose lit inner walls the first pass misses
def _raycast_scene(seed: int, thickness: float):
    """The first view of ``default_rng(seed)`` as ``rcbench`` draws it: a random pose, random
    light and materials (``RaycastOptions.randomized``), 1024×768."""
    from flangecal.sim.raycast import RaycastOptions, raycast_flange
    camera = default_camera(1024, 768)
    flange = paper_flange(thickness)
    rng = np.random.default_rng(seed)
    pose = sample_flange2cam(rng, camera, flange)
    options = RaycastOptions.randomized(rng, pose, thickness > 0)
    return camera, flange, pose, raycast_flange(camera, flange, pose, options, rng)


def _raycast_bright_holes():
    """A ring light at the lens, 31° tilt: every hole's inner wall is lit more brightly than the
    face (hole albedo 0.62 against 0.56), so no hole is darker than the face."""
    from flangecal.sim.raycast import RaycastOptions, raycast_flange
    camera = default_camera(1024, 768)
    flange = paper_flange(8.0)
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.array([-1.33984, 2.245134, -0.182384]))[0]
    pose[:3, 3] = [87.7354, 2.1284, 303.1639]
    options = RaycastOptions(
        hole_depth=9.187, wrist=True, light_cam=(-5.99, -26.55, 0.0), light_power=1.5846,
        ambient=0.0941, face_albedo=0.5641, wall_albedo=0.2784, hole_albedo=0.6189,
        wrist_albedo=0.1739, specular=0.1819, shininess=37.4547, background_level=0.2937,
        background_gradient=0.1761,
        sensor=RenderOptions(blur_sigma_px=1.1566, gamma=0.5408, shot_noise=5955.7,
                             read_noise=2.4208))
    return camera, flange, pose, raycast_flange(camera, flange, pose, options,
                                                np.random.default_rng(3))


@pytest.mark.parametrize("scene", ["lamp, lit crescents", "ring light, hole ends",
                                   "ring light, bright holes"])
def test_raycast_lit_holes_detected(scene):
    # Views the first pass refused before the fallback blob families (measured: "not
    # surrounded by its rim", "no flange found"): a lamp beside the camera lighting part of
    # every hole's far wall, so its dark part is smaller than the hole and off its centre
    # (family "dark"); a ring light leaving only both ends of each hole dark (family "pairs");
    # a ring light lighting the walls more brightly than the face (family "bright").
    if scene == "ring light, bright holes":
        camera, flange, pose, image = _raycast_bright_holes()
        n_holes = 4   # one bright blob fails the shape test here (measured)
    else:
        seed, thickness, n_holes = {"lamp, lit crescents": (21, 8.0, 5),
                                    "ring light, hole ends": (44, 0.0, 5)}[scene]
        camera, flange, pose, image = _raycast_scene(seed, thickness)
    truth = render_truth(camera, flange, pose)
    det = detect_flange(image, camera, flange)
    assert flange.pin.name in det.holes and len(det.holes) >= n_holes
    assert set(det.holes) | set(det.missing) == {h.name for h in flange.holes}
    # Only part of a lit hole is darker (or brighter) than the face, and that part's centre
    # lies off the hole's (measured here: ≤ 0.16 × the hole's true short semi-axis with a lamp,
    # ≤ 0.05 × at the ends of a ring-lit hole, ≤ 0.3 × for bright walls, ≤ 2.5 px): each hole
    # within 0.35 × its true short semi-axis + 0.5 px of its true centre (the sim.render
    # scenes' bound, there on the blob's own axis), nearer to it than to any other hole; the
    # hole homography's rim moves with them (≤ 2.6 px here): within the 3 px window of the
    # sub-pixel stage that follows.
    centers = truth["centers_px"]
    for name, ell in det.holes.items():
        true_b = min(fit_ellipse_robust(truth[name])[0][2:4])
        err = math.hypot(ell[0] - centers[name][0], ell[1] - centers[name][1])
        assert err < 0.35 * true_b + 0.5, (name, err, true_b)
        assert err < min(math.hypot(ell[0] - c[0], ell[1] - c[1])
                         for k, c in centers.items() if k not in (name, "outer"))
    assert np.abs(_sampson_px(det.outer, truth["outer"])).max() < 3.0
    est = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(est.flange2cam[:3, 0], pose[:3, 0]) < 1.0   # the right pin


def _rim_first(image, camera, flange):
    """:func:`~flangecal.vision.rim_first.detect_by_rim` alone on the coarse stage's regions."""
    from flangecal.vision import detect as detect_module
    from flangecal.vision.detect import _candidates, to_gray
    from flangecal.vision.rim_first import detect_by_rim
    gray = to_gray(image)
    regions = list(_candidates(gray, flange, image if image.ndim == 2 else None))
    spacing = min(math.hypot(a.x - b.x, a.y - b.y)
                  for a in flange.holes for b in flange.holes if a is not b)
    return detect_by_rim(gray, flange, camera, regions, detect_module.BORDER_MARGIN_PX, spacing)


@pytest.mark.parametrize("kind", ["thin", "thick"])
def test_rim_first_alone_names_the_holes_or_refuses(kind):
    # The last-resort detector run on every cached scene (where the blob detector has no
    # trouble): the right names wherever it answers — each hole nearer its own true centre
    # than any other, within its short semi-axis (the pattern is placed at one circle-pose
    # branch of the rim, which near a frontal view puts the holes a few px off, and a thick
    # flange's wall can tilt that rim a few degrees: measured ≤ 0.67 × the semi-axis) — and it
    # answers on most views (measured: 30 of 30 thin, 28 of 30 thick).
    camera, flange, items = scenes(kind)
    found = 0
    for image, _, truth in items:
        try:
            det = _rim_first(image, camera, flange)
        except DetectionError:
            continue
        found += 1
        assert det.rim_first_starts is not None and len(det.rim_first_starts) == 2
        centers = truth["centers_px"]
        for name, ell in det.holes.items():
            err = math.hypot(ell[0] - centers[name][0], ell[1] - centers[name][1])
            assert err < ell[3], (name, err)
            assert err < min(math.hypot(ell[0] - c[0], ell[1] - c[1])
                             for k, c in centers.items() if k not in (name, "outer"))
        assert det.missing == ()
    assert found >= 0.9 * len(items)


def test_rim_first_refuses_a_covered_hole_and_a_foreign_pattern():
    # Every hole of the model must show at the accepted spin: one hole painted over (any of
    # them) leaves the search without an answer, as does a face with another hole layout and
    # the mirror image of a chiral one (no pose of the flange shows it).
    camera, flange, items = scenes("thin")
    rng = np.random.default_rng(41)
    names = [h.name for h in flange.holes]
    for image, _, truth in items[:12]:
        covered = _cover_holes(image, truth, [str(rng.choice(names))], rng)
        with pytest.raises(DetectionError):
            _rim_first(covered, camera, flange)
    odd = _flange("odd", (13.0, 0.0), [(21, 50), (21, 115), (21, 190), (21, 262)])
    rng = np.random.default_rng(42)
    for _ in range(4):
        pose = sample_flange2cam(rng, camera, odd)
        image = render_flange(camera, odd, pose, RenderOptions.realistic(), rng)
        with pytest.raises(DetectionError):
            _rim_first(np.ascontiguousarray(image[:, ::-1]), camera, odd)
        with pytest.raises(DetectionError):
            _rim_first(image, camera, paper_flange())
        check_detection(_rim_first(image, camera, odd), render_truth(camera, odd, pose), odd,
                        1.0)


def test_rim_first_never_takes_a_90_degree_alias():
    # A dark disc of the pin's size painted where the pin would be after a 90° spin: that
    # spin then matches every hole of the model but the (uncovered) pin. With a bore at the
    # centre added to the model (whose angular radius, seen from the centre, is 90°) the
    # alias check must still look at the other spins: the right names or a refusal, never
    # the 90° alias (it accepted it in 3 of 6 views before the centre bore was left out).
    from flangecal.geometry.transforms import transform_points
    camera = crop_camera()
    base = paper_flange()
    models = [base, FlangeModel("bored", 50.0, base.holes + (Hole("bore", 0.0, 0.0, 6.0,
                                                                   "bolt"),))]
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    decoy = np.column_stack([3 * np.cos(t), 20 + 3 * np.sin(t), 0 * t])
    for trial in range(6):
        for flange in models:
            rng = np.random.default_rng(100 + trial)
            pose = sample_flange2cam(rng, camera, flange)
            image = render_flange(camera, flange, pose, RenderOptions.realistic(),
                                  rng).astype(np.float64)
            mask = np.zeros(image.shape[:2], np.uint8)
            uv = camera.project(transform_points(pose, decoy))
            cv2.fillPoly(mask, [np.round(uv * 16).astype(np.int32)], 255, cv2.LINE_AA, 4)
            image[mask > 0] *= 0.35
            try:
                det = _rim_first(np.clip(image, 0, 255).astype(np.uint8), camera, flange)
            except DetectionError:
                continue
            x_axis = det.rim_first_starts[0][:3, 0]
            assert angle_between_deg(x_axis, pose[:3, 0]) < 20.0, (flange.name, trial)


# An 8 mm flange 510 mm away, tilted 13°, in front of a lit wrist of nearly the face's grey
# on its side away from the lamp: face and wrist form one bright region, whose outline is the
# wrist's, not the rim.
_MERGED_WRIST_POSE = np.array([
    [0.768565212877, -0.634663641785, 0.0806819394375, 2.40284166861],
    [-0.606082611723, -0.762664865532, -0.225845457462, 9.39369088010],
    [0.204869180998, 0.124677042950, -0.970816282310, 509.812816202], [0.0, 0.0, 0.0, 1.0]])


def _merged_wrist_view(noise_seed: int):
    from flangecal.sim.raycast import RaycastOptions, raycast_flange
    options = RaycastOptions(
        hole_depth=13.19, wrist=True, light_cam=(62.76, 209.51, 14.40), light_power=1.600,
        ambient=0.1811, face_albedo=0.5394, wall_albedo=0.3067, hole_albedo=0.4447,
        wrist_albedo=0.1967, specular=0.0104, shininess=25.63, background_level=0.0688,
        background_gradient=0.2099,
        sensor=RenderOptions(blur_sigma_px=1.195, gamma=0.4252, shot_noise=5056.0,
                             read_noise=2.85))
    camera, flange = default_camera(1280, 960), paper_flange(thickness=8.0)
    return camera, flange, raycast_flange(camera, flange, _MERGED_WRIST_POSE, options,
                                          np.random.default_rng(noise_seed))


@pytest.mark.parametrize("noise_seed", [0, 1])
def test_a_rim_the_region_outline_misses_is_confirmed_by_its_edge(noise_seed, monkeypatch):
    """All five holes match, but none of the region's outline lies on the rim they predict
    (0 %): the rim's own edge, found all round within 1.5 px of the holes' homography and
    tens of times the noise (RIM_EDGE_CONFIRM_SHARE, RIM_EDGE_CONFIRM_SIGMAS), confirms the
    detection, and the pose is as good as its stated σ says.  Without it the image was
    refused ("not surrounded by its rim")."""
    from flangecal.vision import detect as detect_module
    camera, flange, image = _merged_wrist_view(noise_seed)
    pose = estimate_flange_pose(image, camera, flange)
    normal = angle_between_deg(pose.flange2cam[:3, 2], _MERGED_WRIST_POSE[:3, 2])
    assert normal < 3 * pose.std["normal_deg"] and normal < 0.2
    assert angle_between_deg(pose.flange2cam[:3, 0], _MERGED_WRIST_POSE[:3, 0]) < 0.2
    assert np.linalg.norm(pose.flange2cam[:3, 3] - _MERGED_WRIST_POSE[:3, 3]) < 0.3
    monkeypatch.setattr(detect_module, "RIM_EDGE_CONFIRM_SHARE", 1.01)
    with pytest.raises(DetectionError, match="not surrounded by its rim"):
        detect_flange(image, camera, flange)


def test_the_hole_pattern_without_a_rim_is_still_refused():
    """The flange's five holes, exactly as a pose projects them, as dark dots on a bright
    square: the region's outline is the square's, and the edges found within 1.5 px of the
    predicted rim are noise (a fraction of RIM_EDGE_CONFIRM_SIGMAS): refused."""
    camera, flange = default_camera(1280, 960), paper_flange(thickness=8.0)
    truth = render_truth(camera, flange, _MERGED_WRIST_POSE)
    image = np.full((960, 1280), 50.0)
    cx, cy = np.round(truth["outer"].mean(axis=0)).astype(int)
    cv2.rectangle(image, (cx - 200, cy - 200), (cx + 200, cy + 200), 200.0, -1)
    for hole in flange.holes:
        cv2.fillPoly(image, [np.round(truth[hole.name] * 16).astype(np.int32)], 25.0,
                     cv2.LINE_AA, shift=4)
    image = cv2.GaussianBlur(image, (0, 0), 1.0) + np.random.default_rng(0).normal(0, 2,
                                                                                  image.shape)
    with pytest.raises(DetectionError, match="not surrounded by its rim"):
        detect_flange(np.clip(image, 0, 255).astype(np.uint8), camera, flange)
