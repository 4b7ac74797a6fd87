"""The joint ML estimate on edge points synthesised from the truth of a simulated cell.

The cells come from :func:`flangecal.sim.cell.simulate_cell` (reachable robot poses, readings
with controller noise); the edge points from :func:`flangecal.calib.joint.synthetic_observation`
(the measurement model's forward direction). No rendering: fast and exact ground truth.
"""

import math

import numpy as np
import pytest

from flangecal.calib.joint import (_Problem, exp_pose_jacobian, joint_estimate,
                                   pose_space_estimate, synthetic_observation)
from flangecal.calib.session import ReadingNoise
from flangecal.geometry.transforms import adjoint
from flangecal.errors import DegenerateError, InputError
from flangecal.geometry.transforms import (exp_pose, invert_transform, log_pose,
                                           matrix_from_rotvec, transform_errors, transform_from)
from flangecal.sim.cell import ReadingNoise as SimNoise
from flangecal.sim.cell import simulate_cell
from flangecal.vision.observation import edge_residuals

SIGMA_PX = 0.1
POSE_COV = np.diag([math.radians(0.02) ** 2] * 3 + [0.1 ** 2] * 3)  # single-image pose scale


def _data(preset, seed, n_cal=None, points_per_px=1.0, delta=0.25):
    rng = np.random.default_rng(seed)
    cell = simulate_cell(rng, preset, render=False, n_calibrate=n_cal, n_validate=0)
    obs, F = [], []
    for s in cell.shots:
        obs.append(synthetic_observation(cell.camera, cell.flange, s.tflange2cam, rng, SIGMA_PX,
                                         delta, points_per_px=points_per_px, image=s.name))
        # a single-image pose (the start of the fit): the truth with noise of its stated size
        F.append(exp_pose(rng.multivariate_normal(np.zeros(6), POSE_COV)) @ s.tflange2cam)
    T = np.stack([s.tflange2tbase_reading for s in cell.shots])
    V = np.stack([s.vflange2vbase_reading for s in cell.shots])
    return cell, obs, np.stack(F), T, V, rng


def _perturbed(rng, poses, sigma6=None, cov=None):
    """``exp_pose(δ_i) @ pose_i`` (N, 4, 4) with δ_i ~ N(0, diag(sigma6²)) or N(0, cov),
    drawn pose by pose: noisy readings or single-image poses."""
    if cov is not None:
        return np.stack([exp_pose(rng.multivariate_normal(np.zeros(6), cov)) @ p for p in poses])
    return np.stack([exp_pose(rng.normal(size=6) * sigma6) @ p for p in poses])


def _mahalanobis2(est, truth, cov):
    e = log_pose(truth, est)  # truth = exp(e) est: the convention's left perturbation
    return float(e @ np.linalg.solve(cov, e))


def test_exp_pose_jacobian_and_adjoint():
    rng = np.random.default_rng(0)
    d = rng.normal(scale=0.3, size=6)
    M = exp_pose(rng.normal(size=6))
    G = exp_pose_jacobian(d)
    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        num = (log_pose(exp_pose(d + e) @ M, exp_pose(d) @ M)
               - log_pose(exp_pose(d - e) @ M, exp_pose(d) @ M)) / (2 * h)
        np.testing.assert_allclose(num, G[:, k], atol=1e-7)
    eps = rng.normal(scale=1e-6, size=6)
    lhs = M @ exp_pose(eps) @ invert_transform(M)
    np.testing.assert_allclose(log_pose(lhs, np.eye(4)), adjoint(M) @ eps, rtol=1e-4, atol=1e-11)


def test_problem_jacobian_and_normal_equations():
    cell, obs, F, T, V, rng = _data("paper", 1, n_cal=3)
    obs, T, V = obs[:3], T[:3], V[:3]
    Y_cov = np.diag([math.radians(0.003) ** 2] * 3 + [0.03 ** 2] * 3)
    prob = _Problem(obs, T, V, cell.cam2vflange, cell.tbase2vbase, "prior", Y_cov,
                    np.full(3, SIGMA_PX), ReadingNoise(), ReadingNoise())
    theta = rng.normal(scale=1e-5, size=prob.n_params)
    J = prob.jacobian(theta).toarray()
    h = 1e-7
    for k in range(prob.n_params):
        e = np.zeros(prob.n_params)
        e[k] = h
        num = (prob.residuals(theta + e) - prob.residuals(theta - e)) / (2 * h)
        scale = max(np.abs(num).max(), 1e-9)
        assert np.abs(num - J[:, k]).max() < 1e-3 * scale + 1e-7, k
    r = prob.residuals(theta)
    N, g = prob.normal_equations(theta, r)
    np.testing.assert_allclose(N.toarray(), J.T @ J, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-8)
    # the residuals are edge_residuals of the model pose, over σ
    X, Y, Tc, Vc, *_ , delta = prob.unpack(theta)
    F0 = invert_transform(X) @ invert_transform(Vc[0]) @ Y @ Tc[0]
    np.testing.assert_allclose(r[:obs[0].n_inliers],
                               edge_residuals(F0, obs[0], delta[0]) / SIGMA_PX, atol=1e-12)


