"""The renderer against independent facts: exact areas, analytic projections, ray geometry,
the noise model and the gamma edge shift. Every vision test trusts these images."""

import logging
import math
import time
from dataclasses import replace

import numpy as np
import pytest
from scipy.ndimage import map_coordinates, spline_filter
from scipy.stats import norm

from flangecal.camera import CameraModel
from flangecal.errors import InputError
from flangecal.flange import FlangeModel, Hole, paper_flange
from flangecal.geometry.transforms import (angle_between_deg, invert_transform,
                                           matrix_from_rotvec, transform_from, transform_points)
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.sim.render import (RenderOptions, defocus_kernel, encode, polygon_coverage,
                                  render_flange, srgb_encode,
                                  render_linear, render_truth)

log = logging.getLogger(__name__)

# A plain geometry scene: linear, no blur, no noise, no lighting effects.
FLAT = RenderOptions(face_level=1.0, hole_level=0.0, hole_wall_level=0.0, wall_level=0.0,
                     background_level=0.0, thickness=0.0, gamma=1.0)


def pinhole_camera(f=1600.0, width=1280, height=960) -> CameraModel:
    K = np.array([[f, 0.0, 641.3], [0.0, f * 1.0003, 478.6], [0.0, 0.0, 1.0]])
    return CameraModel(K, np.zeros(5), width, height)


def face_on(x, y, z, spin_deg=0.0) -> np.ndarray:
    """flange2cam with the face parallel to the image plane, normal towards the camera."""
    towards_camera = np.diag([1.0, -1.0, -1.0])
    return transform_from(towards_camera @ matrix_from_rotvec([0, 0, math.radians(spin_deg)]),
                          [x, y, z])


def tilted(camera, tilt_deg, distance=400.0, azimuth_deg=30.0, spin_deg=17.0) -> np.ndarray:
    """flange2cam at the image centre, face normal tilted from the viewing ray."""
    ray = np.array([0.02, -0.01, 1.0])
    ray /= np.linalg.norm(ray)
    az = math.radians(azimuth_deg)
    axis = np.cross(ray, [math.cos(az), math.sin(az), 0.0])
    axis /= np.linalg.norm(axis)
    normal = matrix_from_rotvec(axis * math.radians(tilt_deg)) @ -ray
    x = np.cross([0.0, 1.0, 0.0], normal)
    x /= np.linalg.norm(x)
    x = matrix_from_rotvec(normal * math.radians(spin_deg)) @ x
    return transform_from(np.column_stack([x, np.cross(normal, x), normal]), distance * ray)


# ---------------------------------------------------------------------------------------------
# rasteriser, against an independent per-pixel polygon clipper
def clip_area(poly, x0, y0, x1, y1) -> float:
    """Area of a polygon clipped to an axis-aligned box (Sutherland–Hodgman, then shoelace)."""
    pts = [tuple(p) for p in poly]
    for axis, bound, keep_less in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        out = []
        for i in range(len(pts)):
            p, q = pts[i], pts[(i + 1) % len(pts)]
            pin = (p[axis] <= bound) if keep_less else (p[axis] >= bound)
            qin = (q[axis] <= bound) if keep_less else (q[axis] >= bound)
            if pin:
                out.append(p)
            if pin != qin:
                t = (bound - p[axis]) / (q[axis] - p[axis])
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        pts = out
        if not pts:
            return 0.0
    return shoelace_area(np.array(pts))


def shoelace_area(poly) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def per_pixel_reference(poly, shape):
    H, W = shape
    ref = np.zeros(shape)
    for i in range(H):
        for j in range(W):
            ref[i, j] = clip_area(poly, j - 0.5, i - 0.5, j + 0.5, i + 0.5)
    return ref


def test_rotated_square_and_straddling_triangle_exact_areas():
    th = 0.37
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    square = np.array([[-2.5, -2.5], [2.5, -2.5], [2.5, 2.5], [-2.5, 2.5]]) @ rot.T + [5.23, 4.61]
    triangle = np.array([[1.3, 0.2], [8.9, 2.75], [3.1, 7.45]])   # vertices off the grid
    for poly in (square, triangle, triangle[::-1]):
        cov = polygon_coverage([poly], (10, 11))
        np.testing.assert_allclose(cov, per_pixel_reference(poly, (10, 11)), atol=1e-13)
    assert polygon_coverage([square], (10, 11)).sum() == pytest.approx(25.0, abs=1e-12)
    tri_area = 0.5 * abs((8.9 - 1.3) * (7.45 - 0.2) - (3.1 - 1.3) * (2.75 - 0.2))
    assert polygon_coverage([triangle], (10, 11)).sum() == pytest.approx(tri_area, abs=1e-12)


