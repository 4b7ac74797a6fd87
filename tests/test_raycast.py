"""The ray-traced renderer against the polygon renderer and OpenCV, and the pose pipeline on
its images (lit hole walls, shading): cases the polygon renderer never produced."""

import dataclasses

import cv2
import numpy as np
import pytest

from flangecal.errors import DetectionError, InputError
from flangecal.flange import paper_flange
from flangecal.geometry.transforms import angle_between_deg, translation_cov_from_pose_cov
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.sim.raycast import RaycastOptions, _rays_cam, raycast_flange, raycast_linear
from flangecal.sim.render import RenderOptions, render_linear
from flangecal.vision import flange_pose, paper_method
from flangecal.vision.detect import detect_flange
from flangecal.vision.flange_pose import estimate_flange_pose
from flangecal.vision.refine import refine_flange_pose


def test_rays_are_opencvs_own_inverse_of_projectpoints():
    camera = default_camera(1024, 768)
    px = np.random.default_rng(0).uniform([0, 0], [1024, 768], (5000, 2))
    back, _ = cv2.projectPoints(_rays_cam(camera, px), np.zeros(3), np.zeros(3),
                                np.asarray(camera.K, float), np.asarray(camera.dist, float))
    assert np.max(np.abs(back.reshape(-1, 2) - px)) < 1e-9


def test_uniform_shading_matches_the_polygon_renderer():
    """With every surface at its albedo (ambient light only) the two renderers see the same
    geometry: they differ only by the ray sampling of the coverage (4×4 rays per pixel)."""
    camera = default_camera(1024, 768)
    flange = paper_flange(thickness=0.0)
    rng = np.random.default_rng(3)
    for _ in range(3):
        flange2cam = sample_flange2cam(rng, camera, flange)
        ray = raycast_linear(camera, flange, flange2cam, RaycastOptions(
            thickness=0.0, wrist=False, ambient=1.0, specular=0.0, face_albedo=0.7,
            hole_albedo=0.06, background_level=0.2, background_gradient=0.0))
        poly = render_linear(camera, flange, flange2cam, RenderOptions(
            face_level=0.7, hole_level=0.06, hole_wall_level=0.06, background_level=0.2,
            thickness=0.0), rng)
        diff = ray - poly
        # the face's flux (coverage × level) agrees to the ray sampling's error
        assert abs(diff.sum()) < 2e-3 * (poly - 0.2).sum()
        # per pixel: only edge pixels differ, each by at most one row of the 4×4 rays' share
        # of the contrast (an edge through the pixel moves the count by up to one row)
        assert np.max(np.abs(diff)) <= (0.7 - 0.06) / 4 + 1e-9
        assert np.count_nonzero(np.abs(diff) > 1e-9) < 0.01 * diff.size


def test_bad_options_are_refused():
    with pytest.raises(InputError, match="supersample"):
        RaycastOptions(supersample=0)
    with pytest.raises(InputError, match="ambient"):
        RaycastOptions(ambient=1.5)
    with pytest.raises(InputError, match="reference_mm"):
        RaycastOptions(reference_mm=-1.0)


# A 15°-tilted thick view (348 mm, lamp beside the camera, 7.4 mm deep lit holes) where the
# paper's all-holes test overrules its pin test and picks the circle-pose branch 31° off, and
# that branch's holes then all sit ≈ 2 px off alike.
BRANCH_TRAP_POSE = np.array([
    [-0.9884518065146994, 0.11910273708100932, 0.09368865575745745, 18.789220518908287],
    [0.12947200479747595, 0.9850382558658256, 0.11373932677194266, 39.00303005194122],
    [-0.07874024492944995, 0.12455590110719106, -0.9890833136434088, 347.9413802047537],
    [0.0, 0.0, 0.0, 1.0]])
BRANCH_TRAP_OPTIONS = RaycastOptions(
    hole_depth=7.4, wrist=True, light_cam=(215.5, -194.6, 59.6), light_power=1.72,
    ambient=0.083, face_albedo=0.528, wall_albedo=0.363, hole_albedo=0.346,
    wrist_albedo=0.183, specular=0.0073, shininess=20.8, background_level=0.274,
    background_gradient=0.082,
    sensor=RenderOptions(blur_sigma_px=0.907, gamma=0.487))


def _refuse(*args, **kwargs):
    """A detector stand-in that finds nothing (monkeypatched in to show what a path adds)."""
    raise DetectionError("off")


def _view(flange2cam, options, size, thickness, noise_seed=0):
    """(camera, flange, image) of one ray-traced view, its noise from ``noise_seed``."""
    camera = default_camera(*size)
    flange = paper_flange(thickness=thickness)
    image = raycast_flange(camera, flange, flange2cam, options,
                           np.random.default_rng(noise_seed))
    return camera, flange, image


@pytest.fixture(scope="module")
def branch_trap():
    return _view(BRANCH_TRAP_POSE, BRANCH_TRAP_OPTIONS, (1024, 768), 8.0)


def test_the_trap_is_what_it_claims(branch_trap):
    """The paper stage itself chooses the wrong branch here, by all holes against the pin."""
    camera, flange, image = branch_trap
    paper = estimate_flange_pose(image, camera, flange, method="paper")
    assert paper.paper.selection == "all_holes"
    pin_err = np.abs(paper.paper.pin_distance_mm - flange.pin_distance)
    assert pin_err[1] + paper_method.DEFAULT_AMBIGUITY_MM < pin_err[0]
    assert angle_between_deg(paper.flange2cam[:3, 2], BRANCH_TRAP_POSE[:3, 2]) > 20.0