def _check_offset_derivatives(prob, theta):
    """The Jacobian's edge-offset columns against central differences of the residuals, and
    the normal equations against JᵀJ and Jᵀr."""
    J = prob.jacobian(theta).toarray()
    h = 1e-7
    for k in prob.idelta:
        e = np.zeros(prob.n_params)
        e[k] = h
        num = (prob.residuals(theta + e) - prob.residuals(theta - e)) / (2 * h)
        assert np.abs(num - J[:, k]).max() < 1e-6 * np.abs(num).max(), k
    r = prob.residuals(theta)
    N, g = prob.normal_equations(theta, r)
    np.testing.assert_allclose(N.toarray(), J.T @ J, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-8)


def test_jacobian_uses_the_per_point_offset_weights():
    """Each point's share of the edge offset (``offset_weight``, from its edge contrast) enters
    the residual as ``−δ·w``: the Jacobian and the normal equations must carry the same ``w``."""
    import dataclasses

    cell, obs, F, T, V, rng = _data("free", 2, n_cal=3)
    obs = [dataclasses.replace(o, contours=tuple(
        dataclasses.replace(c, offset_weight=rng.uniform(0.4, 1.9, c.n_points))
        for c in o.contours)) for o in obs[:3]]
    prob = _Problem(obs, T[:3], V[:3], cell.cam2vflange, cell.tbase2vbase, "free", None,
                    np.full(3, SIGMA_PX), ReadingNoise(), ReadingNoise())
    theta = rng.normal(scale=1e-5, size=prob.n_params)
    theta[prob.idelta] = [0.2, 0.35, 0.5]
    _check_offset_derivatives(prob, theta)


def test_edge_offset_priors_enter_residuals_jacobian_and_normal_equations():
    """A prior (mean, 1σ) on some shots' edge offsets adds a whitened row each; the Jacobian
    and the normal equations carry it (finite differences), NaN rows add none."""
    cell, obs, F, T, V, rng = _data("paper", 1, n_cal=3)
    obs, T, V = obs[:3], T[:3], V[:3]
    Y_cov = np.diag([math.radians(0.003) ** 2] * 3 + [0.03 ** 2] * 3)
    priors = np.array([[0.3, 0.05], [np.nan, np.nan], [0.1, 0.02]])
    plain = _Problem(obs, T, V, cell.cam2vflange, cell.tbase2vbase, "prior", Y_cov,
                     np.full(3, SIGMA_PX), ReadingNoise(), ReadingNoise())
    prob = _Problem(obs, T, V, cell.cam2vflange, cell.tbase2vbase, "prior", Y_cov,
                    np.full(3, SIGMA_PX), ReadingNoise(), ReadingNoise(),
                    edge_offset_priors=priors)
    assert prob.n_prior == plain.n_prior + 2
    theta = rng.normal(scale=1e-5, size=prob.n_params)
    theta[prob.idelta] = [0.25, 0.2, 0.15]
    r = prob.residuals(theta)
    np.testing.assert_allclose(r[-2:], [(0.25 - 0.3) / 0.05, (0.15 - 0.1) / 0.02])
    np.testing.assert_allclose(r[:-2], plain.residuals(theta))
    _check_offset_derivatives(prob, theta)