def test_clipping_at_image_border_windows_and_signed_holes():
    big = np.array([[-40.3, -7.2], [9.6, -3.1], [14.8, 30.5], [-2.2, 9.9]])   # far outside
    shape = (12, 9)
    ref = per_pixel_reference(big, shape)
    np.testing.assert_allclose(polygon_coverage([big], shape), ref, atol=1e-12)
    win = polygon_coverage([big], shape, window=(3, 2, 10, 7))
    np.testing.assert_allclose(win, ref[3:10, 2:7], atol=1e-12)
    outer = np.array([[0.5, 0.5], [8.0, 0.5], [8.0, 9.0], [0.5, 9.0]])
    hole = np.array([[2.2, 2.3], [5.1, 2.9], [4.0, 6.6]])
    diff = polygon_coverage([outer, hole], shape, signs=[1, -1])
    np.testing.assert_allclose(diff, per_pixel_reference(outer, shape)
                               - per_pixel_reference(hole, shape), atol=1e-12)


def _clip_half_plane(P, axis, bound, keep_less):
    Q = np.roll(P, -1, axis=0)
    p_in = P[:, axis] <= bound if keep_less else P[:, axis] >= bound
    q_in = Q[:, axis] <= bound if keep_less else Q[:, axis] >= bound
    cross = p_in != q_in
    t = np.where(cross, (bound - P[:, axis]) / np.where(cross, Q[:, axis] - P[:, axis], 1.0), 0.0)
    out = np.full((len(P), 2, 2), np.nan)
    out[p_in, 0] = P[p_in]
    out[cross, 1] = (P + t[:, None] * (Q - P))[cross]
    out = out.reshape(-1, 2)
    return out[~np.isnan(out[:, 0])]


def test_dense_contour_coverage_is_exact():
    """Boundary pixels of a real (tilted, distorted, thousands of vertices) contour polygon
    against a vectorised Sutherland–Hodgman clip of the whole polygon to each pixel."""
    camera = default_camera()
    pose = tilted(camera, 45.0, distance=330.0)
    px = render_truth(camera, paper_flange(), pose)["outer"]
    cov = polygon_coverage([px], (camera.height, camera.width))
    ii, jj = np.nonzero((cov > 0) & (cov < 1))
    assert len(ii) > 1000
    pick = np.random.default_rng(0).choice(len(ii), 400, replace=False)
    for i, j in zip(ii[pick], jj[pick]):
        P = px
        for axis, bound, keep_less in ((0, j - 0.5, False), (0, j + 0.5, True),
                                       (1, i - 0.5, False), (1, i + 0.5, True)):
            P = _clip_half_plane(P, axis, bound, keep_less)
        assert cov[i, j] == pytest.approx(shoelace_area(P) if len(P) >= 3 else 0.0, abs=1e-9)
    inside = (cov > 0) & ~((cov > 0) & (cov < 1))
    np.testing.assert_allclose(cov[inside], 1.0, atol=1e-12)


def test_rasteriser_many_vertices_area_and_timing():
    ang = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    discs = [np.column_stack([640 + r * np.cos(ang), 480 + 0.6 * r * np.sin(ang)])
             for r in (300.0, 250.0, 40.0, 30.0)]
    t0 = time.perf_counter()
    cov = polygon_coverage(discs, (960, 1280))
    elapsed = time.perf_counter() - t0
    log.info("rasterised 4 × 20000-vertex polygons on 1280×960 in %.3f s", elapsed)
    expected = sum(np.pi * 0.6 * r * r for r in (300.0, 250.0, 40.0, 30.0))
    assert cov.sum() == pytest.approx(expected, rel=1e-6)   # timing is logged, not asserted