def test_a_weak_holes_test_has_both_branches_fitted(branch_trap, monkeypatch):
    """The branches are 31° apart and the holes' RMS only 1.4× apart: both are fitted and the
    right one kept; taking the paper's choice (the rule off) keeps the wrong one."""
    camera, flange, image = branch_trap
    pose = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(pose.flange2cam[:3, 2], BRANCH_TRAP_POSE[:3, 2]) < 0.1
    assert np.linalg.norm(pose.flange2cam[:3, 3] - BRANCH_TRAP_POSE[:3, 3]) < 0.5
    monkeypatch.setattr(flange_pose, "WEAK_HOLES_RATIO", 1.0)
    before = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(before.flange2cam[:3, 2], BRANCH_TRAP_POSE[:3, 2]) > 20.0


def test_a_weak_holes_test_agreeing_with_the_pin_has_both_branches_fitted(monkeypatch):
    """A 14.6°-tilted thin view (480 mm, a lamp beside the camera, lit 8 mm deep holes) where
    both of the paper's tests agree on the branch 29° off, the holes' only weakly (RMS 0.33
    against 0.37 mm): fitting both branches and judging them on the same points settles it."""
    flange2cam = np.array([
        [-0.74445814889, -0.66754582165, 0.01283123373, -61.31541768251],
        [-0.61234440204, 0.6749846808, -0.41161877262, 94.86891237244],
        [0.26611350557, -0.31429008366, -0.91126579299, 480.39068553707],
        [0.0, 0.0, 0.0, 1.0]])
    options = RaycastOptions(
        thickness=0.0, hole_depth=8.1, wrist=False, light_cam=(-237.3, 269.7, 109.1),
        light_power=1.304, ambient=0.166, face_albedo=0.661, wall_albedo=0.213,
        hole_albedo=0.682, specular=0.037, shininess=19.9, background_level=0.090,
        background_gradient=0.232,
        sensor=RenderOptions(blur_sigma_px=1.151, gamma=0.4174, shot_noise=3180.0,
                             read_noise=2.04))
    camera, flange, image = _view(flange2cam, options, (1280, 960), 0.0)
    pose = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(pose.flange2cam[:3, 2], flange2cam[:3, 2]) < 0.3
    monkeypatch.setattr(flange_pose, "WEAK_HOLES_RATIO", 1.0)
    before = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(before.flange2cam[:3, 2], flange2cam[:3, 2]) > 20.0


_NEAR_TIE_POSE = np.array([
    [-0.92047352089, -0.37581882643, 0.10718538631, -82.80454743],
    [-0.38828327534, 0.91057131606, -0.14176027813, 57.962922705],
    [-0.04432375692, -0.17210487520, -0.98408095018, 360.63840620], [0.0, 0.0, 0.0, 1.0]])
_NEAR_TIE = RaycastOptions(
    thickness=0.0, hole_depth=12.74, wrist=False, light_cam=(24.69, 5.09, 0.0),
    light_power=1.037, ambient=0.0929, face_albedo=0.806, wall_albedo=0.252,
    hole_albedo=0.514, specular=0.141, shininess=9.34, background_level=0.177,
    background_gradient=0.240,
    sensor=RenderOptions(blur_sigma_px=0.809, gamma=0.4574, shot_noise=6800.0,
                         read_noise=3.0))


def test_branches_the_image_cannot_tell_apart_are_refused_not_guessed(monkeypatch):
    """A 6.7°-tilted thin view under a light at the lens (the holes' walls lit to 0.74 of the
    face): with one edge offset for all edges both circle-pose branches, 13° apart, explain
    the edges within 2 % and the image is refused; the guess was the wrong one with a stated
    σ of 0.05°."""
    camera, flange, image = _view(_NEAR_TIE_POSE, _NEAR_TIE, (1024, 768), 0.0)
    monkeypatch.setattr(flange_pose, "LIT_TIPS_RATIO", np.inf)
    with pytest.raises(DetectionError, match="equally well"):
        estimate_flange_pose(image, camera, flange)
    # what the refusal prevents
    monkeypatch.setattr(flange_pose, "BRANCH_AMBIGUOUS_RATIO", 1.0)
    guess = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(guess.flange2cam[:3, 2], _NEAR_TIE_POSE[:3, 2]) > 10.0
    assert guess.std["normal_deg"] < 0.2


@pytest.mark.parametrize("noise_seed", [0, 1])
def test_the_tips_own_offset_tells_near_tied_branches_apart(noise_seed):
    """The same view with the holes' tips fitted with an offset of their own (step 11), each
    branch scored on both branches' points under its own model: the right branch fits the
    lit walls' edges better and is chosen in all of five noise draws (normal 0.02–0.13° off,
    stated σ 0.06–0.075°), never the one 13° off."""
    camera, flange, image = _view(_NEAR_TIE_POSE, _NEAR_TIE, (1024, 768), 0.0, noise_seed)
    pose = estimate_flange_pose(image, camera, flange)
    assert pose.tip_edge_offset_px is not None and pose.tip_edge_offset_px < -0.3
    assert angle_between_deg(pose.flange2cam[:3, 2], _NEAR_TIE_POSE[:3, 2]) < 0.2


