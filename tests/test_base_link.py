"""tbase2vbase from two robots' tracker registrations: truth, and covariance propagation checked
against sampled perturbations and against Monte-Carlo repetitions of the whole pipeline."""

import numpy as np

from flangecal.geometry import transforms as tf
from flangecal.geometry.transforms import adjoint
from flangecal.metrology.base_link import base_link, compose_base_link
from flangecal.metrology.registration import estimate_base2tracker
from flangecal.robots.kinematics import read_kinematics
from flangecal.sim.tracker import dual_robot_cell, simulate_sweeps

MODEL = read_kinematics("abb_irb1400")


def test_adjoint_identity():
    rng = np.random.default_rng(0)
    T = tf.random_transform(rng, 500)
    # exp_pose is first-order exact (translation not coupled to rotation), so compare the
    # conjugated perturbation to first order.
    xi = rng.normal(size=6) * 1e-6
    conj = tf.log_pose(T @ tf.exp_pose(xi) @ tf.invert_transform(T), np.eye(4))
    np.testing.assert_allclose(conj, adjoint(T) @ xi, rtol=0, atol=1e-5 * np.abs(conj).max())


def test_covariance_propagation_matches_sampling():
    rng = np.random.default_rng(1)
    Tt, Tv = tf.random_transform(rng, 2000), tf.random_transform(rng, 2000)
    A = rng.normal(size=(6, 6)) * np.r_[[1e-4] * 3, [0.05] * 3][:, None]
    B = rng.normal(size=(6, 6)) * np.r_[[2e-4] * 3, [0.03] * 3][:, None]
    cov_t, cov_v = A @ A.T, B @ B.T
    X, cov = compose_base_link(Tt, cov_t, Tv, cov_v)
    np.testing.assert_allclose(X, tf.invert_transform(Tv) @ Tt, atol=1e-12)
    Lt, Lv = np.linalg.cholesky(cov_t), np.linalg.cholesky(cov_v)
    samples = []
    for _ in range(2500):
        Tt_s = tf.exp_pose(Lt @ rng.normal(size=6)) @ Tt
        Tv_s = tf.exp_pose(Lv @ rng.normal(size=6)) @ Tv
        samples.append(tf.log_pose(tf.invert_transform(Tv_s) @ Tt_s, X))
    emp = np.cov(np.array(samples).T)
    sd = np.sqrt(np.diag(cov))
    np.testing.assert_allclose(emp / np.outer(sd, sd), cov / np.outer(sd, sd), atol=0.08)


def test_two_simulated_robots_give_tbase2vbase():
    rng = np.random.default_rng(2)
    cell = dual_robot_cell(rng)
    truth = tf.invert_transform(cell["vbase2tracker"]) @ cell["tbase2tracker"]
    errs, nees = [], []
    for _ in range(12):
        t = estimate_base2tracker(simulate_sweeps(rng, MODEL, cell["tbase2tracker"],
                                                  cell["smr_target"], cell["home_q"]), MODEL)
        v = estimate_base2tracker(simulate_sweeps(rng, MODEL, cell["vbase2tracker"],
                                                  cell["smr_vision"], cell["home_q"]), MODEL)
        link = base_link(t, v)
        errs.append(tf.transform_errors(link.tbase2vbase, truth))
        e = tf.log_pose(truth, link.tbase2vbase)
        nees.append(e @ np.linalg.solve(link.cov, e))
    errs = np.array(errs)
    assert errs[:, 0].max() < 0.008 and errs[:, 1].max() < 0.2
    assert 3.0 < np.mean(nees) < 9.5  # ≈ 6 for a consistent covariance
    doc = link.to_document()
    assert doc["format"] == "flangecal.base_link/1"
    assert {"tbase2vbase", "std", "cov", "target", "vision"} <= set(doc)
    assert doc["target"]["format"] == "flangecal.tracker/1"