# ---------------------------------------------------------------------------------------------
# geometry of the rendered image
def test_face_on_area_and_centroid_are_exact():
    camera = pinhole_camera()
    flange = paper_flange()
    pose = face_on(13.7, -8.2, 380.0, spin_deg=23.0)
    img = render_linear(camera, flange, pose, FLAT, np.random.default_rng(0))
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    Z = pose[2, 3]
    areas = [math.pi * flange.outer_radius ** 2] + [-math.pi * h.radius ** 2 for h in flange.holes]
    centres = [np.zeros(2)] + [h.center for h in flange.holes]
    area_mm2 = sum(areas)
    assert img.sum() == pytest.approx(area_mm2 * fx * fy / Z ** 2, rel=1e-4)
    # face-on the projection is affine, so the centroid maps to the centroid
    centroid_mm = sum(a * c for a, c in zip(areas, centres)) / area_mm2
    expected = camera.project(transform_points(pose, [[*centroid_mm, 0.0]]))[0]
    jj, ii = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    measured = np.array([(img * jj).sum(), (img * ii).sum()]) / img.sum()
    np.testing.assert_allclose(measured, expected, atol=1e-3)


def test_non_gaussian_psf_keeps_flux_and_centroid():
    # a symmetric, normalised PSF moves no light and no centroid: the face-on disc's area and
    # centroid stay those of the projection, whatever the PSF's shape
    camera = pinhole_camera()
    flange = paper_flange()
    pose = face_on(-6.1, 4.4, 360.0, spin_deg=-17.0)
    sharp = render_linear(camera, flange, pose, FLAT, np.random.default_rng(0))
    opts = replace(FLAT, blur_sigma_px=0.6, defocus_radius_px=1.7, halo_fraction=0.1,
                   halo_sigma_px=5.0)
    img = render_linear(camera, flange, pose, opts, np.random.default_rng(0))
    assert img.sum() == pytest.approx(sharp.sum(), rel=1e-6)
    jj, ii = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    centroid = lambda im: np.array([(im * jj).sum(), (im * ii).sum()]) / im.sum()  # noqa: E731
    np.testing.assert_allclose(centroid(img), centroid(sharp), atol=1e-3)
    # the disc kernel: its area over each pixel, the whole disc inside
    k = defocus_kernel(1.7)
    assert k.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(k, k.T, atol=1e-15)
    # a pixel wholly inside the disc holds 1/(πr²) of it, one wholly outside nothing
    c = k.shape[0] // 2
    assert k[c, c] == pytest.approx(1.0 / (math.pi * 1.7 ** 2), rel=0.01)
    yy, xx = np.mgrid[-c:c + 1, -c:c + 1]
    assert np.all(k[np.hypot(xx, yy) > 1.7 + math.sqrt(0.5)] == 0.0)
    # the halo's share of the light lands beyond the core: the profile far from the rim rises
    far = img[camera.height // 2, 5:40].mean() - sharp[camera.height // 2, 5:40].mean()
    assert far >= 0.0


def test_srgb_response_is_the_iec_curve():
    lin = np.array([0.0, 0.002, 0.0031308, 0.01, 0.18, 0.5, 1.0])
    # IEC 61966-2-1 reference values
    expected = np.array([0.0, 0.02584, 0.040449936, 0.0998528, 0.461356, 0.735357, 1.0])
    np.testing.assert_allclose(srgb_encode(lin), expected, atol=2e-6)
    flat = np.full((8, 8), 0.18)
    opts = replace(FLAT, response="srgb", bit_depth=16)
    assert encode(flat, opts, np.random.default_rng(0))[0, 0] == round(0.461356 * 65535)
    with pytest.raises(InputError, match="response"):
        replace(FLAT, response="log")
    with pytest.raises(InputError, match="halo_fraction"):
        replace(FLAT, halo_fraction=1.0)
    with pytest.raises(InputError, match="halo_sigma_px"):
        replace(FLAT, halo_fraction=0.1, halo_sigma_px=0.0)
    # a defocus disc below the kernel's sample spacing is all in the centre pixel
    np.testing.assert_array_equal(defocus_kernel(0.01)[2, 2], 1.0)


def test_flange_cut_by_the_image_border_keeps_exact_partial_area():
    camera = pinhole_camera()
    fx, fy, cx = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2]
    Z = 350.0
    opts = replace(FLAT, hole_level=1.0, hole_wall_level=1.0)   # the whole disc is uniform
    rho_x, rho_y = 25.0 * fx / Z, 25.0 * fy / Z
    for d_px in (40.0, -30.0):   # disc centre 40 px inside / 30 px outside the left border
        u = d_px - 0.5
        pose = face_on((u - cx) * Z / fx, 0.0, Z, spin_deg=11.0)
        img = render_linear(camera, paper_flange(), pose, opts, np.random.default_rng(0))
        d = d_px / rho_x   # in units of the (x-)radius: the disc is an ellipse ρx × ρy
        beyond = math.acos(d) - d * math.sqrt(1 - d * d)   # unit-circle segment past the line
        expected = rho_x * rho_y * (math.pi - beyond)
        assert img.sum() == pytest.approx(expected, rel=1e-5)   # chord deficit ~1e-6