def test_edge_offset_priors_hold_the_offset_and_nan_leaves_it_free():
    """A tight prior holds its shot's offset at the mean whatever the edges say; all-NaN priors
    give exactly the fit without; a prior of the wrong shape is refused in one sentence."""
    cell, obs, F, T, V, rng = _data("paper", 2)
    Y_cov = np.diag([math.radians(0.003) ** 2] * 3 + [0.04 ** 2] * 3)
    kw = dict(base_link="prior", tbase2vbase_cov=Y_cov, edge_offsets0=np.zeros(len(obs)),
              measured_tflange2cam=F, measured_cov6=np.stack([POSE_COV] * len(obs)))
    free = joint_estimate(obs, T, V, cell.cam2vflange, cell.tbase2vbase, **kw)
    none = joint_estimate(obs, T, V, cell.cam2vflange, cell.tbase2vbase,
                          edge_offset_priors=np.full((len(obs), 2), np.nan), **kw)
    np.testing.assert_array_equal(none.cam2vflange, free.cam2vflange)
    np.testing.assert_array_equal(none.edge_offsets_px, free.edge_offsets_px)
    priors = np.full((len(obs), 2), np.nan)
    priors[1] = (0.6, 1e-4)  # the edges say 0.25
    held = joint_estimate(obs, T, V, cell.cam2vflange, cell.tbase2vbase,
                          edge_offset_priors=priors, **kw)
    assert held.edge_offsets_px[1] == pytest.approx(0.6, abs=1e-3)
    np.testing.assert_allclose(np.delete(held.edge_offsets_px, 1), 0.25, atol=0.05)
    assert held.rms_px[1] > 1.2 * free.rms_px[1]  # the edges disagree with the held value
    with pytest.raises(InputError, match="edge_offset_priors"):
        joint_estimate(obs, T, V, cell.cam2vflange, cell.tbase2vbase,
                       edge_offset_priors=np.zeros((len(obs), 3)), **kw)


def test_paper_layout_with_tracker_prior():
    """Vision robot still, five coplanar shots, base link from a tracker (Gaussian prior)."""
    cell, obs, F, T, V, rng = _data("paper", 2)
    Y_cov = np.diag([math.radians(0.003) ** 2] * 3 + [0.04 ** 2] * 3)
    Y_tracker = exp_pose(rng.multivariate_normal(np.zeros(6), Y_cov)) @ cell.tbase2vbase
    X_start = exp_pose([0.003, -0.002, 0.004, 1.5, -1.0, 0.5]) @ cell.cam2vflange  # ~0.3°, 2 mm
    res = joint_estimate(obs, T, V, X_start, Y_tracker, base_link="prior", tbase2vbase_cov=Y_cov,
                         edge_offsets0=np.zeros(len(obs)), measured_tflange2cam=F,
                         measured_cov6=np.stack([POSE_COV] * len(obs)))
    assert res.message == "converged"
    rot, pos = transform_errors(res.cam2vflange, cell.cam2vflange)
    assert rot < 0.02 and pos < 0.25   # the acceptance level
    # 99.9 % of χ²(6) is 22.5
    assert _mahalanobis2(res.cam2vflange, cell.cam2vflange, res.cov_cam2vflange) < 22.5
    assert _mahalanobis2(res.tbase2vbase, cell.tbase2vbase, res.cov_tbase2vbase) < 22.5
    np.testing.assert_allclose(res.edge_offsets_px, 0.25, atol=0.05)
    np.testing.assert_allclose(res.rms_px, SIGMA_PX, rtol=0.15)
    assert 0.8 < res.variance_factor < 1.2
    # the vision robot stands still, so the images cannot split cam2vflange from tbase2vbase:
    # the tracker's covariance reaches cam2vflange through Ad(vbase2vflange) unchanged
    A = adjoint(invert_transform(V[0]))
    expected = A @ Y_cov @ A.T
    got = res.cov_cam2vflange_from_base_link
    assert np.linalg.norm(got - expected) < 0.1 * np.linalg.norm(expected)
    assert np.linalg.eigvalsh(res.cov_cam2vflange - got).min() > -1e-12