def test_lit_crescents_that_pull_every_hole_alike_do_not_fail_a_right_pose(monkeypatch):
    """A 28°-tilted thin view (382 mm, a lamp above the camera, 6.9 mm deep holes whose far
    walls are lit): each crescent's inner edge is stronger than the mouth's, so every hole's
    contour agrees best with the image 3–5 px the same way.  The per-hole check used to stop at
    its 3 px reach and refuse the right pose; looking farther finds the common shift."""
    flange2cam = np.array([
        [0.21123277901, -0.97731530173, -0.01534646774, 51.39729904069],
        [-0.86314185630, -0.17914231895, -0.47211668628, 23.94528887581],
        [0.45865765989, 0.11297269832, -0.88140247360, 382.35056310684], [0.0, 0.0, 0.0, 1.0]])
    options = RaycastOptions(
        thickness=0.0, hole_depth=6.885, wrist=False, light_cam=(33.38, 166.48, 123.86),
        light_power=2.106, ambient=0.190, face_albedo=0.528, wall_albedo=0.410,
        hole_albedo=0.686, specular=0.0444, shininess=21.3, background_level=0.122,
        background_gradient=0.141,
        sensor=RenderOptions(blur_sigma_px=0.834, gamma=0.5183, shot_noise=5921.0,
                             read_noise=2.08))
    camera, flange, image = _view(flange2cam, options, (1024, 768), 0.0)
    pose = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(pose.flange2cam[:3, 2], flange2cam[:3, 2]) < 0.05
    assert np.linalg.norm(pose.flange2cam[:3, 3] - flange2cam[:3, 3]) < 0.1
    names = ["outer"] + [h.name for h in flange.holes]
    _, shifts = flange_pose._hole_shifts(image.astype(np.float64), camera, flange,
                                         pose.flange2cam, names, pose.edge_offset_px,
                                         flange_pose.HOLE_SHIFT_WIDE_REACH_PX)
    assert np.all(np.linalg.norm(shifts, axis=1) > flange_pose.HOLE_SHIFT_REACH_PX)
    # what the wider look prevents
    monkeypatch.setattr(flange_pose, "HOLE_SHIFT_WIDE_REACH_PX", flange_pose.HOLE_SHIFT_REACH_PX)
    with pytest.raises(DetectionError, match="does not explain the bolt holes"):
        estimate_flange_pose(image, camera, flange)


def test_lit_bores_get_an_edge_offset_of_their_own(monkeypatch):
    """A 35°-tilted thin view under a light at the lens: the bores lit to 0.95 of the face's
    grey level, their weak mouths pushed outwards by the thin dark line along them.  With the
    common edge offset the flange came out 0.8–1.0 mm too near (11–14 stated σ) and 0.06° off
    in tilt; fitting the holes' own offset takes that to −0.24…+0.04 mm and 0.02°."""
    flange2cam = np.array([
        [-0.30381008616, 0.87055640005, -0.38708007683, -80.05806672251],
        [0.89793428148, 0.12583634303, -0.42175732467, -3.09189264594],
        [-0.31845479693, -0.47570659981, -0.81993278579, 333.75825444686], [0.0, 0.0, 0.0, 1.0]])
    options = RaycastOptions(
        thickness=0.0, hole_depth=8.185, wrist=False, light_cam=(-4.0018, -9.4568, 0.0),
        light_power=1.5234, ambient=0.1584, face_albedo=0.6316, wall_albedo=0.4579,
        hole_albedo=0.6061, specular=0.2447, shininess=20.36, background_level=0.1927,
        background_gradient=0.3491,
        sensor=RenderOptions(blur_sigma_px=1.4839, gamma=0.4582, shot_noise=1839.0,
                             read_noise=2.61))
    camera, flange, image = _view(flange2cam, options, (1280, 960), 0.0)
    names = ["outer"] + [h.name for h in flange.holes]
    ratio = flange_pose._hole_interior_ratio(image.astype(np.float64), camera, flange, names,
                                             flange2cam)
    assert ratio >= flange_pose.LIT_HOLES_RATIO
    ray = flange2cam[:3, 3] / np.linalg.norm(flange2cam[:3, 3])
    pose = estimate_flange_pose(image, camera, flange)
    assert abs((pose.flange2cam[:3, 3] - flange2cam[:3, 3]) @ ray) < 4 * pose.std["center_mm"]
    assert angle_between_deg(pose.flange2cam[:3, 2], flange2cam[:3, 2]) < 0.04
    assert pose.hole_edge_offset_px < -0.1  # the holes look larger than the rim's offset says
    assert pose.hole_interior_ratio == pytest.approx(ratio, abs=0.05)
    assert len(flange_pose.pose_notes(pose)) == (ratio >= flange_pose.LIT_BORES_NOTE_RATIO)
    # one offset for all edges (neither the holes' own nor their tips', step 11)
    monkeypatch.setattr(flange_pose, "LIT_HOLES_RATIO", np.inf)
    monkeypatch.setattr(flange_pose, "LIT_TIPS_RATIO", np.inf)
    common = estimate_flange_pose(image, camera, flange)
    assert (common.flange2cam[:3, 3] - flange2cam[:3, 3]) @ ray < -0.6
    assert common.hole_edge_offset_px is None and common.tip_edge_offset_px is None


# A thin plate 464 mm away, tilted 46°, under a light at the lens: bores 8.5 mm deep lit to the
# face's level (ratio 1.04).  Fitted freely (before the held offset), the common edge offset
# came out at −0.61 and −0.65 px for the two noise draws below (the rim's blur says +0.12),
# the range 5.4 and 5.8 mm short and the normal 0.34 and 0.33° off, at a stated 0.02–0.03°.
_LIT_BORES_POSE = np.array([
    [0.409989687414, -0.841928007809, -0.35080719189, 100.283637313],
    [-0.564800401049, -0.536355566649, 0.627154855757, 100.330329967],
    [-0.716176628486, -0.0589909806012, -0.695421527578, 464.134591556], [0.0, 0.0, 0.0, 1.0]])
_LIT_BORES = RaycastOptions(
    thickness=0.0, hole_depth=8.5488, wrist=False, light_cam=(21.9334, -1.7492, 0.0),
    light_power=1.22064, ambient=0.12656, face_albedo=0.72258, wall_albedo=0.23494,
    hole_albedo=0.63534, specular=0.10831, shininess=15.0736, background_level=0.21130,
    background_gradient=0.37704,
    sensor=RenderOptions(blur_sigma_px=0.80961, gamma=0.50382, shot_noise=5056.5,
                         read_noise=2.4234))


def _range_error_and_sigma(pose, truth):
    """The pose's error along the line of sight to the flange (mm) and its stated 1σ there."""
    ray = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
    sigma = float(np.sqrt(ray @ translation_cov_from_pose_cov(pose.flange2cam, pose.cov6) @ ray))
    return float((pose.flange2cam[:3, 3] - truth[:3, 3]) @ ray), sigma


