"""Circle pose from a conic and images of coplanar circle centres, against the forward model."""

import numpy as np
import pytest

from flangecal.errors import DegenerateError, InputError
from flangecal.geometry.circle_pose import (circle_poses_from_conic, image_of_center,
                                            image_of_center_from_normal, images_of_centers,
                                            intersect_lines, line_of_centers, lines_of_centers,
                                            vanishing_line, vanishing_line_from_conics)
from flangecal.geometry.conics import conic_from_ellipse, conic_of_circle, ellipse_from_conic
from flangecal.geometry.transforms import (angle_between_deg, look_at, matrix_from_rotvec,
                                           transform_from, transform_points)

# the flange looks back at the camera: its z axis is roughly −z of the camera
FACING = np.diag([1.0, -1.0, -1.0])


def random_flange2cam(rng, tilt_deg=(0.0, 60.0), distance=(250.0, 600.0), off_axis=0.3):
    """A flange pose: normal tilted by ``tilt`` from the optical axis about a random axis,
    random spin, centre at a random distance and off-axis direction."""
    tilt = np.radians(rng.uniform(*tilt_deg))
    az = rng.uniform(0, 2 * np.pi)
    R = matrix_from_rotvec(tilt * np.array([np.cos(az), np.sin(az), 0.0])) @ FACING @ \
        matrix_from_rotvec([0.0, 0.0, rng.uniform(0, 2 * np.pi)])
    ray = np.array([*rng.uniform(-off_axis, off_axis, 2), 1.0])
    return transform_from(R, ray / np.linalg.norm(ray) * rng.uniform(*distance))


def pose_from_normal_center(normal, center):
    """Any flange2cam with this normal (z) and centre; the circle image ignores the spin."""
    z = np.asarray(normal) / np.linalg.norm(normal)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return transform_from(np.column_stack([x, np.cross(z, x), z]), center)


def image_point(flange2cam, xy):
    P = transform_points(flange2cam, [[xy[0], xy[1], 0.0]])[0]
    return P[:2] / P[2]


@pytest.mark.parametrize("seed", range(60))
def test_circle_poses_contain_truth_and_reproduce_the_conic(seed):
    rng = np.random.default_rng(seed)
    flange2cam = random_flange2cam(rng)
    radius = rng.uniform(3.0, 40.0)
    C = conic_of_circle(flange2cam, [0.0, 0.0], radius)
    poses = circle_poses_from_conic(C, radius)
    assert len(poses) == 2
    normal_true, center_true = flange2cam[:3, 2], flange2cam[:3, 3]
    best = min(poses, key=lambda p: np.linalg.norm(p.center - center_true))
    assert np.radians(angle_between_deg(best.normal, normal_true)) < 1e-9
    assert np.linalg.norm(best.center - center_true) < 1e-9 * np.linalg.norm(center_true)
    for p in poses:
        assert abs(np.linalg.norm(p.normal) - 1) < 1e-12
        assert p.normal @ p.center < 0 and p.center[2] > 0
        # the check NOTES.md asks for: each solution, projected back, is the measured conic
        C_back = conic_of_circle(pose_from_normal_center(p.normal, p.center), [0, 0], radius)
        assert np.abs(C_back - C).max() < 1e-9


def test_frontal_circle_gives_coincident_solutions():
    # the circle's normal along the line of sight to its centre: λ1 = λ2
    center = np.array([40.0, -25.0, 380.0])
    flange2cam = look_at(center, [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))  # z towards the camera
    flange2cam[:3, 0] *= -1  # keep it right-handed after flipping y
    flange2cam[:3, 1] = np.cross(flange2cam[:3, 2], flange2cam[:3, 0])
    C = conic_of_circle(flange2cam, [0.0, 0.0], 25.0)
    p1, p2 = circle_poses_from_conic(C, 25.0)
    # λ1 − λ2 is known to rounding only, so l is known to ~sqrt(eps)
    assert angle_between_deg(p1.normal, p2.normal) < 1e-5
    assert np.radians(angle_between_deg(p1.normal, flange2cam[:3, 2])) < 1e-7
    assert np.linalg.norm(p1.center - center) < 1e-6