def test_tracker_free_covariance_is_calibrated():
    """Both robots moving, base link free: Monte Carlo over edge and reading noise."""
    cell = simulate_cell(np.random.default_rng(10), "free", render=False, n_validate=0)
    noise = ReadingNoise()  # readings drawn with exactly the model's noise level
    d2x, d2y = [], []
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        obs = [synthetic_observation(cell.camera, cell.flange, s.tflange2cam, rng, SIGMA_PX, 0.25,
                                     points_per_px=0.7) for s in cell.shots]
        F = _perturbed(rng, [s.tflange2cam for s in cell.shots], cov=POSE_COV)
        T = _perturbed(rng, [s.tflange2tbase for s in cell.shots], noise.sigma6())
        V = _perturbed(rng, [s.vflange2vbase for s in cell.shots], noise.sigma6())
        X0 = exp_pose([0.002, 0.001, -0.002, 1.0, 0.5, -0.5]) @ cell.cam2vflange
        Y0 = exp_pose([0.002, -0.001, 0.001, 2.0, -3.0, 1.0]) @ cell.tbase2vbase
        res = joint_estimate(obs, T, V, X0, Y0, base_link="free", measured_tflange2cam=F,
                             measured_cov6=np.stack([POSE_COV] * len(obs)),
                             target_noise=noise, vision_noise=noise)
        d2x.append(_mahalanobis2(res.cam2vflange, cell.cam2vflange, res.cov_cam2vflange))
        d2y.append(_mahalanobis2(res.tbase2vbase, cell.tbase2vbase, res.cov_tbase2vbase))
        rot, pos = transform_errors(res.cam2vflange, cell.cam2vflange)
        assert rot < 0.05 and pos < 0.5
    # mean of 8 χ²(6) values: 6 ± 1.2 (1σ); a covariance off by 2× in variance fails
    assert 2.5 < np.mean(d2x) < 10.5, d2x
    assert 2.5 < np.mean(d2y) < 10.5, d2y


def test_still_vision_reading_is_shared():
    """Shots from one vision pose share its reading and hence its error: the hand-eye covariance
    must contain that reading's noise, which no number of images averages away."""
    cell, obs, F, T, V, rng = _data("paper", 3)
    V_same = np.stack([V[0]] * len(V))
    Y = cell.tbase2vbase
    T_true = np.stack([invert_transform(Y) @ V[0] @ cell.cam2vflange @ s.tflange2cam
                       for s in cell.shots])
    noise = ReadingNoise(0.002, 0.02)
    res = joint_estimate(obs, T_true, V_same, cell.cam2vflange, Y, base_link="fixed",
                         measured_tflange2cam=F, target_noise=noise, vision_noise=noise)
    A = adjoint(invert_transform(V[0]))
    floor = A @ np.diag(noise.sigma6() ** 2) @ A.T
    assert np.linalg.eigvalsh(res.cov_cam2vflange - floor).min() > -1e-12
    assert np.all(res.reading_errors_sigma[:, 6:] == res.reading_errors_sigma[0, 6:])


def test_single_axis_vision_motion_is_degenerate():
    rng = np.random.default_rng(4)
    from flangecal.camera import CameraModel
    from flangecal.flange import paper_flange

    cam = CameraModel(np.array([[1600.0, 0, 640], [0, 1600, 480], [0, 0, 1]]), np.zeros(5),
                      1280, 960)
    X = transform_from(matrix_from_rotvec([0, 0, math.pi / 2]), [60.0, 1.0, 104.0])
    Y = transform_from(matrix_from_rotvec([0, 0, math.pi]), [1900.0, 0.0, 0.0])
    V0 = transform_from(matrix_from_rotvec([0, math.pi / 2, 0]), [750.0, 0.0, 1100.0])
    obs, T, V, F = [], [], [], []
    for i in range(5):
        Vi = V0 @ transform_from(matrix_from_rotvec([0, 0, 0.1 * i]), [0, 0, 0])  # about z only
        Fi = transform_from(matrix_from_rotvec([math.pi, 0.1 * i, 0.0]), [0.0, 0.0, 360.0])
        obs.append(synthetic_observation(cam, paper_flange(), Fi, rng, SIGMA_PX))
        T.append(invert_transform(Y) @ Vi @ X @ Fi)
        V.append(Vi)
        F.append(Fi)
    with pytest.raises(DegenerateError, match="do not determine"):
        joint_estimate(obs, np.stack(T), np.stack(V), X, Y, base_link="free",
                       measured_tflange2cam=np.stack(F))


def test_pose_space_estimate_recovers_truth():
    cell, obs, F, T, V, rng = _data("free", 5)
    F_true = np.stack([s.tflange2cam for s in cell.shots])
    T_true = np.stack([s.tflange2tbase for s in cell.shots])
    V_true = np.stack([s.vflange2vbase for s in cell.shots])
    X0 = exp_pose([0.01, -0.02, 0.01, 5.0, -3.0, 2.0]) @ cell.cam2vflange
    Y0 = exp_pose([0.01, 0.01, -0.01, 10.0, 5.0, -5.0]) @ cell.tbase2vbase
    X, Y = pose_space_estimate(F_true, None, T_true, V_true, X0, Y0, "free")
    assert transform_errors(X, cell.cam2vflange)[0] < 1e-6
    assert transform_errors(Y, cell.tbase2vbase)[1] < 1e-5
    assert SimNoise().pose_trans_mm > 0  # the simulator's readings are noisy; the truth is not


