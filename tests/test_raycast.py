"""The ray-traced renderer against the polygon renderer and OpenCV, and the pose pipeline on
its images (lit hole walls, shading): cases the polygon renderer never produced."""

import dataclasses

import cv2
import numpy as np
import pytest

from flangecal.errors import InputError
from flangecal.flange import paper_flange
from flangecal.geometry.transforms import angle_between_deg
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.sim.raycast import RaycastOptions, _rays_cam, raycast_flange, raycast_linear
from flangecal.sim.render import RenderOptions, render_linear
from flangecal.vision import flange_pose
from flangecal.vision.flange_pose import estimate_flange_pose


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


@pytest.fixture(scope="module")
def branch_trap():
    camera = default_camera(1024, 768)
    flange = paper_flange(thickness=8.0)
    image = raycast_flange(camera, flange, BRANCH_TRAP_POSE, BRANCH_TRAP_OPTIONS,
                           np.random.default_rng(0))
    return camera, flange, image


def test_the_trap_is_what_it_claims(branch_trap):
    """The paper stage itself chooses the wrong branch here, by all holes against the pin."""
    camera, flange, image = branch_trap
    paper = estimate_flange_pose(image, camera, flange, method="paper")
    assert paper.paper.selection == "all_holes"
    pin_err = np.abs(paper.paper.pin_distance_mm - flange.pin_distance)
    assert pin_err[1] + flange_pose.PAPER_AMBIGUITY_MM < pin_err[0]
    assert angle_between_deg(paper.flange2cam[:3, 2], BRANCH_TRAP_POSE[:3, 2]) > 20.0


def test_a_pin_test_overruled_by_the_holes_fits_both_branches(branch_trap):
    camera, flange, image = branch_trap
    pose = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(pose.flange2cam[:3, 2], BRANCH_TRAP_POSE[:3, 2]) < 0.1
    assert np.linalg.norm(pose.flange2cam[:3, 3] - BRANCH_TRAP_POSE[:3, 3]) < 0.5


def test_holes_shifted_alike_by_pixels_have_the_other_branch_fitted(branch_trap, monkeypatch):
    """Without the both-branch fit (the paper's choice taken as decided), the hole check sees
    the wrong branch's holes all ≈ 2 px off alike and fits the other branch."""
    camera, flange, image = branch_trap
    monkeypatch.setattr(flange_pose, "PAPER_AMBIGUITY_MM", 1e9)
    calls = []
    original = flange_pose._hole_agreement

    def spy(*args, **kwargs):
        out = original(*args, **kwargs)
        calls.append(out[1])
        return out

    monkeypatch.setattr(flange_pose, "_hole_agreement", spy)
    pose = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(pose.flange2cam[:3, 2], BRANCH_TRAP_POSE[:3, 2]) < 0.1
    # the first judgement saw the wrong branch's common shift, the second the right one's
    assert calls[0] > flange_pose.HOLE_COMMON_SUSPECT_PX > calls[-1]
