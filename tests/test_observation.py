"""Tests of the edge measurement model: distances against brute force on projected circles."""

from dataclasses import replace

import numpy as np
import pytest

from flangecal.flange import paper_flange
from flangecal.geometry.transforms import exp_pose, transform_points
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.vision.observation import (FlangeObservation, PreparedEdges, edge_residuals,
                                          make_contour_edges, signed_pixel_distance,
                                          circle_conic_normalised)


def _dense_contour(camera, flange2cam, center, radius, n=20001, z=0.0):
    theta = np.linspace(0.0, 2 * np.pi, n)
    P = np.column_stack([center[0] + radius * np.cos(theta), center[1] + radius * np.sin(theta),
                         np.full(n, z)])
    return camera.project(transform_points(flange2cam, P))


def _brute_distance(dense, points):
    """Distance from each point to the polyline through the dense projected contour."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(dense[:-1]).query(points, k=4)
    seg_a = dense[nearest]
    d_ab = dense[np.minimum(nearest + 1, len(dense) - 1)] - seg_a
    len2 = np.maximum(np.sum(d_ab * d_ab, axis=2), 1e-30)
    s = np.clip(np.sum((points[:, None, :] - seg_a) * d_ab, axis=2) / len2, 0, 1)
    foot = seg_a + s[..., None] * d_ab
    return np.min(np.linalg.norm(foot - points[:, None, :], axis=2), axis=1)


def _offset_points(rng, dense, n, max_offset):
    k = rng.integers(1, len(dense) - 1, n)
    tangent = dense[k + 1] - dense[k - 1]
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = rng.uniform(-max_offset, max_offset, n)
    return dense[k] + normal * offset[:, None]


def test_distance_matches_brute_force_within_3px():
    rng = np.random.default_rng(11)
    camera = default_camera()
    flange = paper_flange()
    worst = 0.0
    sampson_worst = 0.0
    for _ in range(12):
        flange2cam = sample_flange2cam(rng, camera, flange)
        for name, center, radius in flange.circles():
            dense = _dense_contour(camera, flange2cam, center, radius)
            pts = _offset_points(rng, dense, 30, 3.0)
            truth = _brute_distance(dense, pts)
            ce = make_contour_edges(camera, name, center, radius, pts, name == "outer")
            res = edge_residuals(flange2cam, FlangeObservation("t", (ce,), np.nan))
            worst = max(worst, np.max(np.abs(np.abs(res) - truth)))
            C = circle_conic_normalised(flange2cam, center, radius)
            sampson = signed_pixel_distance(C, ce.points_norm, ce.jac_px_from_norm, iterations=0)
            sampson_worst = max(sampson_worst, np.max(np.abs(np.abs(sampson) - truth)))
    assert worst < 1e-3
    # the plain first-order distance is not good enough: the test can tell the difference
    assert sampson_worst > 0.05


def test_sign_convention_dark_side_positive_and_offset():
    camera = default_camera()
    flange = paper_flange()
    flange2cam = sample_flange2cam(np.random.default_rng(3), camera, flange)
    contours = []
    expected = []
    for name, center, radius in flange.circles():
        # 1 mm outside each circle in the plane: dark side for the rim, bright side for holes
        theta = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        P = np.column_stack([center[0] + (radius + 0.2) * np.cos(theta),
                             center[1] + (radius + 0.2) * np.sin(theta), np.zeros(16)])
        px = camera.project(transform_points(flange2cam, P))
        contours.append(make_contour_edges(camera, name, center, radius, px, name == "outer"))
        expected.append(np.full(16, 1.0 if name == "outer" else -1.0))
    obs = FlangeObservation("t", tuple(contours), np.nan)
    res = edge_residuals(flange2cam, obs)
    assert np.all(np.sign(res) == np.concatenate(expected))
    shifted = edge_residuals(flange2cam, obs, edge_offset_px=0.25)
    np.testing.assert_allclose(shifted, res - 0.25, atol=1e-12)


def test_inlier_masks_and_nan_rows_dropped():
    camera = default_camera()
    flange = paper_flange()
    flange2cam = sample_flange2cam(np.random.default_rng(5), camera, flange)
    name, center, radius = flange.circles()[0]
    dense = _dense_contour(camera, flange2cam, center, radius, 101)[:-1]
    pts = dense.copy()
    pts[7] = np.nan
    ce = make_contour_edges(camera, name, center, radius, pts, True)
    assert ce.n_points == len(dense) - 1 and ce.inliers.all()
    mask = np.ones(ce.n_points, dtype=bool)
    mask[:10] = False
    obs = FlangeObservation("t", (ce,), np.nan).with_inliers([mask], sigma_px=0.2)
    assert obs.n_inliers == ce.n_points - 10 and obs.sigma_px == 0.2
    assert edge_residuals(flange2cam, obs).shape == (ce.n_points - 10,)
    assert edge_residuals(flange2cam, obs, inliers_only=False).shape == (ce.n_points,)
    np.testing.assert_allclose(edge_residuals(flange2cam, obs), 0.0, atol=1e-6)
    with pytest.raises(ValueError):
        ce.with_inliers(np.ones(3, dtype=bool))


def test_tip_flags_follow_the_dropped_rows_and_shift_only_the_tips():
    """``tip`` flags are dropped with the NaN rows they belong to (and become None when no tip
    is left); a contour's ``tip_offset_px`` shifts its tip points alone, on top of the common
    and extra offsets, in every evaluation (PreparedEdges and edge_residuals alike)."""
    camera = default_camera()
    flange = paper_flange()
    flange2cam = sample_flange2cam(np.random.default_rng(9), camera, flange)
    name, center, radius = flange.circles()[1]  # a hole: positive residuals inwards
    pts = _dense_contour(camera, flange2cam, center, radius, 61)[:-1]
    tip = np.zeros(len(pts), dtype=bool)
    tip[10:20] = True
    pts[12] = np.nan
    ce = make_contour_edges(camera, name, center, radius, pts, False, tip=tip)
    assert ce.n_points == 59 and ce.tips.sum() == 9 and ce.tips[10:19].all()
    assert make_contour_edges(camera, name, center, radius, pts[:5], False,
                              tip=np.zeros(5, dtype=bool)).tip is None
    with pytest.raises(ValueError, match="tip flags"):
        make_contour_edges(camera, name, center, radius, pts, False, tip=tip[:5])
    shifted = replace(ce, extra_offset_px=0.1, tip_offset_px=-0.3)
    obs = FlangeObservation("t", (shifted,), np.nan)
    res = edge_residuals(flange2cam, obs, 0.2)
    expected = np.where(ce.tips, -(0.2 + 0.1 - 0.3), -(0.2 + 0.1))
    np.testing.assert_allclose(res, expected, atol=1e-6)
    np.testing.assert_allclose(PreparedEdges(obs).residuals(flange2cam, 0.2), expected,
                               atol=1e-6)
    np.testing.assert_array_equal(PreparedEdges(obs).tip, ce.tips)


def _numeric_pose_jacobian(prepared, flange2cam):
    """Central differences (N, 6) of ``prepared.residuals`` over the left pose perturbation
    (1e-6 rad, 1e-3 mm steps)."""
    numeric = np.empty((prepared.n, 6))
    for k in range(6):
        step = np.zeros(6)
        step[k] = 1e-3 if k >= 3 else 1e-6
        numeric[:, k] = (prepared.residuals(exp_pose(step) @ flange2cam)
                         - prepared.residuals(exp_pose(-step) @ flange2cam)) / (2 * step[k])
    return numeric


def test_prepared_jacobian_matches_finite_differences():
    rng = np.random.default_rng(8)
    camera = default_camera()
    flange = paper_flange()
    flange2cam = sample_flange2cam(rng, camera, flange)
    contours = []
    for name, center, radius in flange.circles():
        dense = _dense_contour(camera, flange2cam, center, radius, 201)[:-1]
        contours.append(make_contour_edges(camera, name, center, radius,
                                           dense + rng.normal(0, 0.05, dense.shape),
                                           name == "outer"))
    prepared = PreparedEdges(FlangeObservation("t", tuple(contours), np.nan))
    res, jac = prepared.residuals_and_jacobian(flange2cam, 0.1)
    np.testing.assert_allclose(res, prepared.residuals(flange2cam, 0.1), atol=1e-12)
    numeric = _numeric_pose_jacobian(prepared, flange2cam)
    # Sampson-level derivative: exact on the contour, O(d/r) off it (points within 0.2 px)
    scale = np.abs(numeric).max(axis=0)
    assert np.max(np.abs(jac - numeric) / scale) < 0.02


def test_offset_weights_scale_the_edge_offset():
    camera = default_camera()
    flange = paper_flange()
    flange2cam = sample_flange2cam(np.random.default_rng(9), camera, flange)
    name, center, radius = flange.circles()[1]
    pts = _dense_contour(camera, flange2cam, center, radius, 41)[:-1]
    weights = np.linspace(0.5, 1.5, len(pts))
    weights[3] = np.nan  # dropped with its point
    ce = make_contour_edges(camera, name, center, radius, pts, False, offset_weight=weights)
    assert ce.n_points == len(pts) - 1
    obs = FlangeObservation("t", (ce,), np.nan)
    res = edge_residuals(flange2cam, obs, edge_offset_px=0.3)
    np.testing.assert_allclose(res, -0.3 * np.delete(weights, 3), atol=1e-6)
    prepared = PreparedEdges(obs)
    np.testing.assert_allclose(prepared.offset_weight, np.delete(weights, 3))
    with pytest.raises(ValueError):
        make_contour_edges(camera, name, center, radius, pts, False, offset_weight=weights[:5])


def test_back_rim_plane_distance_and_jacobian():
    """A circle in the plane z = −t (the side wall's back rim) against brute force on its own
    projection, and its Jacobian (per-contour homographies) against finite differences."""
    rng = np.random.default_rng(21)
    camera = default_camera(1024, 768)
    flange = paper_flange(thickness=8.0)
    worst_face_model = 0.0
    for _ in range(6):
        flange2cam = sample_flange2cam(rng, camera, flange)
        dense = _dense_contour(camera, flange2cam, (0.0, 0.0), 25.0, z=-8.0)
        pts = _offset_points(rng, dense, 40, 2.0)
        truth = _brute_distance(dense, pts)
        back = make_contour_edges(camera, "outer_wall", (0.0, 0.0), 25.0, pts, True,
                                  plane_z_mm=-8.0)
        assert back.plane_z_mm == -8.0
        res = edge_residuals(flange2cam, FlangeObservation("t", (back,), np.nan))
        np.testing.assert_allclose(np.abs(res), truth, atol=1e-3)
        # the same points against the face's circle are not on it: the plane matters
        face = make_contour_edges(camera, "outer", (0.0, 0.0), 25.0, pts, True)
        res_face = edge_residuals(flange2cam, FlangeObservation("t", (face,), np.nan))
        worst_face_model = max(worst_face_model, float(np.max(np.abs(res_face - res))))
        C = circle_conic_normalised(flange2cam, (0.0, 0.0), 25.0, z_mm=-8.0)
        d = signed_pixel_distance(C, back.points_norm, back.jac_px_from_norm)
        np.testing.assert_allclose(d, res, atol=1e-9)
    assert worst_face_model > 0.5

    # mixed planes in one packed observation: face rim, a hole and the back rim
    flange2cam = sample_flange2cam(rng, camera, flange)
    contours = []
    for name, center, radius, z in (("outer", (0.0, 0.0), 25.0, 0.0),
                                    ("pin", (19.0, 0.0), 3.0, 0.0),
                                    ("outer_wall", (0.0, 0.0), 25.0, -8.0)):
        dense = _dense_contour(camera, flange2cam, center, radius, 201, z=z)[:-1]
        contours.append(make_contour_edges(camera, name, center, radius,
                                           dense + rng.normal(0, 0.05, dense.shape),
                                           name != "pin", plane_z_mm=z))
    obs = FlangeObservation("t", tuple(contours), np.nan)
    prepared = PreparedEdges(obs)
    res, jac = prepared.residuals_and_jacobian(flange2cam, 0.1)
    np.testing.assert_allclose(res, prepared.residuals(flange2cam, 0.1), atol=1e-12)
    np.testing.assert_allclose(res, edge_residuals(flange2cam, obs, 0.1), atol=1e-12)
    # each contour alone gives the same residuals (the per-contour planes are kept apart)
    alone = np.concatenate([edge_residuals(flange2cam, FlangeObservation("t", (c,), np.nan),
                                           0.1) for c in contours])
    np.testing.assert_allclose(res, alone, atol=1e-9)
    numeric = _numeric_pose_jacobian(prepared, flange2cam)
    scale = np.abs(numeric).max(axis=0)
    assert np.max(np.abs(jac - numeric) / scale) < 0.02


def test_prepared_evaluation_does_not_depend_on_the_previous_pose():
    """The foot-point root is warm-started from the last evaluated pose; the residuals and the
    Jacobian must equal a fresh, fully converged evaluation whatever came before, also after a
    far jump (a rejected trial step puts edge points tens of px inside the rim)."""
    from flangecal.sim.render import RenderOptions, render_flange
    from flangecal.vision.flange_pose import estimate_flange_pose

    rng = np.random.default_rng(1)
    camera = default_camera(1280, 960)
    flange = paper_flange()
    for _ in range(3):
        truth = sample_flange2cam(rng, camera, flange)
        image = render_flange(camera, flange, truth, RenderOptions.realistic(), rng)
    fit = estimate_flange_pose(image, camera, flange)
    obs = fit.observation
    history = PreparedEdges(obs, inliers_only=False)
    for delta in ([0, 0, 0, 0, 0, 0], [1e-3, -2e-3, 1e-3, 0.5, 0.2, -1.0],
                  [5e-2, 1e-2, -3e-2, 3.0, -2.0, 5.0], [1e-3, -2e-3, 1e-3, 0.5, 0.2, -1.0],
                  [0, 0, 0, 0, 0, -60.0], [0, 0, 0, 0, 0, 0]):
        pose = exp_pose(delta) @ fit.flange2cam
        res, jac = history.residuals_and_jacobian(pose, fit.edge_offset_px)
        fresh_res, fresh_jac = PreparedEdges(obs, inliers_only=False).residuals_and_jacobian(
            pose, fit.edge_offset_px)
        converged = PreparedEdges(obs, inliers_only=False).residuals(
            pose, fit.edge_offset_px, iterations=60)
        np.testing.assert_allclose(res, converged, atol=1e-9)
        np.testing.assert_allclose(fresh_res, converged, atol=1e-9)
        np.testing.assert_allclose(jac, fresh_jac, rtol=1e-6, atol=1e-9 * np.abs(jac).max())


def test_ellipse_distance_repeat_gather_equals_index_gather():
    """The kernel's per-point gather by contour counts (PreparedEdges' ordered points) gives the
    same numbers as the gather by owner index, including a contour without points."""
    from flangecal.vision.observation import _ellipse_distance, _jacobian_components

    rng = np.random.default_rng(8)
    counts = np.array([40, 0, 25, 7])
    owner = np.repeat(np.arange(len(counts)), counts)
    conics = []
    for k in range(len(counts)):
        a, b = rng.uniform(0.05, 0.2), rng.uniform(0.02, 0.05)
        C = np.diag([1 / a ** 2, 1 / b ** 2, -1.0])
        conics.append(C / np.linalg.norm(C))
    conics = np.array(conics)
    uv = rng.normal(0, 0.1, (owner.size, 2))
    J = np.tile(np.array([[1600.0, 2.0], [-1.0, 1601.0]]), (owner.size, 1, 1))
    jac = _jacobian_components(J)
    by_index = _ellipse_distance(conics, owner, uv[:, 0], uv[:, 1], jac, 6)
    by_counts = _ellipse_distance(conics, owner, uv[:, 0], uv[:, 1], jac, 6, counts=counts)
    for x, y in zip(by_index, by_counts):
        np.testing.assert_array_equal(x, y)