@pytest.mark.parametrize("true_factor", [0.25, 1.0, 3.0])
def test_noise_components_recover_the_reading_noise_level(true_factor):
    """Single-image poses with their stated covariance, readings with ``true_factor`` × the
    declared noise (both robots): the REML factor recovers it (40 shots: relative 1σ ≈ 10 %),
    the image scale stays 1 and no per-image term is added."""
    from flangecal.calib.joint import noise_components

    rng = np.random.default_rng(11)
    cell = simulate_cell(rng, "free", render=False, n_calibrate=40, n_validate=0,
                         noise=SimNoise(pose_rot_deg=0.0, pose_trans_mm=0.0))
    declared = ReadingNoise(0.002, 0.015)
    # an image covariance shaped like a real one: tilt 0.02°, spin 0.01°, along the ray 0.05 mm,
    # lateral 5 µm (camera frame, the ray ≈ the optical axis)
    C = np.diag([math.radians(0.02) ** 2, math.radians(0.02) ** 2, math.radians(0.01) ** 2,
                 0.005 ** 2, 0.005 ** 2, 0.05 ** 2])
    F, T, V = [], [], []
    for s in cell.shots:
        F.append(exp_pose(rng.multivariate_normal(np.zeros(6), C)) @ s.tflange2cam)
        T.append(exp_pose(rng.normal(size=6) * declared.sigma6() * true_factor) @ s.tflange2tbase)
        V.append(exp_pose(rng.normal(size=6) * declared.sigma6() * true_factor) @ s.vflange2vbase)
    comp = noise_components(np.stack(F), np.stack([C] * len(F)), np.stack(T), np.stack(V),
                            cell.cam2vflange, cell.tbase2vbase, base_link="free",
                            target_noise=declared, vision_noise=declared)
    assert comp.estimated == (True, True)
    assert abs(math.log(comp.target_scale / true_factor)) < math.log(1.35)
    assert comp.vision_scale == comp.target_scale  # one common factor for two moving robots
    assert comp.image_sigma_scale < 1.2 and comp.image_pose_sigma6 is None and not comp.capped