@pytest.mark.parametrize("noise_seed", [0, 1])
def test_lit_bores_distance_rests_on_the_rims_blur(noise_seed):
    """With the bores lit to the face's level the common edge offset is held at the rim's
    blur (the camera's noise shows its gamma curve): the range within 3 stated σ and 1 mm
    (measured +0.24 and +0.15 mm at σ 0.50), the normal within 0.06° (0.044, 0.017°).  The
    same view from a linear camera (γ 1) is recognised as such and held at 0 (+0.13 and
    +0.05 mm, 0.052 and 0.015°; fitted freely it came out 4.5 and 5.8 mm short, the normal
    0.30 and 0.33° off)."""
    camera, flange, image = _view(_LIT_BORES_POSE, _LIT_BORES, (1024, 768), 0.0, noise_seed)
    pose = estimate_flange_pose(image, camera, flange)
    assert pose.hole_interior_ratio >= flange_pose.LIT_BORES_NOTE_RATIO
    assert pose.edge_offset_held
    assert pose.edge_offset_px == pytest.approx(
        flange_pose.predicted_edge_offset_px(pose.observation))
    range_error, range_sigma = _range_error_and_sigma(pose, _LIT_BORES_POSE)
    assert abs(range_error) < min(3 * range_sigma, 1.0), (range_error, range_sigma)
    assert angle_between_deg(pose.flange2cam[:3, 2], _LIT_BORES_POSE[:3, 2]) < 0.06
    assert angle_between_deg(pose.flange2cam[:3, 0], _LIT_BORES_POSE[:3, 0]) < 1.0
    assert any("rests on the rim alone" in n for n in flange_pose.pose_notes(pose))
    linear = dataclasses.replace(_LIT_BORES,
                                 sensor=dataclasses.replace(_LIT_BORES.sensor, gamma=1.0))
    camera, flange, image = _view(_LIT_BORES_POSE, linear, (1024, 768), 0.0, noise_seed)
    pose = estimate_flange_pose(image, camera, flange)
    assert pose.edge_offset_held and pose.edge_offset_px == 0.0
    range_error, range_sigma = _range_error_and_sigma(pose, _LIT_BORES_POSE)
    assert abs(range_error) < min(3 * range_sigma, 1.0), (range_error, range_sigma)
    assert angle_between_deg(pose.flange2cam[:3, 2], _LIT_BORES_POSE[:3, 2]) < 0.06


# a thin plate under a glossy lamp: the highlight clips the face over ~0.8 % of the image,
# along ~70 % of the rim and all round two bolt holes
_CLIPPED_VIEW = np.array([
    [0.66881928762, -0.74078463079, -0.06260104869, 85.97665744294],
    [-0.74340036636, -0.66573600103, -0.0644319193, 22.62357927929],
    [0.00605440373, 0.08963095289, -0.99595664388, 374.38921326647], [0.0, 0.0, 0.0, 1.0]])
_GLOSSY = RaycastOptions(
    thickness=0.0, hole_depth=13.8, wrist=False, light_cam=(-93.61, 60.54, 133.11),
    light_power=1.7783, ambient=0.0636, face_albedo=0.59, wall_albedo=0.298, hole_albedo=0.571,
    specular=0.8, shininess=30.0, background_level=0.1164, background_gradient=0.2814,
    sensor=RenderOptions(blur_sigma_px=0.929, gamma=0.4254, shot_noise=1678.0, read_noise=1.51))


def test_edges_on_a_clipped_face_are_left_out(monkeypatch):
    """Clipping cuts the top off the edge profiles beside the highlight and moves their gradient
    maxima towards the dark side by an amount the clipped levels cannot tell: kept, they tilted
    this pose 0.44° (6.8 stated σ) and moved it 0.24 mm; left out, 0.17° and 0.09 mm (over four
    noise draws 0.09–0.30° against 0.38–0.44°)."""
    camera, flange, image = _view(_CLIPPED_VIEW, _GLOSSY, (1280, 960), 0.0)
    assert np.mean(image >= 255) > 0.005
    pose = estimate_flange_pose(image, camera, flange)
    rim = next(c for c in pose.observation.contours if c.name == "outer")
    assert rim.clipped_left_out > 200 and rim.clipped_kept == 0
    # the overlay shows where: the left-out samples as magenta dots (the image is grey)
    from flangecal.vision.overlay import CLIPPED, draw_overlay

    assert rim.clipped_px.shape == (rim.clipped_left_out, 2)
    overlay = draw_overlay(image, camera, flange, pose.flange2cam, edges=pose.observation)
    magenta = np.all(np.abs(overlay.astype(int) - CLIPPED) < 40, axis=2)
    x, y = np.round(rim.clipped_px).astype(int).T
    assert magenta[y, x].mean() > 0.5
    assert 0.3 < pose.clipped_edge_fraction < 0.5
    # two bolt holes lie in the highlight all round: their samples stay (the shift is then
    # nearly the same all round them), and the pose says so
    assert 0.05 < pose.clipped_kept_fraction < 0.2
    assert angle_between_deg(pose.flange2cam[:3, 2], _CLIPPED_VIEW[:3, 2]) < 0.25
    assert np.linalg.norm(pose.flange2cam[:3, 3] - _CLIPPED_VIEW[:3, 3]) < 0.15
    monkeypatch.setattr(flange_pose, "SATURATED_MIN_PIXELS", 10 ** 9)
    kept = estimate_flange_pose(image, camera, flange)
    assert kept.clipped_edge_fraction == 0.0
    assert angle_between_deg(kept.flange2cam[:3, 2], _CLIPPED_VIEW[:3, 2]) > 0.35