@pytest.mark.parametrize("tilt", [20.0, 50.0])
def test_contours_are_the_projected_circles(tilt):
    camera = default_camera()
    flange = paper_flange()
    pose = tilted(camera, tilt)
    truth = render_truth(camera, flange, pose)
    cam2flange = invert_transform(pose)
    origin = cam2flange[:3, 3]
    for name, center, radius in flange.circles():
        px = truth[name]
        # independent path: back-project each contour pixel to the face plane z = 0
        rays = np.column_stack([camera.undistort(px), np.ones(len(px))]) @ cam2flange[:3, :3].T
        s = -origin[2] / rays[:, 2]
        on_plane = origin + s[:, None] * rays
        np.testing.assert_allclose(np.hypot(*(on_plane[:, :2] - center).T), radius, rtol=1e-9)
        # chord error below 1e-4 px: the curve between two samples bulges less than that
        ang = truth["angles"][name]
        mid = 0.5 * (ang + np.roll(ang, -1))
        mid[-1] += np.pi
        P = np.column_stack([center[0] + radius * np.cos(mid), center[1] + radius * np.sin(mid),
                             np.zeros_like(mid)])
        m = camera.project(transform_points(pose, P))
        a, b = px, np.roll(px, -1, axis=0)
        chord, rel = b - a, m - a
        sag = np.abs(chord[:, 0] * rel[:, 1] - chord[:, 1] * rel[:, 0]) / np.hypot(*chord.T)
        assert sag.max() < 1e-4
        np.testing.assert_allclose(truth["centers_px"][name],
                                   camera.project(transform_points(pose, [[*center, 0.0]]))[0])
    assert angle_between_deg(truth["normal_cam"], -pose[:3, 3]) == pytest.approx(tilt, abs=1e-9)


def test_contour_lies_on_conic_of_circle():
    from flangecal.geometry.conics import conic_of_circle  # independent of the renderer

    camera = default_camera()
    flange = paper_flange()
    pose = tilted(camera, 45.0, distance=300.0)
    truth = render_truth(camera, flange, pose)
    for name, center, radius in flange.circles():
        C = conic_of_circle(pose, center, radius)
        xn = camera.undistort(truth[name])
        value = np.einsum("ni,ij,nj->n", np.column_stack([xn, np.ones(len(xn))]), C,
                          np.column_stack([xn, np.ones(len(xn))]))
        grad = 2 * np.hypot(*(np.column_stack([xn, np.ones(len(xn))]) @ C)[:, :2].T)
        assert np.max(np.abs(value / grad)) * camera.K[0, 0] < 1e-6   # px


