"""The simulated cell: reachable robot configurations, the paper's layout, noise, tracker sweeps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flangecal.errors import InputError
from flangecal.geometry.transforms import (
    angle_between_deg,
    invert_transform,
    log_pose,
    rotation_angle_deg,
    transform_points,
)
from flangecal.robots.kinematics import read_kinematics
from flangecal.sim.cell import IRB1400_LIMITS_DEG, ReadingNoise, simulate_cell, solve_ik


@pytest.fixture(scope="module")
def paper_cell():
    return simulate_cell(np.random.default_rng(11), "paper", render=False, seed=11)


@pytest.fixture(scope="module")
def free_cell():
    return simulate_cell(np.random.default_rng(12), "free", render=False, seed=12)


def _check_reachable_and_consistent(cell):
    kin = read_kinematics("abb_irb1400")  # independent instance of the controller model
    for s in cell.shots:
        for q in (s.q_target_deg, s.q_vision_deg):
            assert np.all(q >= IRB1400_LIMITS_DEG[:, 0]) and np.all(q <= IRB1400_LIMITS_DEG[:, 1])
        np.testing.assert_allclose(kin.flange2base(s.q_target_deg), s.tflange2tbase, atol=1e-9)
        np.testing.assert_allclose(kin.flange2base(s.q_vision_deg), s.vflange2vbase, atol=1e-9)
        # eq. (1) closes with the true poses: cam2vflange = vbase2vflange tbase2vbase tflange2tbase cam2tflange
        closed = (invert_transform(s.vflange2vbase) @ cell.tbase2vbase @ s.tflange2tbase
                  @ invert_transform(s.tflange2cam))
        np.testing.assert_allclose(closed, cell.cam2vflange, atol=1e-9)
        # the flange faces the camera, in front of it
        assert s.tflange2cam[2, 3] > 200 and s.tflange2cam[2, 2] < -0.3


def test_paper_layout(paper_cell):
    cell = paper_cell
    _check_reachable_and_consistent(cell)
    cal = [s for s in cell.shots if s.role == "calibrate"]
    val = [s for s in cell.shots if s.role == "validate"]
    assert len(cal) == 5 and len(val) == 2 and cell.estimate_tbase2vbase is False
    # vision robot still
    for s in cell.shots:
        np.testing.assert_array_equal(s.q_vision_deg, cell.shots[0].q_vision_deg)
    # five coplanar faces: same normal, centres in one plane
    normals = np.array([s.tflange2cam[:3, 2] for s in cal])
    centres = np.array([s.tflange2cam[:3, 3] for s in cal])
    assert max(angle_between_deg(n, normals[0]) for n in normals) < 1e-6
    assert np.ptp(centres @ normals[0]) < 1e-6
    # the central shot is about 360 mm away, all within 300–450 mm
    assert abs(np.linalg.norm(centres[0]) - 360.0) < 5.0
    assert np.all((np.linalg.norm(centres, axis=1) > 300) & (np.linalg.norm(centres, axis=1) < 450))
    # Fig. 7: one near the image centre, the other four in the four image quadrants
    px = cell.camera.project(centres)
    c = cell.camera.K[:2, 2]
    assert np.linalg.norm(px[0] - c) < 40
    quadrants = {(bool(p[0] > c[0]), bool(p[1] > c[1])) for p in px[1:]}
    assert len(quadrants) == 4 and np.all(np.linalg.norm(px[1:] - c, axis=1) > 250)
    # validation normals in the target base tilted 40° and 45° upwards
    elev = [math.degrees(math.asin(s.tflange2tbase[2, 2])) for s in val]
    np.testing.assert_allclose(elev, [40.0, 45.0], atol=1e-6)
    # the mounting is the paper's, perturbed
    assert rotation_angle_deg(cell.cam2vflange[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]]) < 5
    assert np.linalg.norm(cell.cam2vflange[:3, 3] - [60, 1, 104]) < 12
    assert 1700 < np.linalg.norm(cell.tbase2vbase[:3, 3]) < 2100


def test_free_layout(free_cell):
    cell = free_cell
    _check_reachable_and_consistent(cell)
    cal = [s for s in cell.shots if s.role == "calibrate"]
    assert len(cal) == 12 and cell.estimate_tbase2vbase and len(cell.tracker_target) == 90
    cam2vbase = np.array([s.vflange2vbase @ cell.cam2vflange for s in cal])
    # the camera's orientation varies by about ±12° about at least two independent axes
    rel = np.array([log_pose(T, cam2vbase[0])[:3] for T in cam2vbase[1:]])
    sv = np.linalg.svd(rel, compute_uv=False)
    assert math.degrees(sv[1] / math.sqrt(len(rel))) > 3.0
    angles = [rotation_angle_deg(T, cam2vbase[0]) for T in cam2vbase]
    assert 8.0 < max(angles) < 45.0
    # the target robot moves too
    assert np.ptp([s.q_target_deg for s in cal], axis=0).max() > 10


def test_reading_noise_statistics():
    noise = ReadingNoise(pose_rot_deg=0.01, pose_trans_mm=0.05)
    cell = simulate_cell(np.random.default_rng(3), "free", render=False, noise=noise,
                         n_calibrate=30, n_validate=0)
    deltas = np.array([log_pose(s.tflange2tbase_reading, s.tflange2tbase) for s in cell.shots]
                      + [log_pose(s.vflange2vbase_reading, s.vflange2vbase) for s in cell.shots])
    rot_sigma = np.degrees(deltas[:, :3].std())
    trans_sigma = deltas[:, 3:].std()
    # 180 samples each: the sample σ is within ±20 % of the truth with overwhelming probability
    assert 0.8 * noise.pose_rot_deg < rot_sigma < 1.2 * noise.pose_rot_deg
    assert 0.8 * noise.pose_trans_mm < trans_sigma < 1.2 * noise.pose_trans_mm
    # unbiased: the mean translation error is within 4 standard errors of zero
    assert np.abs(deltas[:, 3:].mean(axis=0)).max() < 4 * noise.pose_trans_mm / math.sqrt(len(deltas))


def test_reading_noise_in_the_flange_frame():
    noise = ReadingNoise(pose_rot_deg=0.01, pose_trans_mm=0.05, pose_frame="flange")
    cell = simulate_cell(np.random.default_rng(4), "free", render=False, noise=noise,
                         n_calibrate=30, n_validate=0)
    # inv(true) @ reading = exp(δ) in the flange frame: its translation is δ_t itself, not
    # enlarged by the rotation acting about the base origin ≈ 1 m away
    deltas = np.array([log_pose(invert_transform(s.tflange2tbase) @ s.tflange2tbase_reading,
                                np.eye(4)) for s in cell.shots])
    assert 0.8 * noise.pose_trans_mm < deltas[:, 3:].std() < 1.2 * noise.pose_trans_mm
    assert 0.8 * noise.pose_rot_deg < np.degrees(deltas[:, :3].std()) < 1.2 * noise.pose_rot_deg
    with pytest.raises(InputError, match="pose_frame"):
        ReadingNoise(pose_frame="tool")


def test_tracker_sweeps_measure_the_smr(paper_cell):
    cell = paper_cell
    kin = read_kinematics("abb_irb1400")
    for data, base2tracker, smr in ((cell.tracker_target, cell.tbase2tracker, cell.smr_in_tflange),
                                    (cell.tracker_vision, cell.vbase2tracker, cell.smr_in_vflange)):
        assert {j for _, j, _ in data.sweeps()} == {1, 3, 4}
        pred = np.array([transform_points(base2tracker @ kin.flange2base(q), smr)[0] for q in data.q])
        err = np.linalg.norm(pred - data.points, axis=1)
        # tracker noise ≈ 17 µm per axis at 2.3 m plus 0.0005° joint noise at ≈ 1 m lever arms
        assert np.median(err) < 0.06 and err.max() < 0.2
        dist = np.linalg.norm(data.points, axis=1)
        assert np.all((dist > 1200) & (dist < 3500))  # the tracker stands ≈ 2 m away


def test_same_rng_same_cell():
    a = simulate_cell(np.random.default_rng(5), "paper", render=False)
    b = simulate_cell(np.random.default_rng(5), "paper", render=False)
    np.testing.assert_array_equal(a.cam2vflange, b.cam2vflange)
    np.testing.assert_array_equal(a.shots[3].tflange2tbase_reading, b.shots[3].tflange2tbase_reading)


def test_ik_reaches_and_refuses():
    kin = read_kinematics("abb_irb1400")
    q_true = np.array([12.0, 5.0, 20.0, -30.0, 45.0, 60.0])
    q = solve_ik(kin, kin.flange2base(q_true), q_true + 4.0)
    np.testing.assert_allclose(kin.flange2base(q), kin.flange2base(q_true), atol=1e-6)
    far = kin.flange2base(q_true)
    far[:3, 3] *= 3.0  # 3× the reach
    assert solve_ik(kin, far, q_true) is None


def test_unknown_preset_is_refused():
    with pytest.raises(InputError, match="preset"):
        simulate_cell(np.random.default_rng(0), "circus", render=False)