def test_the_pose_command_notes_a_clipped_face(tmp_path, capsys):
    from flangecal.cli import main

    camera, _, image = _view(_CLIPPED_VIEW, _GLOSSY, (1280, 960), 0.0)
    path = tmp_path / "glossy.png"
    cv2.imwrite(str(path), image)
    cam = tmp_path / "camera.yaml"
    cam.write_text(camera.to_opencv_yaml())
    assert main(["pose", str(path), "--camera", str(cam), "--flange", "paper", "--json"]) == 0
    out, err = capsys.readouterr()
    import json
    entry = json.loads(out)["images"][0]
    assert 0.3 < entry["clipped_edge_fraction"] < 0.5
    assert 0.05 < entry["clipped_kept_fraction"] < 0.2
    assert "clipped (saturated) along" in err and "glossy.png" in err
    assert "were left out, and" in err and "kept because" in err
    assert err.count("\n") == 1  # one sentence
    # with a failing image too, the failure's sentence comes first
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((960, 1280), 90, np.uint8))
    assert main(["pose", str(path), str(blank), "--camera", str(cam), "--flange", "paper"]) == 3
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and "blank.png" in lines[0] and "note:" in lines[1]


def test_the_holes_choose_the_branch_when_face_and_wall_merge(monkeypatch):
    """A 32°-tilted thick flange under a broad glossy lobe: face and side wall are both
    clipped white and form one near-circular silhouette, which the wrong branch (39° off)
    fits better than the right one.  The holes cannot be fitted there (holes-only score ~1 px
    against 0.07 px at the right branch), so they decide the close call."""
    flange2cam = np.array([
        [-0.14035193984, -0.8352024264, -0.53173136068, 114.42730744968],
        [-0.98949856916, 0.13706421202, 0.04589099496, 20.29986886159],
        [0.03455306962, 0.53258831073, -0.84566883391, 492.03656263761], [0.0, 0.0, 0.0, 1.0]])
    options = RaycastOptions(
        thickness=8.0, hole_depth=13.16, wrist=True, light_cam=(-186.47, 131.90, 80.24),
        light_power=1.2097, ambient=0.1131, face_albedo=0.6987, wall_albedo=0.5783,
        hole_albedo=0.2301, wrist_albedo=0.2274, specular=0.5, shininess=8.0,
        background_level=0.138, background_gradient=0.0748,
        sensor=RenderOptions(blur_sigma_px=1.588, gamma=0.4416, shot_noise=2536.0,
                             read_noise=2.74))
    camera, flange, image = _view(flange2cam, options, (1280, 960), 8.0, noise_seed=2)
    pose = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(pose.flange2cam[:3, 2], flange2cam[:3, 2]) < 0.2
    assert pose.clipped_kept_fraction > 0.5  # and the user is told: clipped nearly all round
    # without the holes' decision the conflict between contours and holes refuses it ...
    monkeypatch.setattr(flange_pose, "HOLE_BRANCH_RATIO", np.inf)
    with pytest.raises(DetectionError, match="the other way by the holes alone"):
        estimate_flange_pose(image, camera, flange)
    # ... and without that too the rim decides, wrongly
    monkeypatch.setattr(flange_pose, "HOLE_CONFLICT_RATIO", np.inf)
    rim_decides = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(rim_decides.flange2cam[:3, 2], flange2cam[:3, 2]) > 20.0


# A thin plate 510 mm away, tilted 53°, under a light at the lens: the bores' walls lit to
# within a few noise σ of the face, so no hole shows as a blob of any family.
_FAINT_HOLES_POSE = np.array([
    [0.652405618839, -0.757417528647, -0.0261838844802, 40.8632402647],
    [-0.441567479512, -0.40797169927, 0.799110288779, -63.9248798181],
    [-0.615942423888, -0.509782090597, -0.600613977994, 508.305210776], [0.0, 0.0, 0.0, 1.0]])
_FAINT_HOLES = RaycastOptions(
    thickness=0.0, hole_depth=13.03, wrist=False, light_cam=(17.83, 1.48, 0.0),
    light_power=1.543, ambient=0.1108, face_albedo=0.6108, wall_albedo=0.3813,
    hole_albedo=0.5641, specular=0.2177, shininess=39.1, background_level=0.0716,
    background_gradient=0.3395,
    sensor=RenderOptions(blur_sigma_px=1.373, gamma=0.4660, shot_noise=2373.0, read_noise=2.26))


def test_holes_no_blob_family_finds_are_found_rim_first(monkeypatch):
    """The rim-first search (vision/rim_first.py) finds the flange from its rim and the hole
    pattern's edges: the right pin, the normal within 0.1° (measured over six noise draws
    0.02–0.12°: the lit bores bias the hole edges, as on every ring-lit view), and the paper's
    method, which needs measured hole ellipses, refuses it with a clear sentence."""
    camera, flange, image = _view(_FAINT_HOLES_POSE, _FAINT_HOLES, (1024, 768), 0.0, 2)
    det = detect_flange(image, camera, flange)
    assert det.rim_first_starts is not None
    pose = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(pose.flange2cam[:3, 0], _FAINT_HOLES_POSE[:3, 0]) < 1.0
    assert angle_between_deg(pose.flange2cam[:3, 2], _FAINT_HOLES_POSE[:3, 2]) < 0.1
    # its bores are lit to the face's level: the pose says what that does to it
    assert pose.holes_found_rim_first
    assert pose.hole_interior_ratio >= flange_pose.LIT_BORES_NOTE_RATIO
    assert any("from the rim" in n for n in flange_pose.pose_notes(pose))
    with pytest.raises(DetectionError, match="rim-first"):
        estimate_flange_pose(image, camera, flange, method="paper")
    # without it no blob family finds the holes
    from flangecal.vision import rim_first

    monkeypatch.setattr(rim_first, "detect_by_rim", _refuse)
    with pytest.raises(DetectionError, match="no flange found"):
        detect_flange(image, camera, flange)


# A thin plate 344 mm away, tilted 41°, near the image's corner, lit by a lamp left of and
# above the camera: each 11 mm deep hole shows a dark half beside its lit far wall, so the
# dark blobs lie off the holes' centres and their pattern puts the spin degrees off.
_HALF_LIT_POSE = np.array([
    [0.665664683680, -0.243288830049, 0.705479322216, -108.978392856],
    [-0.704451570126, -0.516813550679, 0.486468641519, -40.6423441804],
    [0.246248886795, -0.820801010604, -0.515409727056, 343.651931487], [0.0, 0.0, 0.0, 1.0]])
