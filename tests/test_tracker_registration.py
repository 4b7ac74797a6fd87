"""base2tracker by the point ML fit and by the paper's single-axis method against simulated
truth; covariance consistency with Monte-Carlo scatter; degenerate inputs."""

import numpy as np
import pytest

from flangecal.errors import DegenerateError
from flangecal.geometry import transforms as tf
from flangecal.metrology.noise import TrackerNoise
from flangecal.metrology.registration import (check_readings, estimate_base2tracker,
                                              point_registration, single_axis)
from flangecal.robots.kinematics import read_kinematics
from flangecal.sim.tracker import dual_robot_cell, simulate_poses, simulate_sweeps

MODEL = read_kinematics("abb_irb1400")
CELL = dual_robot_cell()
TRUTH = CELL["tbase2tracker"]
SMR = CELL["smr_target"]


def _sweeps(rng, **kw):
    return simulate_sweeps(rng, MODEL, TRUTH, SMR, CELL["home_q"], **kw)


def _nees(result, truth, smr):
    err = np.concatenate([tf.log_pose(truth, result.base2tracker), smr - result.smr_in_flange])
    cov = np.block([[result.cov, result.cross_cov], [result.cross_cov.T, result.smr_cov]])
    return err @ np.linalg.solve(cov, err)


def test_points_method_meets_the_acceptance_targets():
    rng = np.random.default_rng(10)
    for n_points in (30, 12):
        r = estimate_base2tracker(_sweeps(rng, n_points=n_points), MODEL, "points")
        rot, trans = tf.transform_errors(r.base2tracker, TRUTH)
        assert rot < 0.006 and trans < 0.15
        assert np.linalg.norm(r.smr_in_flange - SMR) < 0.03
        assert r.method == "points" and len(r.circles) == 3 and not r.warnings
        assert 0.5 < r.chi2_per_dof < 1.6
        # errors within 4σ of the predicted uncertainty
        assert rot < 4 * r.std["rotation_deg"] + 1e-9
        assert trans < 4 * r.std["translation_mm"]


def test_single_axis_meets_its_targets():
    rng = np.random.default_rng(11)
    r = estimate_base2tracker(_sweeps(rng), MODEL, "single-axis")
    rot, trans = tf.transform_errors(r.base2tracker, TRUTH)
    assert r.method == "single-axis"
    assert rot < 0.02 and trans < 0.4
    assert np.linalg.norm(r.smr_in_flange - SMR) < 0.4


def test_noise_free_data_are_recovered_exactly_by_both_methods():
    rng = np.random.default_rng(12)
    data = _sweeps(rng, n_points=10, noise=(1e-9, 0.0), joint_noise_deg=0.0)
    noise = TrackerNoise(1e-6, 0.0, 0.0)
    for method in ("points", "single-axis"):
        r = estimate_base2tracker(data, MODEL, method, noise=noise)
        rot, trans = tf.transform_errors(r.base2tracker, TRUTH)
        assert rot < 1e-7 and trans < 1e-5, method
        np.testing.assert_allclose(r.smr_in_flange, SMR, atol=1e-5)


@pytest.mark.parametrize("method, lo, hi", [("points", 6.3, 12.3), ("single-axis", 5.5, 13.5)])
def test_covariance_is_consistent_with_monte_carlo(method, lo, hi):
    """Mean NEES over the 9 parameters (pose + SMR) must be ≈ 9 for a consistent covariance."""
    rng = np.random.default_rng(13)
    nees = [_nees(estimate_base2tracker(_sweeps(rng, n_points=15), MODEL, method), TRUTH, SMR)
            for _ in range(30)]
    assert lo < np.mean(nees) < hi, np.mean(nees)


def test_points_is_more_accurate_than_single_axis():
    rng = np.random.default_rng(14)
    e = {"points": [], "single-axis": []}
    for _ in range(10):
        data = _sweeps(rng, n_points=15)
        e["points"].append(tf.transform_errors(estimate_base2tracker(data, MODEL).base2tracker,
                                               TRUTH)[1])
        sa = single_axis(data, MODEL, with_covariance=False)
        e["single-axis"].append(tf.transform_errors(sa.base2tracker, TRUTH)[1])
    assert np.median(e["points"]) < 0.7 * np.median(e["single-axis"])


def test_known_smr_is_held_fixed():
    rng = np.random.default_rng(15)
    data = _sweeps(rng, n_points=15)
    free = estimate_base2tracker(data, MODEL)
    fixed = estimate_base2tracker(data, MODEL, smr_in_flange=SMR)
    np.testing.assert_array_equal(fixed.smr_in_flange, SMR)
    assert fixed.smr_fixed and np.all(fixed.smr_cov == 0)
    assert fixed.std["translation_mm"] < free.std["translation_mm"]
    rot, trans = tf.transform_errors(fixed.base2tracker, TRUTH)
    assert trans < 4 * fixed.std["translation_mm"]


def test_flange_pose_readings_without_a_model():
    rng = np.random.default_rng(16)
    data = _sweeps(rng, n_points=20, joint_noise_deg=0.0)
    r = estimate_base2tracker(
        type(data)(data.points, data.sweep, data.joint, None, data.flange2base), None)
    rot, trans = tf.transform_errors(r.base2tracker, TRUTH)
    assert rot < 0.006 and trans < 0.15 and np.linalg.norm(r.smr_in_flange - SMR) < 0.03