def test_circle_pose_scales_with_radius_and_rejects_bad_input():
    rng = np.random.default_rng(7)
    flange2cam = random_flange2cam(rng)
    C = conic_of_circle(flange2cam, [0.0, 0.0], 25.0)
    big = circle_poses_from_conic(C, 50.0)
    small = circle_poses_from_conic(C, 25.0)
    for b, s in zip(big, small):
        assert np.allclose(b.center, 2 * s.center) and np.allclose(b.normal, s.normal)
    with pytest.raises(InputError):
        circle_poses_from_conic(C, 0.0)
    with pytest.raises(DegenerateError):
        circle_poses_from_conic(np.diag([1.0, -1.0, -1.0]), 25.0)  # hyperbola
    with pytest.raises(DegenerateError):
        circle_poses_from_conic(np.diag([1.0, 1.0, 1.0]), 25.0)  # imaginary


@pytest.mark.parametrize("seed", range(40))
@pytest.mark.parametrize("rule", ["paper", "signature"])
def test_image_of_center_matches_projected_centre(seed, rule):
    rng = np.random.default_rng(100 + seed)
    flange2cam = random_flange2cam(rng)
    # outer rim, pin and a bolt hole of the paper's flange
    circles = {"outer": ([0.0, 0.0], 25.0), "pin": ([20.0, 0.0], 3.0),
               "bolt1": ([14.142, 14.142], 3.0)}
    C = {k: conic_of_circle(flange2cam, *v) for k, v in circles.items()}
    for a, b, c in (("pin", "outer", "bolt1"), ("bolt1", "pin", "outer"),
                    ("outer", "pin", "bolt1")):
        center = image_of_center(C[a], C[b], C[c], rule=rule)
        truth = image_point(flange2cam, circles[a][0])
        # normalised units: 1e-12 ≈ 1e-9 px at f = 1000 px
        assert np.abs(center - truth).max() < 1e-11
    # the line of centres contains both projected centres
    line = line_of_centers(C["pin"], C["bolt1"], rule=rule)
    for k in ("pin", "bolt1"):
        assert abs(line @ [*image_point(flange2cam, circles[k][0]), 1.0]) < 1e-12


@pytest.mark.parametrize("seed", range(20))
@pytest.mark.parametrize("rule", ["paper", "signature"])
def test_batched_lines_and_centres_match_the_single_calls_and_the_truth(seed, rule):
    rng = np.random.default_rng(300 + seed)
    flange2cam = random_flange2cam(rng)
    xy = [[0.0, 0.0], [20.0, 0.0], [14.142, 14.142], [-14.142, 14.142], [0.0, -20.0]]
    radii = [25.0, 3.0, 3.0, 3.0, 3.5]
    # noisy conics too: the batched numbers must be the single calls' bit for bit, not only
    # close to the truth
    noise = 0.0 if seed % 2 == 0 else 1e-5
    conics = []
    for c, r in zip(xy, radii):
        C = conic_of_circle(flange2cam, c, r) + noise * rng.standard_normal((3, 3))
        conics.append(0.5 * (C + C.T))
    pairs = [(1, 2), (1, 3), (1, 4), (2, 0), (3, 4), (4, 1)]
    lines = lines_of_centers(conics, pairs, rule)
    assert lines.shape == (len(pairs), 3)
    for (a, b), line in zip(pairs, lines):
        assert np.array_equal(line, line_of_centers(conics[a], conics[b], rule))
        if noise == 0.0:
            for k in (a, b):
                assert abs(line @ [*image_point(flange2cam, xy[k]), 1.0]) < 1e-12
    triples = [(1, 2, 3), (2, 3, 4), (0, 1, 3), (4, 0, 2)]
    centres = images_of_centers(conics, triples, rule)
    for (a, b, c), centre in zip(triples, centres):
        assert np.array_equal(centre, image_of_center(conics[a], conics[b], conics[c], rule))
        if noise == 0.0:
            assert np.abs(centre - image_point(flange2cam, xy[a])).max() < 1e-11