_HALF_LIT = RaycastOptions(
    thickness=0.0, hole_depth=11.19, wrist=False, light_cam=(-137.97, 28.23, 169.65),
    light_power=1.872, ambient=0.0510, face_albedo=0.6457, wall_albedo=0.6294,
    hole_albedo=0.5529, specular=0.1542, shininess=35.25, background_level=0.2320,
    background_gradient=0.3659,
    sensor=RenderOptions(blur_sigma_px=1.209, gamma=0.5081, shot_noise=3051.0, read_noise=1.71))


def test_a_pose_the_holes_refuse_gets_the_rim_first_second_opinion(monkeypatch):
    """The blobs' detection leads to poses on both branches whose holes disagree with their
    edges; the rim-first detection, asked then, places the holes from the rim and the edges
    over the whole turn, and its pose passes the same checks: normal, spin and centre as
    accurate as on any lamp-lit view.  Without it the image is refused."""
    camera, flange, image = _view(_HALF_LIT_POSE, _HALF_LIT, (1280, 960), 0.0)
    det = detect_flange(image, camera, flange)
    assert det.rim_first_starts is None
    # the second opinion on the detection's own coarse regions is the one on a fresh search
    from flangecal.vision.detect import detect_rim_first, to_gray
    kept = detect_rim_first(to_gray(image), flange, camera, regions=det.coarse_regions)
    fresh = detect_rim_first(to_gray(image), flange, camera, source=image)
    assert np.allclose(kept.rim_first_starts[0], fresh.rim_first_starts[0])
    pose = estimate_flange_pose(image, camera, flange)
    assert pose.holes_found_rim_first and pose.rim_first_second_opinion
    assert angle_between_deg(pose.flange2cam[:3, 2], _HALF_LIT_POSE[:3, 2]) < 0.05
    assert angle_between_deg(pose.flange2cam[:3, 0], _HALF_LIT_POSE[:3, 0]) < 0.05
    assert np.linalg.norm(pose.flange2cam[:3, 3] - _HALF_LIT_POSE[:3, 3]) < 0.1

    monkeypatch.setattr(flange_pose, "detect_rim_first", _refuse)
    with pytest.raises(DetectionError, match="does not explain the bolt holes"):
        estimate_flange_pose(image, camera, flange)


# A thin plate 475 mm away, tilted 62°, under a light at the lens: the 12 mm deep bores lit to
# the face's level, their mouths weak edges beside thin shadow lines.
_LIT_SPIN_POSE = np.array([
    [-0.758529333334, 0.594170364867, -0.267572098668, 3.05599805119],
    [0.487041330149, 0.244137211568, -0.838562916336, 100.837835813],
    [-0.432924927901, -0.766393240733, -0.474570761173, 475.507156343], [0.0, 0.0, 0.0, 1.0]])
_LIT_SPIN = RaycastOptions(
    thickness=0.0, hole_depth=12.15, wrist=False, light_cam=(5.05, 11.04, 0.0),
    light_power=1.566, ambient=0.0779, face_albedo=0.6749, wall_albedo=0.2423,
    hole_albedo=0.5943, specular=0.1249, shininess=39.25, background_level=0.1068,
    background_gradient=0.3991,
    sensor=RenderOptions(blur_sigma_px=1.066, gamma=0.4303, shot_noise=6410.0, read_noise=2.29))


# A thin plate 503 mm away, tilted 51°, under a light 26 mm beside the lens: the 7.8 mm deep
# bores lit brighter than the face (1.15 of its grey level), found as blobs.
_LIT_BLOBS_POSE = np.array([
    [-0.570075215216, 0.261150005499, 0.778983262737, 7.35542816031],
    [0.451123061574, 0.891918676554, 0.0311296921111, 2.90355501614],
    [-0.686660201492, 0.369163580331, -0.626271521503, 503.457931766], [0.0, 0.0, 0.0, 1.0]])
_LIT_BLOBS = RaycastOptions(
    thickness=0.0, hole_depth=7.81, wrist=False, light_cam=(-25.72, -0.52, 0.0),
    light_power=1.245, ambient=0.1320, face_albedo=0.6677, wall_albedo=0.2426,
    hole_albedo=0.6855, specular=0.0921, shininess=34.85, background_level=0.1141,
    background_gradient=0.0911,
    sensor=RenderOptions(blur_sigma_px=1.116, gamma=0.5190, shot_noise=2411.0, read_noise=1.77))


@pytest.mark.parametrize("case", ["blobs", "rim first"])
def test_lit_bores_whose_holes_disagree_with_the_pose_are_refused(case, monkeypatch):
    """With bores lit to the face's level or beyond, the holes' edges are held to 0.75 px of
    the final pose (HOLE_MISPLACED_LIT_PX) instead of 1.5 px: without that check these draws
    gave poses whose spin was 1.4° (blobs) and 1.0° (rim first) off, 10–30× their stated σ.
    Refused, with the reason, whether the holes were found as blobs or rim first."""
    pose_true, options, size, seed = {
        "blobs": (_LIT_BLOBS_POSE, _LIT_BLOBS, (1280, 960), 6),
        "rim first": (_LIT_SPIN_POSE, _LIT_SPIN, (1024, 768), 3)}[case]
    camera, flange, image = _view(pose_true, options, size, 0.0, seed)
    assert (detect_flange(image, camera, flange).rim_first_starts is None) == (case == "blobs")
    with pytest.raises(DetectionError, match="interiors are lit to .* of the face's grey level"):
        estimate_flange_pose(image, camera, flange)
    # what the check prevents
    monkeypatch.setattr(flange_pose, "_check_lit_holes", lambda *args: None)
    pose = estimate_flange_pose(image, camera, flange)
    assert pose.hole_interior_ratio >= flange_pose.LIT_BORES_NOTE_RATIO
    spin_error = angle_between_deg(pose.flange2cam[:3, 0], pose_true[:3, 0])
    assert spin_error > 0.8 and spin_error > 5 * pose.std["spin_deg"]