def test_noise_level_sandwich_matches_the_dense_formula():
    """``_noise_level_normal`` is ``Jᵀ Σ_w J`` with ``Σ_w`` the whitened residuals' covariance:
    ``I + D_i Q_i D_iᵀ`` on shot *i*'s edge rows (``D_i`` the whitened Jacobian w.r.t. the shot's
    pose, here by finite differences of its edge residuals) and each prior row scaled by its
    block's factor."""
    from flangecal.calib.joint import _noise_level_normal

    cell, obs, F, T, V, rng = _data("free", 6, n_cal=3)
    obs, T, V = obs[:3], T[:3], V[:3]
    sig_img = np.array([math.radians(0.01)] * 3 + [0.02] * 3)
    prob = _Problem(obs, T, V, cell.cam2vflange, cell.tbase2vbase, "free", None,
                    np.full(3, SIGMA_PX), ReadingNoise(), ReadingNoise(), image_pose_sigma=sig_img)
    theta = rng.normal(scale=1e-5, size=prob.n_params)
    theta[prob.idelta] = 0.25
    r = prob.residuals(theta)
    N, _ = prob.normal_equations(theta, r)
    d = np.array([1.2] * 3 + [1.5] * 3)
    inflation = {"target": 1.3, "vision": 1.1, "rotation": 1.7, "translation": 1.4,
                 "image": np.outer(d, d) * 1.05, "edge": 1.2 ** 2}
    cov6 = np.stack([POSE_COV * (1.0 + 0.2 * i) for i in range(3)])
    got = _noise_level_normal(prob, theta, N, inflation, cov6).toarray()

    J = prob.jacobian(theta).toarray()
    Sw = np.eye(J.shape[0])
    poses = prob.poses(theta)
    delta = theta[prob.idelta]
    h = 1e-7
    for i in range(3):
        rows = slice(prob.edge_start[i], prob.edge_start[i + 1])
        D = np.empty((prob.n_edge[i], 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            D[:, k] = (prob.prepared[i].residuals(exp_pose(e) @ poses[i], delta[i])
                       - prob.prepared[i].residuals(exp_pose(-e) @ poses[i], delta[i])) / (
                2 * h * prob.sigma[i])
        A = adjoint(poses[i])
        Ai = np.linalg.inv(A)
        Q = A @ ((inflation["image"] - inflation["edge"]) * (Ai @ cov6[i] @ Ai.T)) @ A.T
        Sw[rows, rows] += D @ Q @ D.T
    p0 = prob.n_edge_total
    for idx, k in ((prob.it, 1.3), (prob.iv, 1.1), (prob.ie[:, :3], 1.7), (prob.ie[:, 3:], 1.4)):
        # prior rows follow the parameter order of it, iv, ie (one row per parameter)
        for col in idx.ravel():
            row = p0 + int(np.nonzero(J[p0:, col])[0][0])
            Sw[row, row] = k
    expected = J.T @ Sw @ J
    scale = np.abs(expected).max()
    assert np.abs(got - expected).max() < 2e-5 * scale
    # no inflation at all: the plain information matrix
    none = {"target": 1.0, "vision": 1.0, "rotation": 1.0, "translation": 1.0,
            "image": np.full((6, 6), 1.44), "edge": 1.44}
    np.testing.assert_allclose(_noise_level_normal(prob, theta, N, none, cov6).toarray(),
                               N.toarray(), rtol=0, atol=1e-9 * scale)


def test_noise_level_posterior_matches_the_scatter_of_the_estimates():
    """The Laplace posterior sd of ``log a`` (reading-noise factor) that ``noise_components``
    reports agrees with the scatter of the estimates over replicated 10-shot sessions."""
    from flangecal.calib.joint import noise_components

    rng = np.random.default_rng(21)
    declared = ReadingNoise(0.002, 0.015)
    C = np.diag([math.radians(0.02) ** 2, math.radians(0.02) ** 2, math.radians(0.01) ** 2,
                 0.005 ** 2, 0.005 ** 2, 0.05 ** 2])
    log_a, sd = [], []
    for rep in range(30):
        cell = simulate_cell(rng, "free", render=False, n_validate=0, n_calibrate=10,
                             noise=SimNoise(pose_rot_deg=0.0, pose_trans_mm=0.0))
        F = _perturbed(rng, [s.tflange2cam for s in cell.shots], cov=C)
        T = _perturbed(rng, [s.tflange2tbase for s in cell.shots], declared.sigma6())
        V = _perturbed(rng, [s.vflange2vbase for s in cell.shots], declared.sigma6())
        # started at the truth, one round of the level / pose-space alternation suffices
        comp = noise_components(F, np.stack([C] * len(F)), T, V, cell.cam2vflange,
                                cell.tbase2vbase, base_link="free", target_noise=declared,
                                vision_noise=declared, rounds=1)
        log_a.append(math.log(comp.target_scale))
        sd.append(math.sqrt(comp.log_level_cov[0, 0]))
        assert comp.variance_inflation()["target"] == pytest.approx(
            math.exp(2 * comp.log_level_cov[0, 0]))
    empirical = float(np.std(log_a, ddof=1))
    stated = float(np.sqrt(np.mean(np.square(sd))))
    # the sd of 30 draws is known to ±13 % (1σ): a ratio outside [0.7, 1.4] is a wrong posterior
    assert 0.7 < stated / empirical < 1.4, (stated, empirical)


def test_tracker_free_nees_with_estimated_noise_levels():
    """Monte Carlo of the whole tracker-free ``ml`` path on synthetic edges: single-image fits of
    the edges (their own covariances), readings with the declared noise, noise levels estimated
    from the shots (REML), covariance with the levels' uncertainty. For an honest covariance the
    NEES values are χ²(6)-like (heavier-tailed: the levels come from ten shots), so the counts
    below the χ²(6) median and above its 90 % point are binomial."""
    from scipy.stats import chi2

    from flangecal.calib.calibrate import _closed_form
    from flangecal.vision.refine import refine_flange_pose

    noise = ReadingNoise(0.002, 0.015)
    nees_x, nees_y = [], []
    for seed in range(10):
        rng = np.random.default_rng(300 + seed)
        cell = simulate_cell(rng, "free", render=False, n_calibrate=10, n_validate=0)
        obs, F, C, d0 = [], [], [], []
        for s in cell.shots:
            o = synthetic_observation(cell.camera, cell.flange, s.tflange2cam, rng, SIGMA_PX,
                                      0.3, points_per_px=0.35, image=s.name)
            fit = refine_flange_pose(o, s.tflange2cam)
            obs.append(fit.observation)
            F.append(fit.flange2cam)
            C.append(fit.cov6)
            d0.append(fit.edge_offset_px)
        T = _perturbed(rng, [s.tflange2tbase for s in cell.shots], noise.sigma6())
        V = _perturbed(rng, [s.vflange2vbase for s in cell.shots], noise.sigma6())
        F = np.stack(F)
        X0, Y0 = _closed_form(V, T, F, refine=True)
        res = joint_estimate(obs, T, V, X0, Y0, base_link="free", edge_offsets0=d0,
                             target_noise=noise, vision_noise=noise, measured_tflange2cam=F,
                             measured_cov6=np.stack(C))
        assert res.noise_level_inflation is not None
        assert res.noise_level_inflation["target"] > 1.0
        nees_x.append(_mahalanobis2(res.cam2vflange, cell.cam2vflange, res.cov_cam2vflange))
        nees_y.append(_mahalanobis2(res.tbase2vbase, cell.tbase2vbase, res.cov_tbase2vbase))
    from scipy.stats import binom

    n = len(nees_x)
    median, p90 = chi2.ppf([0.5, 0.9], 6)
    # two-sided 2 % on the median count, 0.2 % on the tail count: a covariance half the true
    # one puts half the runs above the 90 % point
    lo_med, hi_med = binom.ppf(0.01, n, 0.5), binom.isf(0.01, n, 0.5)
    hi_tail = binom.isf(0.002, n, 0.1)
    for nees in (nees_x, nees_y):
        below = int(np.sum(np.array(nees) < median))
        above = int(np.sum(np.array(nees) > p90))
        assert lo_med <= below <= hi_med and above <= hi_tail, nees


def test_noise_level_inflation_is_bounded_where_the_shots_cannot_separate_the_levels():
    """Images with a per-image pose error far beyond their stated covariance (0.15° about every
    axis) make a per-image error level trade off against the readings: its log has a posterior
    sd of several units, and ``exp(2 Var)`` unbounded would multiply variances by up to 1e34.
    The propagated posterior variance of any log level is capped, so every factor stays finite
    and at most ``exp(2 LOG_LEVEL_VAR_MAX)``."""
    from flangecal.calib.joint import LOG_LEVEL_VAR_MAX, noise_components

    rng = np.random.default_rng(5)
    declared = ReadingNoise(0.002, 0.015)
    C = np.diag([math.radians(0.02) ** 2, math.radians(0.02) ** 2, math.radians(0.01) ** 2,
                 0.005 ** 2, 0.005 ** 2, 0.05 ** 2])
    extra = np.array([math.radians(0.15)] * 3 + [0.0] * 3)
    worst = 0.0
    for _ in range(4):
        cell = simulate_cell(rng, "free", render=False, n_validate=0, n_calibrate=12,
                             noise=SimNoise(pose_rot_deg=0.0, pose_trans_mm=0.0))
        F = _perturbed(rng, [s.tflange2cam for s in cell.shots], cov=C)
        F = np.stack([f @ exp_pose(rng.normal(size=6) * extra) for f in F])
        T = _perturbed(rng, [s.tflange2tbase for s in cell.shots], declared.sigma6())
        V = _perturbed(rng, [s.vflange2vbase for s in cell.shots], declared.sigma6())
        comp = noise_components(F, np.stack([C] * len(F)), T, V, cell.cam2vflange,
                                cell.tbase2vbase, base_link="free", target_noise=declared,
                                vision_noise=declared, rounds=1)
        assert np.linalg.eigvalsh(comp.log_level_cov).max() <= LOG_LEVEL_VAR_MAX * (1 + 1e-9)
        factors = comp.variance_inflation()
        for key in ("target", "vision", "rotation", "translation"):
            assert np.isfinite(factors[key]) and 1.0 <= factors[key]
            worst = max(worst, factors[key])
        assert np.all(np.isfinite(factors["image"]))
    assert worst <= math.exp(2 * LOG_LEVEL_VAR_MAX) * (1 + 1e-9), worst