def test_batched_lines_raise_the_first_pairs_error():
    rng = np.random.default_rng(6)
    flange2cam = random_flange2cam(rng, tilt_deg=(20.0, 40.0))
    conics = [conic_of_circle(flange2cam, [0.0, 0.0], 25.0),   # 0: rim
              conic_of_circle(flange2cam, [0.0, 0.0], 10.0),   # 1: concentric with 0
              conic_of_circle(flange2cam, [20.0, 0.0], 5.0),   # 2
              conic_of_circle(flange2cam, [26.0, 0.0], 5.0),   # 3: intersects 2
              conic_of_circle(flange2cam, [0.0, 20.0], 3.0)]   # 4
    assert lines_of_centers(conics, [(2, 4), (3, 4)]).shape == (2, 3)
    for pairs, match in (([(2, 4), (0, 1), (2, 3)], "concentric"),
                         ([(2, 4), (2, 3), (0, 1)], "intersect")):
        with pytest.raises(DegenerateError, match=match):
            lines_of_centers(conics, pairs)
    # collinear centres: the first triple's lines coincide, the second's are fine
    row = [conic_of_circle(flange2cam, [x, 0.0], 3.0) for x in (-15.0, 0.0, 15.0)]
    with pytest.raises(DegenerateError, match="collinear"):
        images_of_centers(row + [conics[4]], [(1, 0, 2), (1, 0, 3)])
    with pytest.raises(InputError):
        lines_of_centers(conics, [(2, 4)], rule="closest")


def test_image_of_center_differs_from_ellipse_centre_under_perspective():
    rng = np.random.default_rng(3)
    flange2cam = random_flange2cam(rng, tilt_deg=(40.0, 50.0), distance=(250.0, 260.0))
    C_pin = conic_of_circle(flange2cam, [20.0, 0.0], 3.0)
    C_outer = conic_of_circle(flange2cam, [0.0, 0.0], 25.0)
    C_bolt = conic_of_circle(flange2cam, [0.0, 20.0], 3.0)
    truth = image_point(flange2cam, [0.0, 0.0])
    ellipse_center = np.array(ellipse_from_conic(C_outer)[:2])
    center = image_of_center(C_outer, C_pin, C_bolt)
    bias = np.linalg.norm(ellipse_center - truth)
    assert bias > 1e-4  # > 0.1 px at f = 1000 px: the naive centre is measurably wrong
    assert np.linalg.norm(center - truth) < 1e-6 * bias


def test_pole_of_vanishing_line_gives_the_centre_also_for_collinear_circles():
    rng = np.random.default_rng(11)
    flange2cam = random_flange2cam(rng)
    normal = flange2cam[:3, 2]
    line = vanishing_line(normal)
    # the vanishing line contains the images of all directions in the plane
    for direction in (flange2cam[:3, 0], flange2cam[:3, 1]):
        assert abs(line @ (direction / direction[2])) < 1e-12
    for xy in ([0.0, 0.0], [20.0, 0.0], [-20.0, 0.0]):  # collinear centres
        C = conic_of_circle(flange2cam, xy, 3.0)
        assert np.abs(image_of_center_from_normal(C, normal) - image_point(flange2cam, xy)).max() \
            < 1e-12
        assert np.abs(image_of_center_from_normal(C, -normal) - image_point(flange2cam, xy)).max() \
            < 1e-12
    with pytest.raises(DegenerateError):
        vanishing_line([0.0, 0.0, 1.0])


def test_degenerate_configurations_raise():
    rng = np.random.default_rng(5)
    flange2cam = random_flange2cam(rng, tilt_deg=(20.0, 40.0))
    # collinear centres (three equal circles in a row): the two lines coincide
    Cs = [conic_of_circle(flange2cam, [x, 0.0], 3.0) for x in (-15.0, 0.0, 15.0)]
    with pytest.raises(DegenerateError, match="collinear"):
        image_of_center(Cs[1], Cs[0], Cs[2])
    # concentric circles: the limiting points coincide at the centre
    C_outer = conic_of_circle(flange2cam, [0.0, 0.0], 25.0)
    C_inner = conic_of_circle(flange2cam, [0.0, 0.0], 10.0)
    with pytest.raises(DegenerateError, match="concentric"):
        line_of_centers(C_outer, C_inner)
    # intersecting circles: complex limiting points
    C_a = conic_of_circle(flange2cam, [0.0, 0.0], 5.0)
    C_b = conic_of_circle(flange2cam, [6.0, 0.0], 5.0)
    with pytest.raises(DegenerateError, match="intersect"):
        line_of_centers(C_a, C_b)
    with pytest.raises(InputError):
        line_of_centers(C_b, C_outer, rule="closest")


def test_equal_disjoint_circles_are_fine():
    # equal radii are not a degeneracy of the pencil (the limiting points stay distinct)
    rng = np.random.default_rng(8)
    flange2cam = random_flange2cam(rng)
    xy = {"a": [10.0, -5.0], "b": [-12.0, 3.0], "c": [2.0, 15.0]}
    C = {k: conic_of_circle(flange2cam, v, 3.0) for k, v in xy.items()}
    center = image_of_center(C["a"], C["b"], C["c"])
    assert np.abs(center - image_point(flange2cam, xy["a"])).max() < 1e-11


