"""The paper's flange pose (§2.2.1–2.2.3) against the forward model, exact and noisy."""

import numpy as np
import pytest

from flangecal.errors import DetectionError, InputError
from flangecal.flange import FlangeModel, Hole, paper_flange
from flangecal.geometry.circle_pose import circle_poses_from_conic
from flangecal.geometry.conics import (conic_from_ellipse, conic_of_circle, ellipse_from_conic,
                                       fit_conic)
from flangecal.geometry.transforms import (angle_between_deg, log_pose, matrix_from_rotvec,
                                           rotation_angle, transform_from, transform_points)
from flangecal.vision.paper_method import paper_flange_pose

FLANGE = paper_flange()
FACING = np.diag([1.0, -1.0, -1.0])  # flange z towards the camera


def flange2cam_from(tilt_deg, azimuth, spin, distance, off_axis):
    R = matrix_from_rotvec(np.radians(tilt_deg) * np.array([np.cos(azimuth), np.sin(azimuth), 0])) \
        @ FACING @ matrix_from_rotvec([0.0, 0.0, spin])
    ray = np.array([off_axis[0], off_axis[1], 1.0])
    return transform_from(R, ray / np.linalg.norm(ray) * distance)


def random_flange2cam(rng, tilt_deg=(0.0, 60.0)):
    return flange2cam_from(rng.uniform(*tilt_deg), rng.uniform(0, 2 * np.pi),
                           rng.uniform(0, 2 * np.pi), rng.uniform(250, 600),
                           rng.uniform(-0.3, 0.3, 2))


def exact_conics(flange2cam, flange=FLANGE):
    return {name: conic_of_circle(flange2cam, c, r) for name, c, r in flange.circles()}


def image_point(flange2cam, xy):
    P = transform_points(flange2cam, [[xy[0], xy[1], 0.0]])[0]
    return P[:2] / P[2]


@pytest.mark.parametrize("seed", range(40))
def test_exact_conics_give_the_true_pose(seed):
    rng = np.random.default_rng(seed)
    truth = random_flange2cam(rng)
    result = paper_flange_pose(exact_conics(truth), FLANGE, ambiguity_mm=0.0)
    T = result.flange2cam
    assert rotation_angle(T, truth) < 1e-9  # normal and spin together
    assert np.radians(angle_between_deg(T[:3, 2], truth[:3, 2])) < 1e-9
    assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 1e-9 * np.linalg.norm(truth[:3, 3])
    assert abs(np.linalg.det(T[:3, :3]) - 1) < 1e-12
    assert result.pin_distance_mm[0] == pytest.approx(FLANGE.pin_distance, abs=1e-8)
    assert result.method == "paper"
    # the alternative is the other circle-pose solution, with a proper spin of its own
    poses = circle_poses_from_conic(exact_conics(truth)["outer"], FLANGE.outer_radius)
    alt_normal = result.alternative[:3, 2]
    assert min(angle_between_deg(alt_normal, p.normal) for p in poses) < 1e-7
    assert np.allclose(result.alternative[:3, :3].T @ result.alternative[:3, :3], np.eye(3))
    # hole-centre images and the pin image are the projected model centres
    for hole in FLANGE.holes:
        assert np.abs(result.hole_images[hole.name] - image_point(truth, hole.center)).max() < 1e-11
    assert np.allclose(result.pin_image, result.hole_images["pin"])


def test_default_tolerances_never_pick_the_wrong_solution_silently():
    """With the defaults (0.05 mm decision margin), exact conics either give the truth or a
    DetectionError saying the solutions cannot be told apart; count how often each."""
    rng = np.random.default_rng(2024)
    returned = refused = 0
    for _ in range(150):
        truth = random_flange2cam(rng)
        try:
            result = paper_flange_pose(exact_conics(truth), FLANGE)
        except DetectionError as exc:
            assert "cannot tell" in str(exc)
            refused += 1
            continue
        returned += 1
        gap = angle_between_deg(result.flange2cam[:3, 2], result.alternative[:3, 2])
        err = angle_between_deg(result.flange2cam[:3, 2], truth[:3, 2])
        if result.ambiguous:
            assert err <= gap + 1e-9 and gap <= 1.0
        else:
            assert err < 1e-7
    assert returned >= 140  # refusals are rare (views within a few degrees of the normal)


def test_pin_distance_test_alone_is_weak_all_holes_decide():
    # a pose where the wrong solution puts the pin within 0.05 mm of d: the paper's |OO1| test
    # alone cannot decide, the all-holes test does
    rng = np.random.default_rng(0)
    found = 0
    for _ in range(200):
        truth = random_flange2cam(rng, tilt_deg=(20.0, 60.0))
        result = paper_flange_pose(exact_conics(truth), FLANGE)
        if result.selection == "all_holes":
            found += 1
            assert abs(result.pin_distance_mm[1] - FLANGE.pin_distance) <= 0.05 + 1e-9 or \
                result.hole_rms_mm[1] > result.hole_rms_mm[0]
            assert rotation_angle(result.flange2cam, truth) < 1e-9
            assert result.hole_rms_mm[0] < 1e-8 < 0.05 < result.hole_rms_mm[1]
    assert found > 5


