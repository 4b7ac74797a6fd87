"""Tests of the public AX=XB / AX=YB solvers against synthetic ground truth and OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flangecal.calib import handeye as he
from flangecal.calib.handeye import (
    AXXB_METHODS,
    AXYB_METHODS,
    dual_robot_poses,
    handeye_motions,
    relative_motions,
    solve_axxb,
    solve_axyb,
)
from flangecal.errors import DegenerateError, InputError
from flangecal.geometry.transforms import (
    exp_pose,
    invert_transform,
    log_pose,
    matrix_from_rotvec,
    random_rotation,
    random_transform,
    transform_errors,
    transform_from,
)

CV2_AXXB = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
CV2_AXYB = {
    "shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
}

#: Typical lever arm of the simulated cell (mm): gripper poses ~600 mm from the base, target
#: ~800 mm away; a rotation error of σ rad shows up as ~σ·LEVER mm of translation error.
LEVER_MM = 800.0


def perturb(T, sigma_rot_deg, sigma_trans_mm, rng):
    """Left-perturb each transform with isotropic Gaussian noise (rotation deg, mm)."""
    T = np.asarray(T)
    out = np.empty_like(T)
    for k in range(T.shape[0]):
        delta = np.concatenate([rng.normal(scale=np.radians(sigma_rot_deg), size=3),
                                rng.normal(scale=sigma_trans_mm, size=3)])
        out[k] = exp_pose(delta) @ T[k]
    return out


def eye_in_hand_cell(rng, n=15, sigma_rot_deg=0.0, sigma_trans_mm=0.0, max_angle_deg=40.0):
    """Ground truth ``cam2gripper``, ``target2base`` and (noisy) absolute poses."""
    cam2gripper = random_transform(rng, 80.0)
    target2base = transform_from(random_rotation(rng), [800.0, 0.0, 0.0])
    gripper2base = np.array([
        transform_from(random_rotation(rng, np.radians(max_angle_deg)),
                       rng.normal(scale=150.0, size=3) + [500.0, 0.0, 400.0])
        for _ in range(n)])
    target2cam = invert_transform(cam2gripper)[None] @ invert_transform(gripper2base) \
        @ target2base[None]
    if sigma_rot_deg or sigma_trans_mm:
        gripper2base = perturb(gripper2base, sigma_rot_deg, sigma_trans_mm, rng)
        target2cam = perturb(target2cam, sigma_rot_deg, sigma_trans_mm, rng)
    return cam2gripper, target2base, gripper2base, target2cam


def cv2_handeye(gripper2base, target2cam, method):
    R, t = cv2.calibrateHandEye(gripper2base[:, :3, :3], gripper2base[:, :3, 3],
                                target2cam[:, :3, :3], target2cam[:, :3, 3],
                                method=CV2_AXXB[method])
    return transform_from(R, t.ravel())


def cv2_robot_world(world2cam, base2gripper, method):
    Rx, tx, Ry, ty = cv2.calibrateRobotWorldHandEye(
        list(world2cam[:, :3, :3]), list(world2cam[:, :3, 3:]),
        list(base2gripper[:, :3, :3]), list(base2gripper[:, :3, 3:]), method=CV2_AXYB[method])
    return transform_from(Rx, tx.ravel()), transform_from(Ry, ty.ravel())


def noise_bounds(sigma_rot_deg, sigma_trans_mm, k):
    """k× the per-pose noise, the translation including the rotation noise over the lever."""
    return (k * sigma_rot_deg,
            k * (sigma_trans_mm + np.radians(sigma_rot_deg) * LEVER_MM))


# --------------------------------------------------------------------------------------------
# exact data
@pytest.mark.parametrize("method", AXXB_METHODS)
@pytest.mark.parametrize("refine", [False, True])
def test_axxb_exact_data_recovers_x(method, refine):
    rng = np.random.default_rng(10)
    X, _, G, C = eye_in_hand_cell(rng)
    A, B = handeye_motions(G, C)
    X_est = solve_axxb(A, B, method=method, refine=refine)
    rot, trans = transform_errors(X_est, X)
    assert rot < 1e-8 and trans < 1e-7


@pytest.mark.parametrize("method", AXYB_METHODS)
@pytest.mark.parametrize("refine", [False, True])
def test_axyb_exact_data_recovers_x_and_y(method, refine):
    rng = np.random.default_rng(11)
    cam2gripper, target2base, G, C = eye_in_hand_cell(rng)
    X, Y = solve_axyb(C, invert_transform(G), method=method, refine=refine)
    for est, true in ((X, invert_transform(target2base)), (Y, invert_transform(cam2gripper))):
        rot, trans = transform_errors(est, true)
        assert rot < 1e-8 and trans < 1e-7


# --------------------------------------------------------------------------------------------
# noisy data: every method within a noise-derived bound, and equal to OpenCV's
@pytest.mark.parametrize("method", AXXB_METHODS)
def test_axxb_noisy_every_method_within_noise_bound(method):
    sr, st = 0.1, 0.1
    rng = np.random.default_rng(20)
    X, _, G, C = eye_in_hand_cell(rng, n=15, sigma_rot_deg=sr, sigma_trans_mm=st)
    A, B = handeye_motions(G, C, pairs="all")
    max_rot, max_trans = noise_bounds(sr, st, 6.0)
    for refine in (False, True):
        rot, trans = transform_errors(solve_axxb(A, B, method=method, refine=refine), X)
        assert rot < max_rot and trans < max_trans, (refine, rot, trans)


@pytest.mark.parametrize("method", AXYB_METHODS)
def test_axyb_noisy_every_method_within_noise_bound(method):
    sr, st = 0.1, 0.1
    rng = np.random.default_rng(21)
    cam2gripper, target2base, G, C = eye_in_hand_cell(rng, sigma_rot_deg=sr, sigma_trans_mm=st)
    max_rot, max_trans = noise_bounds(sr, st, 6.0)
    for refine in (False, True):
        X, Y = solve_axyb(C, invert_transform(G), method=method, refine=refine)
        for est, true in ((X, invert_transform(target2base)),
                          (Y, invert_transform(cam2gripper))):
            rot, trans = transform_errors(est, true)
            assert rot < max_rot and trans < max_trans, (refine, rot, trans)


@pytest.mark.parametrize("method", ["park", "horaud", "andreff", "daniilidis"])
def test_axxb_closed_forms_equal_cv2_on_noisy_data(method):
    rng = np.random.default_rng(30)
    _, _, G, C = eye_in_hand_cell(rng, sigma_rot_deg=0.3, sigma_trans_mm=0.3)
    # cv2 forms the motions over all pairs i < j of the absolute poses
    ours = solve_axxb(*handeye_motions(G, C, pairs="all"), method=method, refine=False)
    rot, trans = transform_errors(ours, cv2_handeye(G, C, method))
    assert rot < 1e-9 and trans < 1e-7


def test_axxb_tsai_matches_cv2_exactly_without_noise_and_closely_with_noise():
    rng = np.random.default_rng(31)
    _, _, G, C = eye_in_hand_cell(rng)
    ours = solve_axxb(*handeye_motions(G, C, pairs="all"), method="tsai", refine=False)
    rot, trans = transform_errors(ours, cv2_handeye(G, C, "tsai"))
    assert rot < 1e-9 and trans < 1e-7
    # with noise OpenCV 5's Tsai differs slightly from the textbook least squares implemented
    # here (same equations 12-15 of Tsai & Lenz); the difference stays well inside the noise
    sr, st = 0.2, 0.2
    _, _, G, C = eye_in_hand_cell(rng, sigma_rot_deg=sr, sigma_trans_mm=st)
    ours = solve_axxb(*handeye_motions(G, C, pairs="all"), method="tsai", refine=False)
    rot, trans = transform_errors(ours, cv2_handeye(G, C, "tsai"))
    max_rot, max_trans = noise_bounds(sr, st, 1.0)
    assert rot < max_rot and trans < max_trans


@pytest.mark.parametrize("method", AXYB_METHODS)
def test_axyb_closed_forms_equal_cv2_on_noisy_data(method):
    rng = np.random.default_rng(32)
    _, _, G, C = eye_in_hand_cell(rng, sigma_rot_deg=0.3, sigma_trans_mm=0.3)
    base2gripper = invert_transform(G)
    X, Y = solve_axyb(C, base2gripper, method=method, refine=False)
    X_cv, Y_cv = cv2_robot_world(C, base2gripper, method)
    for ours, theirs in ((X, X_cv), (Y, Y_cv)):
        rot, trans = transform_errors(ours, theirs)
        assert rot < 1e-9 and trans < 1e-7


# --------------------------------------------------------------------------------------------
# the refinement over Monte Carlo
def test_refinement_never_worse_than_its_start_on_average():
    sr, st = 0.3, 0.3
    rng = np.random.default_rng(40)
    errors = {m: [] for m in AXXB_METHODS + AXYB_METHODS + ("refined", "refined_axyb")}
    for _ in range(25):
        X, target2base, G, C = eye_in_hand_cell(rng, sigma_rot_deg=sr, sigma_trans_mm=st)
        A, B = handeye_motions(G, C, pairs="consecutive")
        for m in AXXB_METHODS:
            errors[m].append(transform_errors(solve_axxb(A, B, method=m, refine=False), X))
        errors["refined"].append(transform_errors(solve_axxb(A, B), X))
        base2gripper = invert_transform(G)
        Y_true = invert_transform(X)
        for m in AXYB_METHODS:
            errors[m].append(transform_errors(
                solve_axyb(C, base2gripper, method=m, refine=False)[1], Y_true))
        errors["refined_axyb"].append(transform_errors(solve_axyb(C, base2gripper)[1], Y_true))
    def not_worse(refined, start):
        # paired over the trials: the mean increase of the error must not exceed two standard
        # errors of the mean difference (Monte Carlo noise), for rotation and translation
        d = np.array(errors[refined]) - np.array(errors[start])
        bound = 2.0 * d.std(axis=0, ddof=1) / np.sqrt(d.shape[0])
        return np.all(d.mean(axis=0) <= bound), d.mean(axis=0), bound

    for m in AXXB_METHODS:
        ok, mean_diff, bound = not_worse("refined", m)
        assert ok, (m, mean_diff, bound)
    for m in AXYB_METHODS:
        ok, mean_diff, bound = not_worse("refined_axyb", m)
        assert ok, (m, mean_diff, bound)
    # and on average the refinement is strictly better than the average closed form
    classical = np.mean([np.mean(errors[m], axis=0) for m in AXXB_METHODS], axis=0)
    assert np.all(np.mean(errors["refined"], axis=0) < classical)


def test_refined_result_is_independent_of_the_closed_form_start():
    rng = np.random.default_rng(41)
    _, _, G, C = eye_in_hand_cell(rng, sigma_rot_deg=0.5, sigma_trans_mm=0.5)
    A, B = handeye_motions(G, C, pairs="consecutive")
    refined = [solve_axxb(A, B, method=m) for m in AXXB_METHODS]
    for X in refined[1:]:
        rot, trans = transform_errors(X, refined[0])
        assert rot < 1e-7 and trans < 1e-5


def test_axyb_covariance_is_consistent_with_the_errors():
    # absolute poses are independent, so the linearised covariance should predict the error:
    # the mean normalised squared error over Monte Carlo is ~12 (χ² with 12 dof)
    rng = np.random.default_rng(42)
    nees = []
    for _ in range(40):
        cam2gripper, target2base, G, C = eye_in_hand_cell(rng, sigma_rot_deg=0.1,
                                                          sigma_trans_mm=0.1)
        X, Y, info = solve_axyb(C, invert_transform(G), return_info=True)
        delta = np.concatenate([log_pose(invert_transform(target2base), X),
                                log_pose(invert_transform(cam2gripper), Y)])
        nees.append(delta @ np.linalg.solve(info["covariance"], delta))
    # mean of 40 χ²(12) draws: 12 ± 0.8 (1σ); allow model mismatch of ±35 %
    assert 12 * 0.65 < np.mean(nees) < 12 * 1.35


def test_given_noise_model_sets_the_weighting_and_chi2():
    rng = np.random.default_rng(43)
    sr, st = 0.2, 0.2
    _, _, G, C = eye_in_hand_cell(rng, n=20, sigma_rot_deg=sr, sigma_trans_mm=st)
    A, B = handeye_motions(G, C)
    X_est, info_est = solve_axxb(A, B, return_info=True)
    t = info_est["noise_translation_mm"]
    model = ((info_est["noise_rotation_deg_A"], t), (info_est["noise_rotation_deg_B"], t))
    X, info = solve_axxb(A, B, return_info=True, sigma=model)
    # the same noise model as the estimated one: the same optimum, χ²_red ≈ 1
    rot, trans = transform_errors(X, X_est)
    assert rot < 1e-6 and trans < 1e-4
    assert 0.8 < info["chi2_reduced"] < 1.25
    # a noise model 10× too small shows up as a large χ²_red
    _, info_bad = solve_axxb(A, B, return_info=True,
                             sigma=(model[0][0] / 10, model[0][1] / 10))
    assert info_bad["chi2_reduced"] > 20


def test_noise_side_matching_the_data_beats_the_other_on_average():
    # A = world2cam measured (noise on the left), B = base2gripper = inverse of a noisy
    # controller pose (noise on the right): the matching model should be more accurate
    rng = np.random.default_rng(44)
    errors = {("left", "right"): [], ("right", "left"): []}
    for _ in range(12):
        cam2gripper, _, G, C = eye_in_hand_cell(rng, sigma_rot_deg=0.2, sigma_trans_mm=0.2)
        for side in errors:
            Y = solve_axyb(C, invert_transform(G), noise_side=side)[1]
            errors[side].append(transform_errors(Y, invert_transform(cam2gripper)))
    good = np.mean(errors[("left", "right")], axis=0)
    bad = np.mean(errors[("right", "left")], axis=0)
    assert np.all(good < bad), (good, bad)


# --------------------------------------------------------------------------------------------
# robust option: 20 % gross outliers
def corrupt(T, idx, rng):
    out = T.copy()
    for k in idx:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        bad = transform_from(matrix_from_rotvec(axis * np.radians(rng.uniform(5.0, 30.0))),
                             rng.normal(scale=80.0, size=3))
        out[k] = bad @ out[k]
    return out


def test_axxb_robust_survives_20_percent_outliers():
    sr, st = 0.1, 0.1
    rng = np.random.default_rng(50)
    X, _, G, C = eye_in_hand_cell(rng, n=31, sigma_rot_deg=sr, sigma_trans_mm=st)
    A, B = handeye_motions(G, C)  # 30 motions
    bad = rng.choice(30, size=6, replace=False)
    B_bad = corrupt(B, bad, rng)
    X_rob, info = solve_axxb(A, B_bad, robust=True, return_info=True)
    max_rot, max_trans = noise_bounds(sr, st, 6.0)
    rot, trans = transform_errors(X_rob, X)
    assert rot < max_rot and trans < max_trans
    expected = np.ones(30, bool)
    expected[bad] = False
    assert np.array_equal(info["inliers"], expected)
    # without the robust option the outliers do matter
    rot_plain, trans_plain = transform_errors(solve_axxb(A, B_bad), X)
    assert rot_plain > 3 * rot or trans_plain > 3 * trans
    # and robust on clean data keeps (almost) everything and the same answer
    X_clean, info_clean = solve_axxb(A, B, robust=True, return_info=True)
    assert info_clean["n_inliers"] >= 29
    assert transform_errors(X_clean, X)[0] < max_rot


def test_axyb_robust_survives_20_percent_outliers():
    sr, st = 0.1, 0.1
    rng = np.random.default_rng(51)
    cam2gripper, target2base, G, C = eye_in_hand_cell(rng, n=25, sigma_rot_deg=sr,
                                                      sigma_trans_mm=st)
    bad = rng.choice(25, size=5, replace=False)
    C_bad = corrupt(C, bad, rng)
    base2gripper = invert_transform(G)
    X, Y, info = solve_axyb(C_bad, base2gripper, robust=True, return_info=True,
                            rng=np.random.default_rng(0))
    max_rot, max_trans = noise_bounds(sr, st, 6.0)
    for est, true in ((X, invert_transform(target2base)), (Y, invert_transform(cam2gripper))):
        rot, trans = transform_errors(est, true)
        assert rot < max_rot and trans < max_trans
    expected = np.ones(25, bool)
    expected[bad] = False
    assert np.array_equal(info["inliers"], expected)
    Y_plain = solve_axyb(C_bad, base2gripper)[1]
    assert transform_errors(Y_plain, invert_transform(cam2gripper))[0] > 3 * max_rot / 6


def test_zero_weight_excludes_a_motion():
    rng = np.random.default_rng(52)
    X, _, G, C = eye_in_hand_cell(rng, n=10)
    A, B = handeye_motions(G, C)
    B_bad = corrupt(B, [3], rng)
    w = np.ones(len(A))
    w[3] = 0.0
    for method in AXXB_METHODS:
        rot, trans = transform_errors(solve_axxb(A, B_bad, method=method, weights=w), X)
        assert rot < 1e-8 and trans < 1e-7


# --------------------------------------------------------------------------------------------
# degenerate motion: raise, never an identity
def test_axxb_pure_translations_raise():
    rng = np.random.default_rng(60)
    X = random_transform(rng)
    A = np.array([transform_from(np.eye(3), rng.normal(scale=100, size=3)) for _ in range(6)])
    B = invert_transform(X)[None] @ A @ X[None]
    with pytest.raises(DegenerateError, match="pure translations"):
        solve_axxb(A, B)


def test_axxb_single_axis_raises():
    rng = np.random.default_rng(61)
    X = random_transform(rng)
    axis = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    A = np.array([transform_from(matrix_from_rotvec(axis * np.radians(a)),
                                 rng.normal(scale=100, size=3)) for a in (10, -25, 40, 60)])
    B = invert_transform(X)[None] @ A @ X[None]
    with pytest.raises(DegenerateError, match="all about one axis.*second axis"):
        solve_axxb(A, B)
    with pytest.raises(DegenerateError, match="one axis"):
        solve_axxb(A, B, robust=True)


def test_axxb_too_few_motions_raise():
    rng = np.random.default_rng(62)
    _, _, G, C = eye_in_hand_cell(rng, n=2)
    A, B = handeye_motions(G, C)
    with pytest.raises(DegenerateError, match="at least 2"):
        solve_axxb(A, B)


def test_axyb_degenerate_inputs_raise():
    rng = np.random.default_rng(63)
    _, _, G, C = eye_in_hand_cell(rng, n=6)
    with pytest.raises(DegenerateError, match="at least 3"):
        solve_axyb(C[:2], invert_transform(G[:2]))
    R = random_rotation(rng)
    same_rotation = np.array([transform_from(R, rng.normal(scale=100, size=3))
                              for _ in range(6)])
    with pytest.raises(DegenerateError, match="pure translations"):
        solve_axyb(same_rotation, same_rotation)
    axis = np.array([0.0, 0.0, 1.0])
    one_axis = np.array([transform_from(R @ matrix_from_rotvec(axis * np.radians(a)),
                                        rng.normal(scale=100, size=3)) for a in (0, 20, 45, 70)])
    with pytest.raises(DegenerateError, match="one axis"):
        solve_axyb(one_axis, one_axis)


# --------------------------------------------------------------------------------------------
# input validation
def test_invalid_inputs_raise_input_error():
    rng = np.random.default_rng(70)
    _, _, G, C = eye_in_hand_cell(rng, n=6)
    A, B = handeye_motions(G, C)
    with pytest.raises(InputError, match=r"expected \(N, 4, 4\)"):
        solve_axxb(A[:, :3, :], B)
    scaled = A.copy()
    scaled[2, :3, :3] *= 1.01
    with pytest.raises(InputError, match=r"A\[2\] rotation part is not a proper rotation"):
        solve_axxb(scaled, B)
    mirrored = B.copy()
    mirrored[1, :3, 0] *= -1.0
    with pytest.raises(InputError, match=r"B\[1\].*det"):
        solve_axxb(A, mirrored)
    nan = A.copy()
    nan[0, 0, 3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        solve_axxb(nan, B)
    with pytest.raises(InputError, match="expected one B per A"):
        solve_axxb(A, B[:-1])
    with pytest.raises(InputError, match="method 'foo'"):
        solve_axxb(A, B, method="foo")
    with pytest.raises(InputError, match="method 'park'"):
        solve_axyb(C, invert_transform(G), method="park")
    with pytest.raises(InputError, match="weights"):
        solve_axxb(A, B, weights=-np.ones(len(A)))
    with pytest.raises(InputError, match="sigma"):
        solve_axxb(A, B, sigma=(0.1,))
    with pytest.raises(InputError, match="noise_side"):
        solve_axxb(A, B, noise_side=("left", "up"))
    bad_row = A.copy()
    bad_row[0, 3, 0] = 1.0
    with pytest.raises(InputError, match="last row"):
        solve_axxb(bad_row, B)


def test_six_decimal_rotations_are_accepted_and_projected():
    rng = np.random.default_rng(71)
    X, _, G, C = eye_in_hand_cell(rng)
    A, B = handeye_motions(np.round(G, 6), np.round(C, 6))
    rot, trans = transform_errors(solve_axxb(A, B), X)
    assert rot < 1e-3 and trans < 0.05


# --------------------------------------------------------------------------------------------
# conventions
def test_relative_motions_map_a_fixed_point_between_poses():
    rng = np.random.default_rng(80)
    poses = np.array([random_transform(rng, 200.0) for _ in range(5)])  # moving2fixed
    p_fixed = rng.normal(scale=100.0, size=3)
    p_moving = [(invert_transform(P) @ np.append(p_fixed, 1.0))[:3] for P in poses]
    motions, pairs = relative_motions(poses, "all", return_pairs=True)
    assert motions.shape == (10, 4, 4) and pairs.shape == (10, 2)
    fixed2moving = relative_motions(invert_transform(poses), "all", direction="fixed2moving")
    np.testing.assert_allclose(fixed2moving, motions, atol=1e-9)
    for M, (i, j) in zip(motions, pairs):
        np.testing.assert_allclose((M @ np.append(p_moving[i], 1.0))[:3], p_moving[j],
                                   atol=1e-9)
    consecutive = relative_motions(poses)
    np.testing.assert_array_equal(relative_motions(poses, return_pairs=True)[1],
                                  [[0, 1], [1, 2], [2, 3], [3, 4]])
    np.testing.assert_allclose(consecutive[2], invert_transform(poses[3]) @ poses[2])
    explicit = relative_motions(poses, np.array([[4, 0]]))
    np.testing.assert_allclose(explicit[0], invert_transform(poses[0]) @ poses[4])
    with pytest.raises(InputError, match="pairs"):
        relative_motions(poses, "every")
    with pytest.raises(InputError, match="pose 7"):
        relative_motions(poses, np.array([[0, 7]]))


def test_eye_to_hand_gives_cam2base():
    # camera fixed in the cell, target on the gripper: pass base2gripper as "gripper2base"
    rng = np.random.default_rng(81)
    cam2base = transform_from(random_rotation(rng), [900.0, 100.0, 600.0])
    target2gripper = random_transform(rng, 60.0)
    gripper2base = np.array([
        transform_from(random_rotation(rng, np.radians(40)),
                       rng.normal(scale=150, size=3) + [500, 0, 400]) for _ in range(12)])
    target2cam = invert_transform(cam2base)[None] @ gripper2base @ target2gripper[None]
    A, B = handeye_motions(invert_transform(gripper2base), target2cam)
    rot, trans = transform_errors(solve_axxb(A, B), cam2base)
    assert rot < 1e-8 and trans < 1e-7


def test_dual_robot_poses_give_tbase2vbase_and_cam2vflange():
    rng = np.random.default_rng(82)
    tbase2vbase = transform_from(random_rotation(rng), [1500.0, 200.0, 0.0])
    cam2vflange = random_transform(rng, 100.0)
    vflange2vbase = np.array([transform_from(random_rotation(rng, np.radians(35)),
                                             rng.normal(scale=120, size=3) + [600, 0, 800])
                              for _ in range(8)])
    tflange2tbase = np.array([transform_from(random_rotation(rng, np.radians(35)),
                                             rng.normal(scale=120, size=3) + [700, 0, 600])
                              for _ in range(8)])
    # the paper's chain: cam2vflange = vbase2vflange @ tbase2vbase @ tflange2tbase @ cam2tflange
    cam2tflange = (invert_transform(tflange2tbase) @ invert_transform(tbase2vbase)[None]
                   @ vflange2vbase @ cam2vflange[None])
    A, B = dual_robot_poses(vflange2vbase, tflange2tbase, invert_transform(cam2tflange))
    X, Y = solve_axyb(A, B)
    for est, true in ((X, tbase2vbase), (Y, cam2vflange)):
        rot, trans = transform_errors(est, true)
        assert rot < 1e-8 and trans < 1e-7


def test_info_reports_residuals_covariance_and_inliers():
    sr, st = 0.2, 0.2
    rng = np.random.default_rng(83)
    _, _, G, C = eye_in_hand_cell(rng, n=20, sigma_rot_deg=sr, sigma_trans_mm=st)
    A, B = handeye_motions(G, C)
    X, info = solve_axxb(A, B, method="daniilidis", return_info=True)
    assert info["method"] == "daniilidis+refine"
    assert info["inliers"].shape == (19,) and info["inliers"].all()
    assert info["residual_rotation_deg"].shape == (19,)
    assert info["covariance"].shape == (6, 6)
    np.testing.assert_allclose(info["covariance"], info["covariance"].T)
    assert np.all(np.linalg.eigvalsh(info["covariance"]) > 0)
    # a relative motion combines 4 noisy poses: rotation residual ≈ 2σ per axis
    total = np.hypot(info["noise_rotation_deg_A"], info["noise_rotation_deg_B"])
    assert 0.5 * 2 * sr < total < 2.0 * 2 * sr
    assert info["std_X"]["rotation_deg"] > 0
    _, _, info_y = solve_axyb(C, invert_transform(G), return_info=True)
    assert info_y["covariance"].shape == (12, 12)
    assert {"std_X", "std_Y", "residual_rms_deg", "residual_rms_mm"} <= set(info_y)
    X0, info0 = solve_axxb(A, B, refine=False, return_info=True)
    assert info0["method"] == "park" and "covariance" not in info0


# --------------------------------------------------------------------------------------------
# internals worth pinning: the analytic Jacobians against finite differences
def numeric_jacobian(fun, n_params, h=1e-6):
    base = fun(np.zeros(n_params))
    cols = [(fun(e * h) - fun(-e * h)) / (2 * h) for e in np.eye(n_params)]
    return base, np.stack(cols, axis=-1)


def test_analytic_jacobians_match_finite_differences():
    rng = np.random.default_rng(90)
    _, _, G, C = eye_in_hand_cell(rng, n=6, sigma_rot_deg=2.0, sigma_trans_mm=2.0)
    A, B = handeye_motions(G, C)
    X = random_transform(rng, 50.0)  # far from the solution: non-zero residuals

    def f_axxb(d):
        rot, trans = he.axxb_residuals(A, B, exp_pose(d) @ X)
        return np.concatenate([rot, trans], axis=1)
    r0, J_num = numeric_jacobian(f_axxb, 6)
    J = he._axxb_jacobian(A, B, X, r0[:, :3])
    np.testing.assert_allclose(J, J_num, atol=1e-5 * np.abs(J_num).max())

    Aw, Bw = C, invert_transform(G)
    Y = random_transform(rng, 50.0)

    def f_axyb(d):
        rot, trans = he.axyb_residuals(Aw, Bw, exp_pose(d[:6]) @ X, exp_pose(d[6:]) @ Y)
        return np.concatenate([rot, trans], axis=1)
    r0, J_num = numeric_jacobian(f_axyb, 12)
    J = he._axyb_jacobian(Aw, Bw, X, Y, r0[:, :3])
    np.testing.assert_allclose(J, J_num, atol=1e-5 * np.abs(J_num).max())


# --------------------------------------------------------------------------------------------
# noise_side="auto": the data choose where the pose noise enters
def perturb_right(T, sigma_rot_deg, sigma_trans_mm, rng):
    """Right-perturb each transform (noise in its source frame: a target pose from an image
    turns about the target, not about the camera)."""
    out = np.empty_like(np.asarray(T))
    for k in range(len(T)):
        delta = np.concatenate([rng.normal(scale=np.radians(sigma_rot_deg), size=3),
                                rng.normal(scale=sigma_trans_mm, size=3)])
        out[k] = T[k] @ exp_pose(delta)
    return out


@pytest.mark.parametrize("camera_side", ["left", "right"])
def test_auto_noise_side_finds_where_the_camera_noise_enters(camera_side):
    rng = np.random.default_rng(45)
    chosen, errors = [], {"auto": [], "matching": [], "other": []}
    other_side = "right" if camera_side == "left" else "left"
    for _ in range(8):
        cam2gripper, _, G, C = eye_in_hand_cell(rng, n=20)
        G = perturb(G, 0.05, 0.05, rng)          # controller: noise in the base frame
        C = (perturb(C, 0.3, 0.3, rng) if camera_side == "left"
             else perturb_right(C, 0.3, 0.3, rng))
        truth = invert_transform(cam2gripper)
        _, Y, info = solve_axyb(C, invert_transform(G), return_info=True)
        chosen.append(info["noise_side"][0])
        assert set(info["noise_side_log_likelihood"]) == {"left/right", "right/right",
                                                           "left/left", "right/left"}
        errors["auto"].append(transform_errors(Y, truth))
        errors["matching"].append(transform_errors(
            solve_axyb(C, invert_transform(G), noise_side=(camera_side, "right"))[1], truth))
        errors["other"].append(transform_errors(
            solve_axyb(C, invert_transform(G), noise_side=(other_side, "right"))[1], truth))
    assert chosen.count(camera_side) >= 7, chosen
    mean = {k: np.mean(v, axis=0) for k, v in errors.items()}
    # the robot's side is nearly unidentifiable at 1/6 of the camera's noise, so "auto" may
    # take either there (measured on three seeds: 1.00–1.08× the matching side's errors); the
    # wrong camera side costs 2–5× (measured 0.2–0.5×)
    assert np.all(mean["auto"] <= 1.15 * mean["matching"]), mean
    assert np.all(mean["auto"] < 0.6 * mean["other"]), mean


def test_auto_noise_side_without_refinement_is_the_closed_form():
    rng = np.random.default_rng(46)
    _, _, G, C = eye_in_hand_cell(rng, sigma_rot_deg=0.1, sigma_trans_mm=0.1)
    X, Y = solve_axyb(C, invert_transform(G), refine=False)
    X2, Y2 = solve_axyb(C, invert_transform(G), refine=False, noise_side=("right", "left"))
    assert np.allclose(X, X2) and np.allclose(Y, Y2)
    # a fixed side reports itself; "auto" is also accepted by solve_axxb
    info = solve_axyb(C, invert_transform(G), noise_side=("right", "left"), return_info=True)[2]
    assert info["noise_side"] == ("right", "left") and np.isfinite(info["log_likelihood"])
    A, B = handeye_motions(G, C)
    info = solve_axxb(A, B, noise_side="auto", return_info=True)[1]
    assert info["noise_side"] in he.NOISE_SIDES


def test_auto_noise_side_on_tabbs_real_data_moves_towards_the_authors_estimate():
    """Tabb & Ahmad Yousef's Dataset 1 (benchmarks/data/handeye): the target is ≈ 2 m from the
    camera, its pose's rotation error turns it about the target, and the likelihood says so."""
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "benchmarks"))
    try:
        from handeye_accuracy import read_tabb
    finally:
        sys.path.pop(0)
    gripper2base, target2cam, reference = read_tabb()
    _, Y_auto, info = solve_axyb(target2cam, invert_transform(gripper2base), return_info=True)
    _, Y_left = solve_axyb(target2cam, invert_transform(gripper2base),
                           noise_side=("left", "right"))
    assert info["noise_side"][0] == "right"
    lik = info["noise_side_log_likelihood"]
    assert lik["right/left"] > lik["left/right"] + 100
    # the reference is the authors' gripper2cam (the benchmark compares inv(cam2gripper))
    rot_auto, trans_auto = transform_errors(Y_auto, reference)
    rot_left, trans_left = transform_errors(Y_left, reference)
    assert rot_auto < rot_left and trans_auto < trans_left - 5.0