def test_intersect_lines_least_squares():
    # three lines through (2, 3) plus a perturbed fourth: the LSQ point is near (2, 3)
    lines = np.array([[1.0, 0.0, -2.0], [0.0, 1.0, -3.0], [1.0, 1.0, -5.0]])
    assert np.allclose(intersect_lines(lines), [2.0, 3.0])
    with pytest.raises(DegenerateError):
        intersect_lines(np.array([[1.0, 0.0, -2.0], [2.0, 0.0, -5.0]]))  # parallel


def test_conic_scale_and_sign_do_not_matter():
    rng = np.random.default_rng(9)
    flange2cam = random_flange2cam(rng)
    C = conic_of_circle(flange2cam, [0.0, 0.0], 25.0)
    p = circle_poses_from_conic(C, 25.0)
    q = circle_poses_from_conic(-3.7 * C, 25.0)
    assert all(np.allclose(a.center, b.center) and np.allclose(a.normal, b.normal)
               for a, b in zip(p, q))
    ellipse = conic_from_ellipse(0.01, 0.02, 0.05, 0.03, 0.3)
    assert len(circle_poses_from_conic(ellipse, 25.0)) == 2


def test_signature_rule_survives_a_grazing_view_where_the_closest_pair_rule_fails():
    # A view 89° from the face normal, 150 mm away: the vanishing point of the radical axis
    # falls among the limiting points and the paper's closest-pair rule picks a wrong pair.
    # (Over random views with tilts up to 85° this happened in ~0.4 % of the cases, all grazing.)
    flange2cam = np.array([
        [-0.824716568503552, -0.3506976655961589, -0.4436820133621946, -40.192824607900704],
        [-0.4957928806634488, 0.07089621373478107, 0.8655421112583207, 16.34881772511136],
        [-0.2720882230438598, 0.9338013033956832, -0.23234268797910948, 145.07765436355788],
        [0.0, 0.0, 0.0, 1.0]])
    C_pin = conic_of_circle(flange2cam, [20.0, 0.0], 3.0)
    C_outer = conic_of_circle(flange2cam, [0.0, 0.0], 25.0)
    centers = [np.r_[image_point(flange2cam, xy), 1.0] for xy in ([20.0, 0.0], [0.0, 0.0])]
    good = line_of_centers(C_pin, C_outer, rule="signature")
    bad = line_of_centers(C_pin, C_outer, rule="paper")
    assert max(abs(good @ c) for c in centers) < 1e-12
    assert max(abs(bad @ c) for c in centers) > 1e-3


@pytest.mark.parametrize("seed", range(20))
def test_vanishing_line_from_the_pencils_is_the_plane_normal(seed):
    rng = np.random.default_rng(300 + seed)
    flange2cam = random_flange2cam(rng)
    normal = flange2cam[:3, 2] * np.sign(flange2cam[2, 2])  # sign convention: third comp. >= 0
    circles = [([0.0, 0.0], 25.0), ([20.0, 0.0], 3.0), ([0.0, 20.0], 3.0), ([-20.0, 0.0], 3.0)]
    C = [conic_of_circle(flange2cam, *c) for c in circles]
    assert np.linalg.norm(vanishing_line_from_conics(C[1], C[0], C[2]) - normal) < 1e-10
    # collinear centres (pin, outer, opposite bolt) do not matter to this construction
    assert np.linalg.norm(vanishing_line_from_conics(C[1], C[0], C[3]) - normal) < 1e-10
    # it tells the two circle-pose solutions apart without any model dimension
    poses = circle_poses_from_conic(C[0], 25.0)
    line = vanishing_line_from_conics(C[1], C[0], C[2])
    gaps = [angle_between_deg(p.normal, line) for p in poses]
    gaps = [min(g, 180.0 - g) for g in gaps]
    true_index = int(np.argmin([angle_between_deg(p.normal, flange2cam[:3, 2]) for p in poses]))
    assert gaps[true_index] < 1e-7
    # and its pole gives each centre's image
    for c, conic in zip(circles, C):
        assert np.abs(image_of_center_from_normal(conic, line) -
                      image_point(flange2cam, c[0])).max() < 1e-10