def test_rendered_edges_sit_on_the_true_distorted_contours():
    """The 50 % crossing of every blurred edge lies on the truth contour, up to the known
    curvature shift σ²κ/2 towards the centre of curvature (σ large enough that the pixel
    samples can be interpolated without aliasing)."""
    camera = default_camera()
    flange = paper_flange()
    pose = tilted(camera, 45.0, distance=330.0)
    sigma = 1.5
    opts = replace(FLAT, face_level=0.8, background_level=0.1, hole_level=0.1,
                   hole_wall_level=0.1, blur_sigma_px=sigma)
    img = render_linear(camera, flange, pose, opts, np.random.default_rng(0))
    truth = render_truth(camera, flange, pose)
    r0, c0 = (np.floor(truth["outer"].min(axis=0)) - 12).astype(int)[::-1]
    coeffs = spline_filter(img[r0:r0 + 400, c0:c0 + 400], order=3)
    var = sigma ** 2 + 1 / 12   # Gaussian ⊗ pixel box
    for name in ("outer", "pin", "bolt2"):
        px = truth[name]
        idx = np.linspace(0, len(px) - 1, 120).astype(int)
        # unit normal towards the centre of curvature, and the curvature, from neighbours
        a, b, c = np.roll(px, 3, axis=0)[idx], px[idx], np.roll(px, -3, axis=0)[idx]
        ab, bc, ca = (np.hypot(*(p - q).T) for p, q in ((a, b), (b, c), (c, a)))
        twice_area = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
        kappa = 2 * twice_area / (ab * bc * ca)
        inward = 0.5 * (a + c) - b
        inward /= np.hypot(*inward.T)[:, None]
        offsets = np.linspace(-4, 4, 321)
        samples = b[:, None, :] + offsets[None, :, None] * inward[:, None, :]
        prof = map_coordinates(coeffs, [samples[..., 1] - r0, samples[..., 0] - c0], order=3,
                               prefilter=False)
        level = 0.45
        # the edge: the sign change of (prof - level) nearest to the contour
        above = prof > level
        k = np.argmax(above[:, 1:] != above[:, :-1], axis=1)
        n = np.arange(len(k))
        frac = (prof[n, k] - level) / (prof[n, k] - prof[n, k + 1])
        crossing = offsets[k] + frac * (offsets[1] - offsets[0])
        # residue ≤ 0.01 px: the spline reconstruction of the pixel samples, not the image
        # (test_dense_contour_coverage_is_exact shows the pixels exact to 1e-9)
        atol = 0.012 if name == "outer" else 0.025
        np.testing.assert_allclose(crossing, var * kappa / 2, atol=atol)


def test_visible_hole_bottom_is_seen_through_the_opening():
    camera = default_camera()
    flange = paper_flange()
    depth = 10.0
    opts = replace(FLAT, hole_depth=depth)
    for tilt in (8.0, 18.0):   # at 10 mm depth a Ø6 bottom hides beyond ~30°
        pose = tilted(camera, tilt, distance=320.0)
        truth = render_truth(camera, flange, pose, hole_depth=depth)
        cam2flange = invert_transform(pose)
        origin = cam2flange[:3, 3]
        n_visible = 0
        for hole in flange.holes:
            outline = truth["hole_bottoms"][hole.name]
            if outline is None:
                continue
            n_visible += 1
            rays = (np.column_stack([camera.undistort(outline), np.ones(len(outline))])
                    @ cam2flange[:3, :3].T)
            for z in (0.0, -depth):   # inside the opening AND inside the bottom disc
                s = (z - origin[2]) / rays[:, 2]
                d = np.hypot(*((origin + s[:, None] * rays)[:, :2] - hole.center).T)
                assert d.max() < hole.radius * (1 + 1e-9)
            # and the outline touches both circles (a lens of two arcs, or the bottom circle)
            s0 = -origin[2] / rays[:, 2]
            d0 = np.hypot(*((origin + s0[:, None] * rays)[:, :2] - hole.center).T)
            assert np.mean(np.isclose(d0, hole.radius, rtol=1e-9)) > (0.2 if tilt > 10 else 0.0)
        assert n_visible == len(flange.holes)
        # the rendered dark bottom area matches the outline areas (exact coverage)
        lin = render_linear(camera, flange, pose, replace(opts, face_level=0.0, hole_level=1.0),
                            np.random.default_rng(0))
        area = sum(shoelace_area(o) for o in truth["hole_bottoms"].values() if o is not None)
        assert lin.sum() == pytest.approx(area, rel=1e-9)
    # steep and deep: the bottom disappears behind the opening's rim
    steep = render_truth(camera, flange, tilted(camera, 55.0), hole_depth=20.0)
    assert all(v is None for v in steep["hole_bottoms"].values())