def test_auto_noise_side_is_the_most_likely_side_at_its_own_fit():
    # camera noise about the target, robot noise in the base frame (truth: right/right): the
    # side chosen is within AUTO_SIDE_MARGIN of the best side's likelihood at its own optimum
    rng = np.random.default_rng(47)
    for _ in range(6):
        _, _, G, C = eye_in_hand_cell(rng, n=20)
        G = perturb(G, 0.05, 0.05, rng)
        C = perturb_right(C, 0.3, 0.3, rng)
        _, _, info = solve_axyb(C, invert_transform(G), return_info=True)
        own = {side: solve_axyb(C, invert_transform(G), noise_side=side,
                                return_info=True)[2]["log_likelihood"] for side in he.NOISE_SIDES}
        assert own[info["noise_side"]] >= max(own.values()) - he.AUTO_SIDE_MARGIN, (own, info)
        assert info["noise_side"][0] == "right"


def test_auto_noise_side_keeps_the_first_side_on_exact_data():
    rng = np.random.default_rng(48)
    cam2gripper, _, G, C = eye_in_hand_cell(rng)
    _, Y, info = solve_axyb(C, invert_transform(G), return_info=True)
    assert info["noise_side"] == he.NOISE_SIDES[0]
    assert list(info["noise_side_log_likelihood"]) == ["left/right"]
    rot, trans = transform_errors(Y, invert_transform(cam2gripper))
    assert rot < 1e-8 and trans < 1e-6
