"""A second, independent flange renderer: per-ray geometry and shading under a point light.

:func:`flangecal.sim.render.render_flange` composites analytic polygon layers of given
radiance (exact area coverage) and shares the pipeline's camera model.  This module traces
rays instead, so that the pose pipeline can be checked on images it was not developed on:

- **Camera**: every sub-pixel ray comes from OpenCV's own iterative undistortion
  (``cv2.undistortPoints`` with a termination criterion), not from :class:`flangecal.camera.CameraModel`; the pixel
  (0, 0) is centred at (0, 0), as in OpenCV.
- **Geometry**: the face (z = 0, the holes cut out), each hole's inner wall and bottom
  (z = −``hole_depth``), the flange's side wall (radius R, z from 0 to −thickness), a wrist body
  behind it (its front annulus at z = −thickness and its mantle), a background plane.  Each ray
  takes its first hit; coverage comes from ``supersample``² rays per pixel inside the flange's
  bounding box (one ray per pixel on the background outside it).
- **Shading**: a point light at ``light_cam`` (camera frame, mm) plus ambient light; Lambert
  diffuse on every surface, a Blinn–Phong specular lobe on the machined face and the side wall
  (so the face is brighter towards the highlight and the side wall's brightness follows its
  normal around the cylinder), inverse-square fall-off, and shadows inside the holes (a point of
  a hole's wall or bottom is lit only when its segment towards the light leaves through the
  hole's mouth: crescents are partly lit, partly in shadow, as on a real flange) and on the
  wrist's front annulus behind the flange.
- **Sensor**: the same PSF, shot and read noise and encoding as the main renderer
  (:func:`flangecal.sim.render.apply_psf` and :func:`~flangecal.sim.render.encode`).

It is slower than the main renderer (about 1–3 s per image) and has no clutter; it exists to
test and benchmark, not to replace it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import CameraModel
from ..errors import InputError
from ..flange import FlangeModel
from .render import RenderOptions, apply_psf, encode


@dataclass(frozen=True)
class RaycastOptions:
    """Scene, light and sensor of :func:`raycast_flange`.

    Parameters
    ----------
    thickness : float or None
        Side-wall height, mm; None: ``flange.thickness``.
    hole_depth : float
        Depth of the holes (mm); their bottom is the plane z = −hole_depth.
    wrist : bool
        A wrist body behind a flange with a side wall (Ø ``wrist_diameter``, ``wrist_length``).
    wrist_diameter : float or None
        mm; None: 1.4 × the flange's outer diameter.
    wrist_length : float
    light_cam : tuple of 3 floats
        Point light position in the camera frame, mm (near the camera, off to one side).
    light_power : float
        Scale of the light: the direct diffuse radiance of a surface facing the light at
        ``reference_mm`` from it is ``light_power · albedo`` (inverse-square in the distance).
    reference_mm : float or None
        None: the flange centre's distance from the light (an exposure set for the flange).
    ambient : float
        Share of uniform ambient light (every surface, also in shadow).
    face_albedo, wall_albedo, hole_albedo, wrist_albedo : float
        Diffuse reflectance of the face, the side wall, the holes' walls and bottoms, the wrist.
    specular : float
        Blinn–Phong specular weight on the face and side wall (metal).
    shininess : float
        Blinn–Phong exponent.
    background_level : float
        Radiance of the background plane (a linear ramp of ``background_gradient`` across the
        image).
    background_gradient : float
    supersample : int
        Rays per pixel per axis inside the flange's bounding box.
    sensor : RenderOptions
        PSF, noise and encoding (``blur_sigma_px``, ``shot_noise``, ``read_noise``, ``gamma``,
        ``bit_depth``, …; its scene fields are ignored).
    """

    thickness: float | None = None
    hole_depth: float = 9.0
    wrist: bool = True
    wrist_diameter: float | None = None
    wrist_length: float = 100.0
    light_cam: tuple = (-180.0, -140.0, 40.0)
    light_power: float = 0.85
    reference_mm: float | None = None
    ambient: float = 0.12
    face_albedo: float = 0.75
    wall_albedo: float = 0.6
    hole_albedo: float = 0.45
    wrist_albedo: float = 0.15
    specular: float = 0.12
    shininess: float = 12.0
    background_level: float = 0.18
    background_gradient: float = 0.2
    supersample: int = 4
    sensor: RenderOptions = RenderOptions(blur_sigma_px=1.2, gamma=1 / 2.2, shot_noise=4000.0,
                                          read_noise=2.0)

    def __post_init__(self) -> None:
        if not (isinstance(self.supersample, int) and 1 <= self.supersample <= 16):
            raise InputError(f"RaycastOptions.supersample is {self.supersample!r}, expected an "
                             f"integer in 1..16.")
        if self.reference_mm is not None and not (math.isfinite(self.reference_mm)
                                                  and self.reference_mm > 0):
            raise InputError(f"RaycastOptions.reference_mm is {self.reference_mm!r}, expected "
                             f"None or a distance > 0 mm.")
        for name in ("hole_depth", "wrist_length", "light_power", "shininess",
                     "background_level", "background_gradient", "specular"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"RaycastOptions.{name} is {v!r}, expected a finite number ≥ 0.")
        for name in ("ambient", "face_albedo", "wall_albedo", "hole_albedo", "wrist_albedo"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise InputError(f"RaycastOptions.{name} is {v!r}, expected a number in [0, 1].")

    @classmethod
    def randomized(cls, rng: np.random.Generator, flange2cam, thick: bool,
                   ring_light: float = 1 / 3) -> "RaycastOptions":
        """Light, materials and sensor drawn at random for one view ``flange2cam``.

        The light is a ring light at the lens (with probability ``ring_light`` per draw: every
        visible surface lit, the holes' bottoms too) or a lamp 100–400 mm beside the camera, placed so that it
        lights the face at ≥ 60° from grazing (cos ≥ 0.5: an ordinary set-up, the face the
        brightest large surface); the exposure puts the face at 0.5–0.85 of full scale. Face
        albedo 0.5–0.9, side wall 0.3–1.0 × the face's (with its own specular lobe), holes'
        walls 0.2–0.7, wrist 0.05–0.25, background 0.05–0.3, holes 6–15 mm deep, PSF 0.8–1.6 px,
        gamma 1/2.4–1/1.8, 1500–8000 e⁻, read noise 1–3 DN.
        """
        T = np.asarray(flange2cam, dtype=np.float64)
        centre, normal = T[:3, 3], T[:3, 2]
        for _ in range(200):
            if rng.random() < ring_light:
                r, phi = rng.uniform(0.0, 30.0), rng.uniform(0.0, 2 * math.pi)
                light = np.array([r * math.cos(phi), r * math.sin(phi), 0.0])
            else:
                r, phi = rng.uniform(100.0, 400.0), rng.uniform(0.0, 2 * math.pi)
                light = np.array([r * math.cos(phi), r * math.sin(phi), rng.uniform(-50, 200)])
            to_light = light - centre
            cos_face = float(normal @ to_light / np.linalg.norm(to_light))
            if cos_face >= 0.5:
                break
        face = rng.uniform(0.5, 0.9)
        ambient = rng.uniform(0.05, 0.2)
        level = rng.uniform(0.5, 0.85)
        power = (level / face - ambient) / ((1.0 - ambient) * max(cos_face, 0.5))
        return cls(thickness=None, hole_depth=rng.uniform(6.0, 15.0), wrist=thick,
                   light_cam=tuple(light), light_power=float(max(power, 0.1)),
                   reference_mm=None, ambient=ambient, face_albedo=face,
                   wall_albedo=min(1.0, face * rng.uniform(0.3, 1.0)),
                   hole_albedo=rng.uniform(0.2, 0.7), wrist_albedo=rng.uniform(0.05, 0.25),
                   specular=rng.uniform(0.0, 0.25), shininess=rng.uniform(5.0, 40.0),
                   background_level=rng.uniform(0.05, 0.3),
                   background_gradient=rng.uniform(0.0, 0.4),
                   sensor=RenderOptions(blur_sigma_px=rng.uniform(0.8, 1.6),
                                        gamma=1.0 / rng.uniform(1.8, 2.4),
                                        shot_noise=rng.uniform(1500.0, 8000.0),
                                        read_noise=rng.uniform(1.0, 3.0)))


# --------------------------------------------------------------------------------------------
# ray geometry, in the flange frame (origin o (3,), directions d (N, 3))
def _plane_hits(o, d, z0):
    """Ray parameter of the plane z = z0 (inf where the ray runs parallel or away)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (z0 - o[2]) / d[:, 2]
    return np.where(np.isfinite(s) & (s > 0), s, np.inf)


def _cylinder_roots(o, d, center_xy, radius):
    """Both ray parameters (N,), (N,) where the ray meets the infinite cylinder of ``radius``
    about the axis through ``center_xy`` parallel to z (nan where it misses)."""
    ox, oy = o[0] - center_xy[0], o[1] - center_xy[1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2.0 * (ox * d[:, 0] + oy * d[:, 1])
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(disc)
        s1 = (-b - root) / (2.0 * a)
        s2 = (-b + root) / (2.0 * a)
    return s1, s2


def _light_passes_disc(points, light_f, center_xy, radius):
    """True where the segment from ``points`` (below the face plane) towards the light crosses
    the plane z = 0 inside the disc of ``radius`` about ``center_xy``."""
    to_light = light_f - points
    with np.errstate(divide="ignore", invalid="ignore"):
        u = -points[:, 2] / to_light[:, 2]
    cross = points[:, :2] + u[:, None] * to_light[:, :2]
    return (to_light[:, 2] > 0) & (np.hypot(cross[:, 0] - center_xy[0],
                                            cross[:, 1] - center_xy[1]) <= radius)


def _shade(points, normals, albedo, light_f, cam_f, opts, specular, lit=None, ref2=1.0):
    """Radiance of surface points (flange frame): ambient + Lambert (+ Blinn–Phong)."""
    to_light = light_f - points
    dist2 = np.sum(to_light * to_light, axis=1)
    l = to_light / np.sqrt(dist2)[:, None]
    to_cam = cam_f - points
    v = to_cam / np.linalg.norm(to_cam, axis=1)[:, None]
    ndl = np.sum(normals * l, axis=1)
    direct = np.maximum(ndl, 0.0) * (ref2 / dist2)
    if lit is not None:
        direct = direct * lit
    radiance = albedo * (opts.ambient + (1.0 - opts.ambient) * opts.light_power * direct)
    if specular > 0:
        h = l + v
        h /= np.linalg.norm(h, axis=1)[:, None]
        ndh = np.maximum(np.sum(normals * h, axis=1), 0.0)
        spec = specular * opts.light_power * ndh ** opts.shininess * (ndl > 0)
        if lit is not None:
            spec = spec * lit
        radiance = radiance + spec * (ref2 / dist2)
    return radiance


def _trace(o, d, flange: FlangeModel, thickness: float, opts: RaycastOptions, light_f, cam_f,
           ref2: float):
    """Linear radiance (N,) of the rays from ``o`` along ``d`` (flange frame); NaN: background.
    ``ref2``: the squared distance from the light at which the inverse-square law is 1."""
    _shade_ = functools.partial(_shade, ref2=ref2)
    n = len(d)
    out = np.full(n, np.nan)
    R = 0.5 * flange.outer_diameter
    s_face = _plane_hits(o, d, 0.0)
    p0 = o + s_face[:, None] * d
    r0 = np.hypot(p0[:, 0], p0[:, 1])
    on_disc = np.isfinite(s_face) & (r0 <= R)
    in_hole = np.full(n, -1)
    for k, h in enumerate(flange.holes):
        inside = on_disc & (np.hypot(p0[:, 0] - h.x, p0[:, 1] - h.y) < 0.5 * h.diameter)
        in_hole[inside] = k
    face = on_disc & (in_hole < 0)
    if face.any():
        pts = p0[face]
        nrm = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
        out[face] = _shade_(pts, nrm, opts.face_albedo, light_f, cam_f, opts, opts.specular)
    depth = float(opts.hole_depth)
    for k, h in enumerate(flange.holes):
        sel = in_hole == k
        if not sel.any():
            continue
        c, r = np.array([h.x, h.y]), 0.5 * h.diameter
        dk = d[sel]
        _, s_exit = _cylinder_roots(o, dk, c, r)
        z_exit = o[2] + s_exit * dk[:, 2]
        on_wall = np.isfinite(s_exit) & (z_exit >= -depth)
        s_bottom = _plane_hits(o, dk, -depth)
        s_hit = np.where(on_wall, s_exit, s_bottom)
        pts = o + s_hit[:, None] * dk
        radial = pts[:, :2] - c
        nrm = np.where(on_wall[:, None],
                       np.column_stack([-radial / r, np.zeros(len(pts))]),
                       np.array([0.0, 0.0, 1.0]))
        # lit only when the segment towards the light leaves through the hole's mouth
        lit = _light_passes_disc(pts, light_f, c, r).astype(np.float64)
        vals = _shade_(pts, nrm, opts.hole_albedo, light_f, cam_f, opts, 0.0, lit)
        idx = np.flatnonzero(sel)
        out[idx] = vals
    rest = ~on_disc
    if thickness > 0 and rest.any():
        idx = np.flatnonzero(rest)
        dr = d[idx]
        s_best = np.full(len(idx), np.inf)
        kind = np.zeros(len(idx), dtype=int)       # 0 none, 1 side wall, 2 wrist front, 3 mantle
        s_side, _ = _cylinder_roots(o, dr, (0.0, 0.0), R)
        z_side = o[2] + s_side * dr[:, 2]
        ok = np.isfinite(s_side) & (s_side > 0) & (z_side <= 0) & (z_side >= -thickness)
        s_best = np.where(ok, s_side, s_best)
        kind = np.where(ok, 1, kind)
        if opts.wrist:
            Rw = 0.5 * (opts.wrist_diameter if opts.wrist_diameter is not None
                        else 1.4 * flange.outer_diameter)
            s_front = _plane_hits(o, dr, -thickness)
            pf = o + np.where(np.isfinite(s_front), s_front, 0.0)[:, None] * dr
            rf = np.hypot(pf[:, 0], pf[:, 1])
            ok = np.isfinite(s_front) & (rf >= R) & (rf <= Rw) & (s_front < s_best)
            s_best = np.where(ok, s_front, s_best)
            kind = np.where(ok, 2, kind)
            s_man, _ = _cylinder_roots(o, dr, (0.0, 0.0), Rw)
            z_man = o[2] + s_man * dr[:, 2]
            ok = (np.isfinite(s_man) & (s_man > 0) & (z_man <= -thickness)
                  & (z_man >= -thickness - opts.wrist_length) & (s_man < s_best))
            s_best = np.where(ok, s_man, s_best)
            kind = np.where(ok, 3, kind)
        hit = kind > 0
        pts = o + np.where(hit, s_best, 0.0)[:, None] * dr
        vals = np.full(len(idx), np.nan)
        radial = np.column_stack([pts[:, 0], pts[:, 1], np.zeros(len(pts))])
        radial /= np.maximum(np.linalg.norm(radial, axis=1), 1e-12)[:, None]
        m = kind == 1
        if m.any():
            vals[m] = _shade_(pts[m], radial[m], opts.wall_albedo, light_f, cam_f, opts,
                             opts.specular)
        m = kind == 2
        if m.any():
            # in the flange's shadow when the segment towards the light crosses the face disc
            lit = ~_light_passes_disc(pts[m], light_f, (0.0, 0.0), R)
            nrm = np.tile([0.0, 0.0, 1.0], (int(m.sum()), 1))
            vals[m] = _shade_(pts[m], nrm, opts.wrist_albedo, light_f, cam_f, opts, 0.0,
                             lit.astype(np.float64))
        m = kind == 3
        if m.any():
            vals[m] = _shade_(pts[m], radial[m], opts.wrist_albedo, light_f, cam_f, opts, 0.0)
        out[idx] = vals
    return out


def _rays_cam(camera: CameraModel, px: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions (N, 3) of pixel positions (N, 2), by OpenCV's undistortion."""
    K = np.asarray(camera.K, dtype=np.float64)
    dist = np.asarray(camera.dist, dtype=np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-13)
    xy = cv2.undistortPoints(px.reshape(-1, 1, 2).astype(np.float64), K, dist, None, np.eye(3), np.eye(3),
                                 crit).reshape(-1, 2)
    return np.column_stack([xy, np.ones(len(xy))])


def _bbox(camera: CameraModel, flange: FlangeModel, flange2cam, thickness, opts, pad=4):
    R = 0.5 * flange.outer_diameter
    radii_z = [(R, 0.0)]
    if thickness > 0:
        radii_z.append((R, -thickness))
        if opts.wrist:
            Rw = 0.5 * (opts.wrist_diameter if opts.wrist_diameter is not None
                        else 1.4 * flange.outer_diameter)
            radii_z += [(Rw, -thickness), (Rw, -thickness - opts.wrist_length)]
    th = np.linspace(0, 2 * math.pi, 181)
    P = np.vstack([np.column_stack([r * np.cos(th), r * np.sin(th), np.full(th.shape, z)])
                   for r, z in radii_z])
    T = np.asarray(flange2cam, dtype=np.float64)
    Pc = P @ T[:3, :3].T + T[:3, 3]
    Pc = Pc[Pc[:, 2] > 1.0]
    px, _ = cv2.projectPoints(Pc, np.zeros(3), np.zeros(3), np.asarray(camera.K, float),
                              np.asarray(camera.dist, float))
    px = px.reshape(-1, 2)
    x0 = int(max(0, math.floor(px[:, 0].min()) - pad))
    x1 = int(min(camera.width, math.ceil(px[:, 0].max()) + pad + 1))
    y0 = int(max(0, math.floor(px[:, 1].min()) - pad))
    y1 = int(min(camera.height, math.ceil(px[:, 1].max()) + pad + 1))
    return x0, x1, y0, y1


def raycast_linear(camera: CameraModel, flange: FlangeModel, flange2cam,
                   options: RaycastOptions | None = None) -> np.ndarray:
    """Linear radiance image (H, W) float64 of the flange, before PSF and sensor."""
    opts = options or RaycastOptions()
    T = np.asarray(flange2cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError("raycast_linear: flange2cam must be a finite 4×4 matrix.")
    thickness = float(flange.thickness if opts.thickness is None else opts.thickness)
    cam2flange_R = T[:3, :3].T
    o = -cam2flange_R @ T[:3, 3]                     # camera centre in the flange frame
    if o[2] <= 0:
        raise InputError("raycast_linear: the camera is behind the flange face.")
    light_f = cam2flange_R @ (np.asarray(opts.light_cam, dtype=np.float64) - T[:3, 3])
    ref = (float(np.linalg.norm(light_f)) if opts.reference_mm is None
           else float(opts.reference_mm))
    ref2 = ref * ref
    W, H = camera.width, camera.height
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    background = opts.background_level * (1.0 + opts.background_gradient
                                          * ((jj + ii) / (W + H) - 0.5))
    image = background.copy()
    x0, x1, y0, y1 = _bbox(camera, flange, T, thickness, opts)
    if x1 <= x0 or y1 <= y0:
        return image
    ss = opts.supersample
    offsets = (np.arange(ss) + 0.5) / ss - 0.5
    ox, oy = np.meshgrid(offsets, offsets)
    sub = np.column_stack([ox.ravel(), oy.ravel()])           # (ss², 2)
    rows_per_chunk = max(1, 40000 // max(1, (x1 - x0) * ss * ss))
    for r0 in range(y0, y1, rows_per_chunk):
        r1 = min(y1, r0 + rows_per_chunk)
        yy, xx = np.meshgrid(np.arange(r0, r1, dtype=np.float64),
                             np.arange(x0, x1, dtype=np.float64), indexing="ij")
        centres = np.column_stack([xx.ravel(), yy.ravel()])      # (P, 2)
        px = (centres[:, None, :] + sub[None, :, :]).reshape(-1, 2)
        d = _rays_cam(camera, px) @ cam2flange_R.T
        vals = _trace(o, d, flange, thickness, opts, light_f, o, ref2)
        bg = background[r0:r1, x0:x1].reshape(-1)
        vals = vals.reshape(len(centres), ss * ss)
        vals = np.where(np.isnan(vals), bg[:, None], vals)
        image[r0:r1, x0:x1] = vals.mean(axis=1).reshape(r1 - r0, x1 - x0)
    return image


def raycast_flange(camera: CameraModel, flange: FlangeModel, flange2cam,
                   options: RaycastOptions | None = None,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """A photograph of the flange, ray-traced (see the module's docstring).

    Returns an 8-bit (or ``sensor.bit_depth``) grey image of the camera's size.
    """
    opts = options or RaycastOptions()
    rng = rng if rng is not None else np.random.default_rng(0)
    linear = raycast_linear(camera, flange, flange2cam, opts)
    return encode(apply_psf(linear, opts.sensor), opts.sensor, rng)