# A thin plate 471 mm away, tilted 12.5°, under a light at the lens: the bores lit to 0.7 of
# the face, a shadow crescent in each; the circle-pose branches are 25° apart.
_NEAR_FRONTAL_LIT_POSE = np.array([
    [-0.920290218048, -0.260246544623, -0.292126086780, 85.3416561116],
    [-0.360627944698, 0.853797259992, 0.375470004572, -103.923679517],
    [0.151701681166, 0.450890202646, -0.879593443069, 470.837821828], [0.0, 0.0, 0.0, 1.0]])
_NEAR_FRONTAL_LIT = RaycastOptions(
    thickness=0.0, hole_depth=12.74, wrist=False, light_cam=(4.88, -3.00, 0.0),
    light_power=1.080, ambient=0.0595, face_albedo=0.6700, wall_albedo=0.3429,
    hole_albedo=0.5963, specular=0.1582, shininess=26.64, background_level=0.2307,
    background_gradient=0.2023,
    sensor=RenderOptions(blur_sigma_px=1.004, gamma=0.4996, shot_noise=7206.0, read_noise=2.16))


@pytest.mark.parametrize("noise_seed", [0, 1, 2])
def test_first_passes_do_not_overturn_a_decisive_branch_choice(noise_seed):
    """The paper's pin test chooses the right branch; the first passes (one warm-up fit, one
    rejection round) score the wrong one, 25° off, about half the right one's, which used to
    decide.  They may now overturn a decisive choice only through the tight passes' close call:
    the right branch (0.03–0.08° off; measured over five draws, three right, two ties) or,
    where those tie, a refusal; the wrong branch never, nor through the rim-first second
    opinion (which does not decide branches and is not asked on a tie)."""
    camera, flange, image = _view(_NEAR_FRONTAL_LIT_POSE, _NEAR_FRONTAL_LIT, (1024, 768), 0.0,
                                  noise_seed)
    truth_normal = _NEAR_FRONTAL_LIT_POSE[:3, 2]
    # the trap: the paper decides, right, and the first passes prefer the other branch
    det = detect_flange(image, camera, flange)
    paper, _, undecided = flange_pose._paper_stage(det.edge_field, camera, flange, det, "x",
                                                   decide_anyway=True)
    assert not undecided and angle_between_deg(paper.flange2cam[:3, 2], truth_normal) < 1.0
    names = ["outer"] + list(det.holes)
    right, wrong = (flange_pose._fit_score(flange_pose._first_pass(
        det.gray, det.edge_field, camera, flange, names, start, 0.0, "x"))
        for start in (paper.flange2cam, paper.alternative))
    assert wrong * flange_pose.BRANCH_CLEAR_RATIO < right
    try:
        pose = estimate_flange_pose(image, camera, flange)
    except DetectionError as exc:
        assert "cannot be told" in str(exc)
    else:
        assert not pose.rim_first_second_opinion
        assert angle_between_deg(pose.flange2cam[:3, 2], truth_normal) < 0.15


# A thin plate 432 mm away, tilted 7°, under a light 22 mm beside the lens: the 6 mm deep
# bores lit to 0.93 of the face; the circle-pose branches 13.5° apart.
_LIT_TIE_POSE = np.array([
    [0.515496063322, -0.822298254306, 0.241017405316, -65.0768787208],
    [-0.847129634116, -0.531385145918, -0.00109986389558, -31.7206799876],
    [0.128977485254, -0.203606010873, -0.970520170132, 431.931593877], [0.0, 0.0, 0.0, 1.0]])
_LIT_TIE = RaycastOptions(
    thickness=0.0, hole_depth=6.10, wrist=False, light_cam=(-21.19, 6.49, 0.0),
    light_power=0.9629, ambient=0.1390, face_albedo=0.6320, wall_albedo=0.4942,
    hole_albedo=0.6292, specular=0.1095, shininess=17.51, background_level=0.1337,
    background_gradient=0.1197,
    sensor=RenderOptions(blur_sigma_px=0.830, gamma=0.4354, shot_noise=6957.0, read_noise=2.91))


@pytest.mark.parametrize("noise_seed", [2, 3, 5])
def test_lit_bores_do_not_settle_a_branch_tie(noise_seed):
    """Near a frontal view with bores lit to the face's level the holes' evidence contradicts
    itself: in these draws the per-hole check took the branch 13.5° off from a right close
    call (seed 3), kept it at a near tie its holes seemed to settle (seed 5), or the contours
    chose it while the holes alone scored 2.5× worse there (seed 2) — stated σ 0.08°.  Each is
    now refused (a lit tie is not settled by the holes; HOLE_CONFLICT_RATIO); never the wrong
    branch."""
    camera, flange, image = _view(_LIT_TIE_POSE, _LIT_TIE, (1024, 768), 0.0, noise_seed)
    try:
        pose = estimate_flange_pose(image, camera, flange)
    except DetectionError as exc:
        assert "circle-pose solutions" in str(exc)
    else:
        assert angle_between_deg(pose.flange2cam[:3, 2], _LIT_TIE_POSE[:3, 2]) < 0.3


# A thin plate 426 mm away, tilted 32°, under a light 5 mm beside the lens: the 14 mm deep
# bores show only their far wall, lit to 0.67 of the face and shaded by its angle to the view.
_LIT_TIPS_POSE = np.array([
    [0.6972166781698819, -0.5292185665854607, -0.4835458742073864, 41.84834803337489],
    [-0.6974083199576386, -0.6568192124265377, -0.28672313726179544, -25.81588972421928],
    [-0.16586301256042355, 0.5371370690695371, -0.8270267408589447, 426.0230462621704],
    [0.0, 0.0, 0.0, 1.0]])
