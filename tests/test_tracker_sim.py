"""Tracker simulation: the forward model, the noise levels, and DH errors."""

import numpy as np
import pytest

from flangecal.errors import InputError
from flangecal.geometry import transforms as tf
from flangecal.robots.kinematics import read_kinematics
from flangecal.sim.tracker import dual_robot_cell, simulate_poses, simulate_sweeps

MODEL = read_kinematics("abb_irb1400")
CELL = dual_robot_cell()


def _run(seed, **kw):
    return simulate_sweeps(np.random.default_rng(seed), MODEL, CELL["tbase2tracker"],
                           CELL["smr_target"], CELL["home_q"], **kw)


def test_noise_free_sweeps_follow_the_forward_model():
    d = _run(0, n_points=7, noise=(0.0, 0.0), joint_noise_deg=0.0)
    assert d.q.shape == (21, 6) and d.sweep[0] == "j1" and list(d.joint[::7]) == [1, 3, 4]
    np.testing.assert_allclose(d.q[:7, 0], np.linspace(-40, 40, 7))
    np.testing.assert_allclose(d.q[7:, 0], CELL["home_q"][0])
    expect = tf.transform_points(CELL["tbase2tracker"],
                                 d.flange2base[:, :3, :3] @ CELL["smr_target"]
                                 + d.flange2base[:, :3, 3])
    np.testing.assert_allclose(d.points, expect, atol=1e-9)


def test_noise_levels():
    clean = _run(1, n_points=400, noise=(0.0, 0.0), joint_noise_deg=0.0)
    noisy = _run(1, n_points=400, noise=(0.010, 0.003), joint_noise_deg=0.0)
    dist_m = np.linalg.norm(clean.points, axis=1) / 1000
    z = (noisy.points - clean.points) / (0.010 + 0.003 * dist_m)[:, None]
    assert np.std(z) == pytest.approx(1.0, rel=0.05) and abs(np.mean(z)) < 0.05
    jn = _run(2, n_points=400, noise=(0.0, 0.0), joint_noise_deg=0.001)
    assert np.std(jn.q - clean.q) == pytest.approx(0.001, rel=0.05)


def test_dh_errors_move_the_smr_but_not_the_recorded_poses():
    errors = np.zeros((6, 4))
    errors[2, 1] = 0.5
    a = _run(3, n_points=5, noise=(0.0, 0.0), joint_noise_deg=0.0)
    b = _run(3, n_points=5, noise=(0.0, 0.0), joint_noise_deg=0.0, dh_errors=errors)
    np.testing.assert_allclose(a.flange2base, b.flange2base, atol=1e-12)
    shift = np.linalg.norm(a.points - b.points, axis=1)
    assert 0.1 < shift.max() <= 0.5 + 1e-9


def test_general_poses_and_bad_joint():
    q = np.zeros((4, 6))
    d = simulate_poses(np.random.default_rng(4), MODEL, CELL["tbase2tracker"],
                       CELL["smr_target"], q)
    assert list(d.joint) == [0] * 4
    with pytest.raises(InputError, match="sweep joint 7"):
        _run(5, sweeps={7: (0.0, 10.0)})