def test_missing_holes_are_allowed_down_to_the_pin_and_two_bolts():
    rng = np.random.default_rng(77)
    truth = random_flange2cam(rng, tilt_deg=(25.0, 45.0))
    conics = exact_conics(truth)
    for drop in (["bolt2"], ["bolt2", "bolt3"], ["bolt1", "bolt4"]):
        subset = {k: v for k, v in conics.items() if k not in drop}
        result = paper_flange_pose(subset, FLANGE, ambiguity_mm=0.0)
        assert rotation_angle(result.flange2cam, truth) < 1e-9
        assert set(result.hole_images) == set(subset) - {"outer"}
    for drop, match in ((["pin"], "pin"), (["bolt1", "bolt2", "bolt3"], "bolt"),
                        (["outer"], "outer")):
        with pytest.raises(DetectionError, match=match):
            paper_flange_pose({k: v for k, v in conics.items() if k not in drop}, FLANGE)
    with pytest.raises(InputError, match="bolt9"):
        paper_flange_pose({**conics, "bolt9": conics["bolt1"]}, FLANGE)


def test_wrong_flange_model_is_detected():
    # the image shows a flange whose pin is 12 mm from the centre; the model says 20 mm
    other = FlangeModel("short-pin", 50.0, (Hole("pin", 12.0, 0.0, 6.0, "pin"),) +
                        FLANGE.bolts, 0.0)
    truth = random_flange2cam(np.random.default_rng(4), tilt_deg=(30.0, 40.0))
    with pytest.raises(DetectionError, match="neither"):
        paper_flange_pose(exact_conics(truth, other), FLANGE)


def test_undecidable_solutions_raise_and_equivalent_ones_are_flagged():
    rng = np.random.default_rng(12)
    truth = random_flange2cam(rng, tilt_deg=(30.0, 40.0))
    # a decision margin larger than both tests' separations: distinct normals → refuse
    with pytest.raises(DetectionError, match="cannot tell"):
        paper_flange_pose(exact_conics(truth), FLANGE, ambiguity_mm=100.0)
    # a view along the face normal: the two solutions coincide, either is right
    center = np.array([30.0, -20.0, 400.0])
    z = -center / np.linalg.norm(center)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    frontal = transform_from(np.column_stack([x, np.cross(z, x), z]), center)
    result = paper_flange_pose(exact_conics(frontal), FLANGE, ambiguity_mm=100.0)
    assert result.ambiguous and result.selection == "equivalent"
    assert rotation_angle(result.flange2cam, frontal) < 1e-6


def test_non_ellipse_conic_is_rejected():
    conics = exact_conics(random_flange2cam(np.random.default_rng(1)))
    with pytest.raises(InputError, match="outer"):
        paper_flange_pose({**conics, "outer": np.full((3, 3), np.nan)}, FLANGE)


# --------------------------------------------------------------------------------------------
# noisy edge points: the error must match first-order propagation of the noise
K = np.array([[1000.0, 0.0, 640.0], [0.0, 1000.0, 480.0], [0.0, 0.0, 1.0]])


def contour_points_px(flange2cam, center_xy, radius, n):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    P = np.column_stack([center_xy[0] + radius * np.cos(t), center_xy[1] + radius * np.sin(t),
                         np.zeros(n)])
    P_cam = transform_points(flange2cam, P)
    return P_cam[:, :2] / P_cam[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]


def to_normalised(px):
    return (px - K[:2, 2]) / [K[0, 0], K[1, 1]]


def pose_error(flange2cam, truth):
    """[rotvec (rad), translation (mm)] with truth = exp(δ) @ estimate."""
    return log_pose(truth, flange2cam)