_LIT_TIPS = RaycastOptions(
    thickness=0.0, hole_depth=13.93, wrist=False, light_cam=(-0.124, 5.289, 0.0),
    light_power=1.0623, ambient=0.14354, face_albedo=0.89883, wall_albedo=0.74073,
    hole_albedo=0.68229, specular=0.23081, shininess=15.396, background_level=0.06481,
    background_gradient=0.04643,
    sensor=RenderOptions(blur_sigma_px=1.22006, gamma=0.54993, shot_noise=5033.3,
                         read_noise=2.085))


@pytest.mark.parametrize("noise_seed", [0, 1])
def test_the_holes_lit_tips_get_an_edge_offset_of_their_own(noise_seed, monkeypatch):
    """Where a lit wall is seen edge-on (each hole's tips) its shading rises inward from the
    mouth and the edge sits outside it; with one offset for all edges the holes looked larger
    and the flange 0.61 / 0.63 mm too near (9–11 stated σ).  The tips' own offset (fitted,
    0.38 / 0.29 px outward) leaves −0.15 / −0.25 mm (2–4σ) and the normal as good or better."""
    camera, flange, image = _view(_LIT_TIPS_POSE, _LIT_TIPS, (1280, 960), 0.0, noise_seed)
    pose = estimate_flange_pose(image, camera, flange)
    assert flange_pose.LIT_TIPS_RATIO <= pose.hole_interior_ratio < flange_pose.LIT_HOLES_RATIO
    holes = [c for c in pose.observation.contours if c.name != "outer"]
    assert all(c.tip is not None and 0 < c.tips.sum() < c.n_points for c in holes)
    assert all(c.tip_offset_px < -0.15 for c in holes)
    assert pose.tip_edge_offset_px == holes[0].tip_offset_px
    range_error, range_sigma = _range_error_and_sigma(pose, _LIT_TIPS_POSE)
    assert abs(range_error) < min(5 * range_sigma, 0.3), (range_error, range_sigma)
    assert angle_between_deg(pose.flange2cam[:3, 2], _LIT_TIPS_POSE[:3, 2]) < 0.06
    monkeypatch.setattr(flange_pose, "LIT_TIPS_RATIO", np.inf)
    common = estimate_flange_pose(image, camera, flange)
    assert all(c.tip is None for c in common.observation.contours)
    assert common.tip_edge_offset_px is None
    assert _range_error_and_sigma(common, _LIT_TIPS_POSE)[0] < -0.5


@pytest.mark.parametrize("noise_seed", [1, 2])
def test_unbiased_tips_keep_one_edge_offset(noise_seed, monkeypatch):
    """The same view under a lamp 200 mm beside the camera: the bores are lit to about half the
    face (tips flagged) but the wall the lamp lights is not the one seen edge-on; the tips' own
    offset is fitted, comes out within 0.3σ of 0 (TIP_OFFSET_SIGMAS is 3) and is dropped: one
    offset for all edges, range −0.033 / −0.044 mm at σ 0.046 / 0.039 mm."""
    fits = []

    def recording(*args, **kwargs):
        fit = refine_flange_pose(*args, **kwargs)
        fits.append((kwargs.get("tip_edge_offset", False), fit))
        return fit

    monkeypatch.setattr(flange_pose, "refine_flange_pose", recording)
    options = dataclasses.replace(_LIT_TIPS, light_cam=(200.0, 0.0, 0.0))
    camera, flange, image = _view(_LIT_TIPS_POSE, options, (1280, 960), 0.0, noise_seed)
    pose = estimate_flange_pose(image, camera, flange)
    assert flange_pose.LIT_TIPS_RATIO <= pose.hole_interior_ratio < flange_pose.LIT_HOLES_RATIO
    assert any(c.tip is not None for c in pose.observation.contours)
    tip_fits = [f for tips, f in fits if tips and f.tip_edge_offset_std_px > 0]
    assert tip_fits and all(abs(f.tip_edge_offset_px) < 1.0 * f.tip_edge_offset_std_px
                            for f in tip_fits)
    assert pose.tip_edge_offset_px is None
    assert all(c.tip_offset_px == 0.0 for c in pose.observation.contours)
    range_error, range_sigma = _range_error_and_sigma(pose, _LIT_TIPS_POSE)
    assert abs(range_error) < min(3 * range_sigma, 0.15), (range_error, range_sigma)


def test_a_tips_offset_fitted_to_a_few_surviving_tips_is_not_kept(monkeypatch):
    """Tip samples that are not edges of the mouth at all (here every one moved 3–10 px at
    random): the robust fit rejects most of them, and an offset fitted to the few that
    survive passed its 3σ test at 30–80σ on synthetic points; with fewer than
    TIP_MIN_INLIER_SHARE of the tips its inliers the fit keeps one offset for all edges."""
    rng = np.random.default_rng(4)
    observation = flange_pose._observation

    def scrambled(*args, **kwargs):
        obs = observation(*args, **kwargs)
        contours = []
        for c in obs.contours:
            if c.tip is not None:
                pts = c.points_px.copy()
                k = int(c.tips.sum())
                angle = rng.uniform(0, 2 * np.pi, k)
                pts[c.tips] += rng.uniform(3, 10, k)[:, None] * np.column_stack(
                    [np.cos(angle), np.sin(angle)])
                c = dataclasses.replace(c, points_px=pts, points_norm=camera.undistort(pts),
                                        jac_px_from_norm=camera.distort_jacobian(
                                            camera.undistort(pts)))
            contours.append(c)
        return dataclasses.replace(obs, contours=tuple(contours))

    camera, flange, image = _view(_LIT_TIPS_POSE, _LIT_TIPS, (1280, 960), 0.0, 0)
    monkeypatch.setattr(flange_pose, "_observation", scrambled)
    pose = estimate_flange_pose(image, camera, flange)
    assert any(c.tip is not None for c in pose.observation.contours)
    assert pose.tip_edge_offset_px is None
    assert angle_between_deg(pose.flange2cam[:3, 2], _LIT_TIPS_POSE[:3, 2]) < 0.1