def test_side_wall_shows_on_the_visible_side_only():
    camera = default_camera()
    flange = paper_flange()
    thickness = 8.0
    wall = 0.5
    opts = replace(FLAT, face_level=0.9, background_level=0.1, wall_level=wall, thickness=thickness,
                   hole_level=0.05, hole_wall_level=0.3)
    pose = tilted(camera, 40.0)
    img = render_linear(camera, flange, pose, opts, np.random.default_rng(0))
    truth = render_truth(camera, flange, pose, thickness=thickness)
    shape = img.shape
    outer = polygon_coverage([truth["outer"]], shape)
    sil = polygon_coverage([truth["silhouette"]], shape)
    wall_px = (outer == 0) & (sil > 1 - 1e-12)
    assert wall_px.sum() > 500
    np.testing.assert_allclose(img[wall_px], wall, atol=1e-12)
    np.testing.assert_allclose(img[sil == 0], 0.1, atol=1e-12)
    # independent ray test: every wall pixel's ray hits the mantle on its camera-facing side
    ii, jj = np.nonzero(wall_px)
    rays = np.column_stack([camera.undistort(np.column_stack([jj, ii])), np.ones(len(ii))])
    cam2flange = invert_transform(pose)
    C = cam2flange[:3, 3]
    D = rays @ cam2flange[:3, :3].T
    a = D[:, 0] ** 2 + D[:, 1] ** 2
    b = 2 * (C[0] * D[:, 0] + C[1] * D[:, 1])
    c = C[0] ** 2 + C[1] ** 2 - flange.outer_radius ** 2
    disc = b * b - 4 * a * c
    assert np.all(disc > 0)
    s = (-b - np.sqrt(disc)) / (2 * a)
    X = C + s[:, None] * D
    assert np.all((X[:, 2] < 1e-9) & (X[:, 2] > -thickness - 1e-9))
    outward = np.column_stack([X[:, :2], np.zeros(len(X))])
    assert np.all(np.einsum("ij,ij->i", outward, C - X) > 0)
    # face-on, camera on the axis: no wall at all (identical to the thin plate)
    on_axis = face_on(0.0, 0.0, 400.0)
    thick_img = render_linear(camera, flange, on_axis, opts, np.random.default_rng(0))
    thin_img = render_linear(camera, flange, on_axis, replace(opts, thickness=0.0),
                             np.random.default_rng(0))
    np.testing.assert_allclose(thick_img, thin_img, atol=1e-12)


def test_refuses_flange_behind_camera_or_turned_away():
    camera = default_camera()
    flange = paper_flange()
    with pytest.raises(InputError, match="behind the camera"):
        render_flange(camera, flange, face_on(0, 0, -400.0), RenderOptions.clean())
    with pytest.raises(InputError, match="behind the camera"):
        render_truth(camera, flange, face_on(0, 0, 10.0))   # rim straddles the camera plane
    away = transform_from(np.eye(3), [0.0, 0.0, 400.0])      # z of the face away from camera
    with pytest.raises(InputError, match="back of the flange"):
        render_flange(camera, flange, away, RenderOptions.clean())


# ---------------------------------------------------------------------------------------------
# photometry
def test_noise_statistics_follow_poisson_plus_read_model():
    photons, read_dn, level = 2000.0, 1.5, 0.3
    flat = np.full((400, 400), level)
    opts = RenderOptions(shot_noise=photons, read_noise=read_dn)
    img = encode(flat, opts, np.random.default_rng(1)).astype(float)
    var_model = 255 ** 2 * level / photons + read_dn ** 2 + 1 / 12
    assert img.mean() == pytest.approx(255 * level, abs=0.05)
    assert img.var() == pytest.approx(var_model, rel=0.02)
    # gamma-encoded: the delta method through E = 255·L^γ
    g = 1 / 2.2
    img = encode(flat, replace(opts, gamma=g), np.random.default_rng(2)).astype(float)
    slope = 255 * g * level ** (g - 1)
    var_lin = level / photons + (read_dn / 255) ** 2
    assert img.mean() == pytest.approx(255 * level ** g, abs=0.15)
    assert img.var() == pytest.approx(slope ** 2 * var_lin + 1 / 12, rel=0.03)


def test_noise_on_a_rendered_flat_face_patch():
    camera = pinhole_camera()
    flange = paper_flange()
    pose = face_on(0.0, 0.0, 300.0)
    opts = replace(FLAT, face_level=0.5, background_level=0.1, shot_noise=3000.0, read_noise=1.0)
    img = render_flange(camera, flange, pose, opts, np.random.default_rng(3)).astype(float)
    face = render_truth(camera, flange, pose)["face_coverage"] == 1.0
    assert face.sum() > 40000
    assert img[face].mean() == pytest.approx(127.5, abs=0.05)
    assert img[face].var() == pytest.approx(255 ** 2 * 0.5 / 3000 + 1.0 + 1 / 12, rel=0.03)