def test_noisy_conics_error_matches_linearised_noise_propagation():
    sigma_px = 0.1
    truth = flange2cam_from(35.0, 0.7, 1.1, 400.0, (0.1, -0.05))
    contours = {name: contour_points_px(truth, c, r, 360 if name == "outer" else 48)
                for name, c, r in FLANGE.circles()}

    def ellipse_params(px):
        return np.array(ellipse_from_conic(fit_conic(to_normalised(px))))

    def pose_from_params(params):
        conics = {k: conic_from_ellipse(*p) for k, p in params.items()}
        return pose_error(paper_flange_pose(conics, FLANGE).flange2cam, truth)

    # first-order propagation: points → ellipse parameters (per contour) → pose
    params0 = {k: ellipse_params(px) for k, px in contours.items()}
    delta0 = pose_from_params(params0)
    assert np.abs(delta0).max() < 1e-9
    cov = np.zeros((6, 6))
    for name, px in contours.items():
        h_px = 1e-4
        J_e = np.zeros((5, px.size))
        for i in range(px.size):
            d = np.zeros(px.size)
            d[i] = h_px
            J_e[:, i] = (ellipse_params(px + d.reshape(px.shape)) -
                         ellipse_params(px - d.reshape(px.shape))) / (2 * h_px)
        J_p = np.zeros((6, 5))
        steps = np.array([1e-7, 1e-7, 1e-7, 1e-7, 1e-6])
        for j in range(5):
            plus = dict(params0)
            minus = dict(params0)
            plus[name] = params0[name] + np.eye(5)[j] * steps[j]
            minus[name] = params0[name] - np.eye(5)[j] * steps[j]
            J_p[:, j] = (pose_from_params(plus) - pose_from_params(minus)) / (2 * steps[j])
        J = J_p @ J_e
        cov += sigma_px ** 2 * J @ J.T
    sigma_normal_deg = np.degrees(np.sqrt(np.trace(cov[:2, :2]) / 2))

    rng = np.random.default_rng(31)
    trials = 40
    maha, normal_err, center_err = [], [], []
    cov_inv = np.linalg.inv(cov)
    for _ in range(trials):
        conics = {k: fit_conic(to_normalised(px + sigma_px * rng.normal(size=px.shape)))
                  for k, px in contours.items()}
        T = paper_flange_pose(conics, FLANGE).flange2cam
        delta = pose_error(T, truth)
        maha.append(delta @ cov_inv @ delta)
        normal_err.append(angle_between_deg(T[:3, 2], truth[:3, 2]))
        center_err.append(np.linalg.norm(T[:3, 3] - truth[:3, 3]))
    # E[δᵀ Σ⁻¹ δ] = 6; the mean of 40 χ²₆ draws has std sqrt(12/40) ≈ 0.55 → ±4σ ≈ [3.8, 8.2]
    assert 3.8 < np.mean(maha) < 8.2
    # and in plain numbers for this 0.1 px noise: the normal to a few hundredths of a degree
    assert np.sqrt(np.mean(np.square(normal_err))) < 2.0 * np.sqrt(2) * sigma_normal_deg
    assert max(normal_err) < 0.2 and max(center_err) < 1.0


def test_plane_spin_is_less_noisy_where_the_pin_ray_grazes_the_sphere():
    """Eq. 16 (|r1| = 1) intersects the pin's ray with the sphere of radius d about the centre.
    When the ray is perpendicular to the pin direction r1 it is tangent to that sphere at the
    pin: the root slides along the ray with any noise, and with the face tilted about r1 that
    slide has an in-plane component across r1, i.e. a spin error. The plane intersection has
    no such amplification."""
    sigma_px = 0.1
    r1 = np.array([1.0, 0.0, 0.0])  # the pin direction, perpendicular to the viewing ray
    tilt = np.radians(40.0)  # face tilted about r1
    r3 = np.array([0.0, np.sin(tilt), -np.cos(tilt)])
    truth = transform_from(np.column_stack([r1, np.cross(r3, r1), r3]), [0.0, 0.0, 400.0])
    rng = np.random.default_rng(8)
    spin_paper, spin_plane = [], []
    for _ in range(25):
        conics = {name: fit_conic(to_normalised(
            contour_points_px(truth, c, r, n := 360 if name == "outer" else 48)
            + sigma_px * rng.normal(size=(n, 2)))) for name, c, r in FLANGE.circles()}
        T = paper_flange_pose(conics, FLANGE).flange2cam
        T_plane = paper_flange_pose(conics, FLANGE, spin="plane").flange2cam
        assert np.allclose(T_plane[:3, 2:], T[:3, 2:])  # same normal and centre
        spin_paper.append(spin_error_deg(T, truth))
        spin_plane.append(spin_error_deg(T_plane, truth))
    rms_paper = np.sqrt(np.mean(np.square(spin_paper)))
    rms_plane = np.sqrt(np.mean(np.square(spin_plane)))
    # pin image error ≈ 0.1 px · sqrt(2/48) / (2.5 px/mm) ≈ 0.01 mm → 0.01/20 rad ≈ 0.03°
    assert rms_plane < 0.06
    assert rms_plane < 0.25 * rms_paper  # measured: 0.46° (paper) vs 0.033° (plane)


def spin_error_deg(flange2cam, truth):
    """Angle (deg) about the estimated normal from the estimated x axis to the true one."""
    R = flange2cam[:3, :3]
    x_true = truth[:3, 0] - (truth[:3, 0] @ R[:, 2]) * R[:, 2]
    return float(np.degrees(np.arctan2(np.cross(R[:, 0], x_true) @ R[:, 2], R[:, 0] @ x_true)))


@pytest.mark.parametrize("seed", range(10))
def test_plane_spin_variant_is_exact_too(seed):
    truth = random_flange2cam(np.random.default_rng(500 + seed))
    result = paper_flange_pose(exact_conics(truth), FLANGE, ambiguity_mm=0.0, spin="plane")
    assert rotation_angle(result.flange2cam, truth) < 1e-9
    with pytest.raises(InputError, match="spin"):
        paper_flange_pose(exact_conics(truth), FLANGE, spin="bolts")