def test_general_poses_from_the_closed_form_start():
    rng = np.random.default_rng(17)
    q = rng.uniform([-60, -20, -20, -120, 20, -180], [60, 40, 40, 120, 90, 180], size=(25, 6))
    data = simulate_poses(rng, MODEL, TRUTH, SMR, q)
    r = point_registration(data, MODEL)
    assert r.circles == ()
    rot, trans = tf.transform_errors(r.base2tracker, TRUTH)
    assert rot < 4 * r.std["rotation_deg"] and trans < 4 * r.std["translation_mm"]
    assert np.linalg.norm(r.smr_in_flange - SMR) < 4 * r.std["smr_mm"] + 1e-3


def test_kinematic_errors_show_in_the_residuals():
    rng = np.random.default_rng(18)
    dh_errors = np.zeros((6, 4))
    dh_errors[2, 1] = 0.3   # a2 0.3 mm long
    dh_errors[1, 3] = 0.02  # joint-2 zero offset
    data = _sweeps(rng, dh_errors=dh_errors)
    r = estimate_base2tracker(data, MODEL)
    assert r.chi2_per_dof > 1.5 and any("residuals" in w for w in r.warnings)
    clean = estimate_base2tracker(_sweeps(rng), MODEL)
    assert clean.chi2_per_dof < 1.5 and not clean.warnings


def test_too_few_sweeps_are_named():
    rng = np.random.default_rng(19)
    data = _sweeps(rng, sweeps={1: (-40.0, 80.0)}, n_points=15)
    with pytest.raises(DegenerateError, match="sweep|sweeps") as exc:
        estimate_base2tracker(data, MODEL, "points")
    assert "'j1'" in str(exc.value)
    data = _sweeps(rng, sweeps={1: (-40.0, 80.0), 3: (-30.0, 60.0)}, n_points=15)
    with pytest.raises(DegenerateError, match="too few sweeps") as exc:
        single_axis(data, MODEL)
    assert "'j1'" in str(exc.value) and "'j3'" in str(exc.value)
    with pytest.raises(DegenerateError, match="too few sweeps") as exc:
        estimate_base2tracker(data, MODEL, "points")
    assert "'j1'" in str(exc.value) and "'j3'" in str(exc.value)


def test_too_short_sweep_is_named():
    rng = np.random.default_rng(20)
    data = _sweeps(rng, sweeps={1: (-40.0, 80.0), 3: (0.0, 0.2), 4: (-90.0, 180.0)},
                   n_points=15)
    with pytest.raises(DegenerateError, match="sweep 'j3'"):
        estimate_base2tracker(data, MODEL)


def test_sweeps_recorded_backwards():
    rng = np.random.default_rng(21)
    sweeps = {1: (40.0, -80.0), 3: (30.0, -60.0), 4: (90.0, -180.0)}
    data = _sweeps(rng, sweeps=sweeps, n_points=20)
    for method in ("points", "single-axis"):
        r = estimate_base2tracker(data, MODEL, method)
        rot, trans = tf.transform_errors(r.base2tracker, TRUTH)
        assert rot < 0.02 and trans < 0.4, method


def test_a_gross_error_is_named_in_a_warning():
    rng = np.random.default_rng(22)
    data = _sweeps(rng, n_points=20)
    points = data.points.copy()
    points[25] += [0.0, 0.3, 0.0]
    bad = type(data)(points, data.sweep, data.joint, data.q, data.flange2base)
    r = estimate_base2tracker(bad, MODEL)
    hits = [w for w in r.warnings if "row 26" in w]
    assert len(hits) == 1 and "sweep 'j3'" in hits[0]
    assert not any("row" in w for w in estimate_base2tracker(data, MODEL).warnings)


def test_reading_checks_warn():
    rng = np.random.default_rng(23)
    data = _sweeps(rng, n_points=15)
    assert check_readings(data, MODEL) == []
    q = data.q.copy()
    q[15:30, 1] += np.linspace(0, 0.5, 15)  # joint 2 drifts during the joint-3 sweep
    w = check_readings(type(data)(data.points, data.sweep, data.joint, q, None), MODEL)
    assert len(w) == 1 and "sweep 'j3' (joint 3) also moves q2" in w[0]
    f2b = data.flange2base.copy()
    f2b[:, :3, 3] += [0.0, 0.0, 2.0]        # poses exported with a 2 mm tool
    w = check_readings(type(data)(data.points, data.sweep, data.joint, data.q, f2b), MODEL)
    assert len(w) == 1 and "does not reproduce the f_ flange poses (up to 2 mm" in w[0]
    relabelled = type(data)(data.points, data.sweep, np.where(data.joint == 3, 2, data.joint),
                            data.q, data.flange2base)
    assert "labelled joint 2 but reading q3" in check_readings(relabelled, MODEL)[0]


def test_joint_readings_contradicting_the_flange_poses_are_refused():
    """A file whose joint readings, through the model, and f_ poses disagree by centimetres
    contradicts itself (every joint reading offset by 5°: ~0.1 m): InconsistentDataError
    naming the file's line, unless allowed; a 2 mm tool in the export only warns."""
    from flangecal.errors import InconsistentDataError
    from flangecal.metrology.plausibility import check_readings_agree

    rng = np.random.default_rng(23)
    data = _sweeps(rng, n_points=15)
    check_readings_agree(data, MODEL)
    tool = data.flange2base.copy()
    tool[:, :3, 3] += [0.0, 0.0, 2.0]
    check_readings_agree(type(data)(data.points, data.sweep, data.joint, data.q, tool), MODEL)
    offset = type(data)(data.points, data.sweep, data.joint, data.q + 5.0, data.flange2base)
    with pytest.raises(InconsistentDataError, match=r"disagree by up to .* mm .*\(row \d+\)"):
        check_readings_agree(offset, MODEL)
    check_readings_agree(offset, MODEL, allow_inconsistent=True)
    check_readings_agree(type(data)(data.points, data.sweep, data.joint, data.q, None), MODEL)