def _edge_crossing_px(img, center, radii, lo, hi, n_dir=90):
    """Mean radius where radial profiles cross (lo + hi)/2, cubic interpolation."""
    theta = np.linspace(0, 2 * np.pi, n_dir, endpoint=False)
    r_max = int(radii.max()) + 8
    c0 = np.floor(center).astype(int) - r_max
    coeffs = spline_filter(img[c0[1]:c0[1] + 2 * r_max + 1, c0[0]:c0[0] + 2 * r_max + 1], order=3)
    center = center - c0
    crossings = []
    for t in theta:
        x = center[0] + radii * math.cos(t)
        y = center[1] + radii * math.sin(t)
        prof = map_coordinates(coeffs, [y, x], order=3, prefilter=False)
        level = 0.5 * (lo + hi)
        k = np.nonzero((prof[:-1] >= level) & (prof[1:] < level))[0][0]
        step = radii[1] - radii[0]
        crossings.append(radii[k] + (prof[k] - level) / (prof[k] - prof[k + 1]) * step)
    return float(np.mean(crossings))


def test_gamma_makes_the_bright_face_look_larger():
    camera = CameraModel(np.array([[1600.0, 0, 640.0], [0, 1600.0, 480.0], [0, 0, 1]]),
                         np.zeros(5), 1280, 960)
    # holes near the centre, far from the rim profile
    flange = FlangeModel("test", 50.0, (Hole("pin", 6.0, 0.0, 2.0, "pin"),
                                        Hole("b1", -6.0, 3.0, 2.0, "bolt"),
                                        Hole("b2", -6.0, -3.0, 2.0, "bolt")))
    pose = face_on(0.0, 0.0, 300.0)
    radius_px = 25.0 * 1600.0 / 300.0
    face, bg, sigma = 0.8, 0.1, 1.2
    base = replace(FLAT, face_level=face, background_level=bg, blur_sigma_px=sigma, bit_depth=16)
    center = np.array([640.0, 480.0])
    radii = np.linspace(radius_px - 6, radius_px + 6, 241)
    full = 65535.0
    img1 = encode(render_linear(camera, flange, pose, base, np.random.default_rng(0)), base,
                  np.random.default_rng(0)).astype(float)
    r1 = _edge_crossing_px(img1, center, radii, bg * full, face * full)
    g = 1 / 2.2
    enc = replace(base, gamma=g)
    img2 = encode(render_linear(camera, flange, pose, enc, np.random.default_rng(0)), enc,
                  np.random.default_rng(0)).astype(float)
    r2 = _edge_crossing_px(img2, center, radii, bg ** g * full, face ** g * full)
    # prediction: a straight edge blurred by the Gaussian ⊗ the pixel box (σ² + 1/12)
    s_eff = math.sqrt(sigma ** 2 + 1 / 12)
    mid_linear = (0.5 * (bg ** g + face ** g)) ** (1 / g)
    predicted = -s_eff * norm.ppf((mid_linear - bg) / (face - bg))
    assert r1 == pytest.approx(radius_px, abs=0.02)
    assert r2 - r1 > 0.2
    assert r2 - r1 == pytest.approx(predicted, abs=0.03)


def test_output_types_colour_and_bit_depth():
    camera = default_camera(1024, 768)
    flange = paper_flange()
    pose = sample_flange2cam(np.random.default_rng(4), camera, flange)
    grey = render_flange(camera, flange, pose, RenderOptions.realistic(), np.random.default_rng(5))
    assert grey.shape == (768, 1024) and grey.dtype == np.uint8
    bgr = render_flange(camera, flange, pose, replace(RenderOptions.realistic(), color=True),
                        np.random.default_rng(5))
    assert bgr.shape == (768, 1024, 3) and bgr.dtype == np.uint8
    assert not np.array_equal(bgr[..., 0], bgr[..., 2])
    deep = render_flange(camera, flange, pose, replace(RenderOptions.clean(), bit_depth=12))
    assert deep.dtype == np.uint16 and 3000 < deep.max() <= 4095
    again = render_flange(camera, flange, pose, RenderOptions.realistic(), np.random.default_rng(5))
    np.testing.assert_array_equal(grey, again)   # reproducible from the generator


def test_presets_render_fast_and_the_face_is_the_brightest_large_region():
    camera = default_camera()
    flange = paper_flange()
    rng = np.random.default_rng(11)
    pose = sample_flange2cam(rng, camera, flange, tilt_deg=(35, 50))
    truth = render_truth(camera, flange, pose)
    face = truth["face_coverage"] == 1.0
    for opts in (RenderOptions.clean(), RenderOptions.realistic(), RenderOptions.thick()):
        t0 = time.perf_counter()
        img = render_flange(camera, flange, pose, opts, np.random.default_rng(12))
        log.info("render %s 1280×960: %.3f s", opts.wall_shading, time.perf_counter() - t0)
        ring = (truth["face_coverage"] == 0) & (polygon_coverage([truth["silhouette"]],
                                                                 img.shape) == 0)
        assert np.median(img[face]) > np.median(img[ring]) + 40


def test_clutter_stays_clear_of_the_flange_but_comes_close():
    import cv2

    camera = default_camera()
    flange = paper_flange()
    opts = replace(RenderOptions.thick(), wrist=False, clutter=12, blur_sigma_px=0.0,
                   illumination_gradient=0.0, vignetting=0.0, highlight=0.0, face_texture=0.0)
    rng = np.random.default_rng(8)
    nearest = []
    for seed in range(3):
        pose = sample_flange2cam(rng, camera, flange)
        with_clutter = render_linear(camera, flange, pose, opts, np.random.default_rng(seed))
        without = render_linear(camera, flange, pose, replace(opts, clutter=0),
                                np.random.default_rng(seed))
        truth = render_truth(camera, flange, pose, thickness=opts.thickness)
        body = polygon_coverage([truth["silhouette"]], with_clutter.shape) > 0
        gap = int(opts.clutter_gap_px)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * gap + 1, 2 * gap + 1))
        clear = cv2.dilate(body.astype(np.uint8), kernel).astype(bool)
        changed = np.abs(with_clutter - without) > 1e-12
        assert changed.any() and not np.any(changed & clear)
        dist = cv2.distanceTransform((~body).astype(np.uint8), cv2.DIST_L2, 5)
        nearest.append(dist[changed].min())
    assert min(nearest) < 20.0     # some clutter sits right beside the flange


def test_randomized_options_render_thin_and_thick_scenes():
    camera = default_camera(1024, 768)
    flange = paper_flange()
    rng = np.random.default_rng(21)
    for thick in (False, True):
        opts = RenderOptions.randomized(rng, thick=thick)
        assert (opts.thickness > 0) == thick and opts.wrist == thick
        assert opts.face_level - opts.background_level >= 0.25 and opts.gamma < 1
        pose = sample_flange2cam(rng, camera, flange)
        img = render_flange(camera, flange, pose, opts, np.random.default_rng(1))
        face = render_truth(camera, flange, pose)["face_coverage"] == 1.0
        assert np.median(img[face]) > np.median(img[~face]) + 20


# ---------------------------------------------------------------------------------------------
# cameras and poses
def test_default_camera_is_realistic():
    for w, h in ((1280, 960), (1024, 768)):
        camera = default_camera(w, h)
        assert (camera.width, camera.height) == (w, h)
        width_px = 50.0 * camera.K[0, 0] / 400.0
        assert 150 <= width_px <= 210
        assert abs(camera.K[0, 2] - (w - 1) / 2) > 1 and abs(camera.K[1, 2] - (h - 1) / 2) > 1
        k1, k2, p1, p2, k3 = camera.dist
        assert -0.2 <= k1 <= -0.1 and all(v != 0 for v in (k2, p1, p2, k3))


def test_sampled_poses_respect_distance_tilt_and_image_margin():
    camera = default_camera()
    flange = paper_flange(thickness=8.0)
    rng = np.random.default_rng(7)
    tilts = []
    for _ in range(25):
        pose = sample_flange2cam(rng, camera, flange, distance_mm=(280, 520), tilt_deg=(5, 55),
                                 margin_px=20)
        c = pose[:3, 3]
        assert 280 <= np.linalg.norm(c) <= 520
        tilt = angle_between_deg(pose[:3, 2], -c)
        tilts.append(tilt)
        assert 5 - 1e-9 <= tilt <= 55 + 1e-9
        truth = render_truth(camera, flange, pose)
        for pts in (truth["outer"], truth["silhouette"]):
            assert pts.min() >= 20 - 1e-6
            assert np.all(pts[:, 0] <= camera.width - 21 + 1e-6)
            assert np.all(pts[:, 1] <= camera.height - 21 + 1e-6)
        np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)
        assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    assert max(tilts) - min(tilts) > 30    # the range is actually explored
    with pytest.raises(InputError, match="no pose"):
        sample_flange2cam(rng, camera, flange, distance_mm=(40, 50), max_tries=50)
