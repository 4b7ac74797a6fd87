"""Ground-truth renderer: a photograph of a robot's mounting flange, with exact geometry.

Every vision test trusts these images, so the geometry is exact and the photometry is hard:

* each visible region (face with its holes, hole walls, visible hole bottoms, the flange's
  cylindrical side wall, the wrist body, background clutter) is a dense polygon in *distorted*
  pixel coordinates, sampled from the 3-D circles through :meth:`CameraModel.project` so finely
  that its chord error is below 1e-4 px, and rasterised by **exact area coverage** (signed-area
  cell accumulation, as font rasterisers do), not by point sampling;
* the regions of the flange are built as disjoint, nested differences (face = rim disc minus hole
  discs, hole wall = opening minus the visible bottom, side wall = silhouette minus rim disc),
  so adjacent regions share their edges without the "conflation" error of alpha compositing;
* then, in linear radiance: Gaussian PSF, illumination ramp, vignetting; then sensor photon
  (Poisson) and read noise, gamma encoding and quantisation. Gamma after the blur moves a bright
  face's 50 % edge outwards, exactly as in real cameras.

Convention
----------
``flange2cam`` maps flange-frame points (mm; face at z = 0, z out of the face towards the camera,
x towards the pin) into the OpenCV camera frame. Pixel coordinates have the centre of the
top-left pixel at (0, 0), so pixel ``(row i, column j)`` covers ``[j-½, j+½] × [i-½, i+½]``.
Radiance levels are linear, 1.0 = sensor full scale.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.spatial import ConvexHull

from ..camera import CameraModel
from ..errors import InputError
from ..flange import FlangeModel
from ..geometry.transforms import check_transform, invert_transform, transform_points

log = logging.getLogger(__name__)

#: Largest chord error (px) of the polygons standing for curved contours.
CHORD_TOL_PX = 1e-4
#: Longest straight polygon edge (px) kept before distortion bends it (silhouette generators).
MAX_LINE_SEGMENT_PX = 2.0


# ============================================================================================
# options
@dataclass(frozen=True)
class RenderOptions:
    """Scene and sensor settings of :func:`render_flange` (linear radiance, 1.0 = full scale).

    Parameters
    ----------
    face_level : float
        Radiance of the machined face.
    hole_level : float
        Radiance of the (dark) bottom of the holes.
    hole_wall_level : float
        Radiance of the holes' inner walls, visible when the flange is tilted.
    hole_depth : float
        Depth of the holes, mm (their bottom is the plane z = -hole_depth).
    wall_level : float
        Radiance of the flange's cylindrical side wall (z from 0 to -thickness).
    wall_shading : float
        0: the side wall is uniform; 1: fully Lambertian in the angle between its normal and
        ``light_dir`` (the wrist body's mantle is shaded the same way).
    light_dir : tuple of 3 floats
        Direction towards the light, camera frame (normalised internally).
    thickness : float or None
        Side-wall height, mm; None uses ``flange.thickness``.
    wrist : bool
        Draw a darker cylindrical wrist body behind the flange (front at z = -thickness,
        extending ``wrist_length`` mm along -z).
    wrist_level : float
    wrist_diameter : float or None
        mm; None: 1.4 × the flange's outer diameter (Ø70 for the Ø50 paper flange).
    wrist_length : float
        mm.
    background_level : float
    clutter : int
        Number of background objects (discs, ellipses, rectangles, triangles; about a third as
        bright as the face), some placed close to the flange but never overlapping it.
    clutter_gap_px : float
        Smallest gap between clutter and the flange/wrist silhouette, px.
    blur_sigma_px : float
        Gaussian PSF, px, applied to linear radiance.
    defocus_radius_px : float
        Radius (px) of a uniform disc (defocus) convolved with the Gaussian PSF; 0: none.  With
        it the PSF is no longer Gaussian (flat-topped, short-tailed), unlike the edge model of the
        pose pipeline.
    halo_fraction : float
        Share of the light spread by a wide Gaussian halo (lens scatter / veiling glare) of
        ``halo_sigma_px``; 0: none.  Long-tailed, also unlike the pipeline's edge model.
    halo_sigma_px : float
    response : str
        Camera response: ``"gamma"`` (``signal ** gamma``) or ``"srgb"`` (the IEC 61966-2-1
        curve: linear below 0.0031308, ``1.055 s^(1/2.4) − 0.055`` above; ``gamma`` is then
        ignored), which the pipeline's edge-offset model (a pure power law) only approximates.
    illumination_gradient : float
        Multiplicative linear ramp ``1 ± g`` across the image (corner to corner), random
        direction.
    vignetting : float
        Multiplicative ``1 - v·(r / r_corner)²`` fall-off.
    highlight : float
        Peak linear radiance of a Gaussian specular blob added to the face (0: none).
    face_texture : float
        Relative amplitude of concentric turning marks on the face (0: none).
    gamma : float
        Encoding exponent applied to the noisy linear signal (1/2.2 for sRGB-like cameras).
    shot_noise : float
        Photons (electrons) at full scale, Poisson; 0 disables.
    read_noise : float
        Read noise 1σ in DN of the linear signal at ``bit_depth`` (before gamma); 0 disables.
    bit_depth : int
        8 (uint8 output) or 10, 12, 16 (uint16 output).
    color : bool
        3-channel BGR output with slightly different channel gains.
    """

    face_level: float = 0.8
    hole_level: float = 0.04
    hole_wall_level: float = 0.3
    hole_depth: float = 10.0
    wall_level: float = 0.45
    wall_shading: float = 0.0
    light_dir: tuple = (-0.45, -0.65, -0.6)
    thickness: float | None = None
    wrist: bool = False
    wrist_level: float = 0.12
    wrist_diameter: float | None = None
    wrist_length: float = 100.0
    background_level: float = 0.15
    clutter: int = 0
    clutter_gap_px: float = 6.0
    blur_sigma_px: float = 0.0
    defocus_radius_px: float = 0.0
    halo_fraction: float = 0.0
    halo_sigma_px: float = 4.0
    response: str = "gamma"
    illumination_gradient: float = 0.0
    vignetting: float = 0.0
    highlight: float = 0.0
    face_texture: float = 0.0
    gamma: float = 1.0
    shot_noise: float = 0.0
    read_noise: float = 0.0
    bit_depth: int = 8
    color: bool = False

    def __post_init__(self) -> None:
        for name in ("face_level", "hole_level", "hole_wall_level", "wall_level", "wrist_level",
                     "background_level", "wall_shading"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise InputError(f"RenderOptions.{name} is {v!r}, expected a number in [0, 1].")
        for name in ("hole_depth", "wrist_length", "blur_sigma_px", "defocus_radius_px",
                     "halo_sigma_px", "illumination_gradient",
                     "vignetting", "highlight", "face_texture", "shot_noise", "read_noise",
                     "clutter_gap_px"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise InputError(f"RenderOptions.{name} is {v!r}, expected a finite number ≥ 0.")
        if not (isinstance(self.halo_fraction, (int, float)) and 0.0 <= self.halo_fraction < 1.0):
            raise InputError(f"RenderOptions.halo_fraction is {self.halo_fraction!r}, expected a "
                             f"number in [0, 1).")
        if self.halo_fraction > 0 and not self.halo_sigma_px > 0:
            raise InputError(f"RenderOptions.halo_sigma_px is {self.halo_sigma_px!r}, expected "
                             f"a width > 0 px for a halo (halo_fraction > 0).")
        if self.response not in ("gamma", "srgb"):
            raise InputError(f"RenderOptions.response is {self.response!r}, expected 'gamma' or "
                             f"'srgb'.")
        if self.illumination_gradient >= 1 or self.vignetting >= 1:
            raise InputError("RenderOptions.illumination_gradient and vignetting must be < 1.")
        if not (isinstance(self.gamma, (int, float)) and self.gamma > 0):
            raise InputError(f"RenderOptions.gamma is {self.gamma!r}, expected a number > 0.")
        if self.bit_depth not in (8, 10, 12, 16):
            raise InputError(f"RenderOptions.bit_depth is {self.bit_depth!r}, expected 8, 10, "
                             f"12 or 16.")
        if self.thickness is not None and not self.thickness >= 0:
            raise InputError(f"RenderOptions.thickness is {self.thickness!r}, expected None or "
                             f"a length ≥ 0 mm.")
        if int(self.clutter) < 0:
            raise InputError(f"RenderOptions.clutter is {self.clutter!r}, expected a count ≥ 0.")
        light = np.asarray(self.light_dir, dtype=np.float64)
        if light.shape != (3,) or not np.all(np.isfinite(light)) or np.linalg.norm(light) == 0:
            raise InputError("RenderOptions.light_dir must be a non-zero 3-vector.")

    # ---- presets ---------------------------------------------------------------------------
    @classmethod
    def clean(cls) -> "RenderOptions":
        """Ideal images: uniform light, slight blur, gamma 1, no noise, no clutter.

        The 50 % level of every edge lies on the true contour (symmetric PSF, linear encoding).
        """
        return cls(blur_sigma_px=0.7)

    @classmethod
    def realistic(cls) -> "RenderOptions":
        """Thin plate (no side wall) in a hard but ordinary shot: clutter (some as bright as the
        face), 1.1 px PSF, uneven light, vignetting, a highlight, turning marks, gamma 1/2.2,
        Poisson noise (4000 e⁻ full scale) and 2 DN read noise."""
        return cls(face_level=0.72, hole_level=0.05, hole_wall_level=0.28, thickness=0.0,
                   background_level=0.22, clutter=7, blur_sigma_px=1.1,
                   illumination_gradient=0.25, vignetting=0.25, highlight=0.18,
                   face_texture=0.03, gamma=1 / 2.2, shot_noise=4000.0, read_noise=2.0)

    @classmethod
    def thick(cls) -> "RenderOptions":
        """8 mm side wall (Lambert-shaded) in front of a darker Ø70 wrist body, with the hard
        settings of :meth:`realistic` and a slightly wider PSF."""
        return replace(cls.realistic(), thickness=8.0, wall_level=0.42, wall_shading=0.7,
                       wrist=True, wrist_level=0.1, blur_sigma_px=1.3)

    @classmethod
    def randomized(cls, rng: np.random.Generator, thick: bool | None = None) -> "RenderOptions":
        """Hard settings drawn at random, for robustness tests and benchmarks.

        Face 0.45–0.9, background 0.05–0.35 (≤ face − 0.25), side wall 0.15–0.8 of the face (so
        the rim contrast on the wall side can be low), PSF 0.7–1.8 px, gradient ≤ 0.35, vignetting
        ≤ 0.35, gamma 1/2.4–1/1.8, 1500–8000 e⁻, read noise 1–3 DN, 3–10 clutter objects.

        Parameters
        ----------
        rng : numpy.random.Generator
        thick : bool, optional
            True: 5–10 mm side wall and a wrist body; False: thin plate; None: either.
        """
        thick = bool(rng.random() < 0.5) if thick is None else bool(thick)
        face = rng.uniform(0.45, 0.9)
        return cls(face_level=face, hole_level=rng.uniform(0.0, 0.08),
                   hole_wall_level=rng.uniform(0.1, 0.45) * face,
                   hole_depth=rng.uniform(6.0, 15.0),
                   wall_level=rng.uniform(0.15, 0.8) * face, wall_shading=rng.uniform(0.3, 0.9),
                   light_dir=tuple(rng.normal(size=3) + np.array([0.0, 0.0, -1.5])),
                   thickness=rng.uniform(5.0, 10.0) if thick else 0.0, wrist=thick,
                   wrist_level=rng.uniform(0.03, 0.2), wrist_diameter=None,
                   background_level=rng.uniform(0.05, min(0.35, face - 0.25)),
                   clutter=int(rng.integers(3, 11)),
                   blur_sigma_px=rng.uniform(0.7, 1.8),
                   illumination_gradient=rng.uniform(0.0, 0.35),
                   vignetting=rng.uniform(0.0, 0.35), highlight=rng.uniform(0.0, 0.3),
                   face_texture=rng.uniform(0.0, 0.05), gamma=1.0 / rng.uniform(1.8, 2.4),
                   shot_noise=rng.uniform(1500.0, 8000.0), read_noise=rng.uniform(1.0, 3.0))


# ============================================================================================
# exact-area polygon rasteriser
def polygon_coverage(polygons, shape, signs=None, window=None) -> np.ndarray:
    """Exact area of each pixel covered by polygons (signed sum), by cell accumulation.

    Parameters
    ----------
    polygons : sequence of ndarray, shape (N_k, 2)
        Closed polygons (last vertex joins the first) in pixel coordinates ``(x, y)``; any
        orientation, any position (parts outside the image or window are clipped exactly).
    shape : (int, int)
        Image ``(height, width)``.
    signs : sequence of float, optional
        Weight of each polygon's (orientation-normalised) coverage; default all +1. A disc
        minus its holes is ``signs=(1, -1, -1, ...)``.
    window : (r0, c0, r1, c1), optional
        Rows ``r0:r1`` and columns ``c0:c1`` to compute (default the whole image).

    Returns
    -------
    coverage : ndarray, shape (r1 - r0, c1 - c0)
        ``Σ signs_k · area(polygon_k ∩ pixel)`` in pixel units (1 = fully covered). Not clipped;
        values below 1e-9 in magnitude (rounding residue) are exactly 0.

    Convention
    ----------
    The centre of the top-left pixel is (0, 0): pixel (i, j) is the unit square centred at
    ``x = j, y = i``.

    Notes
    -----
    Every edge is split at the integer grid lines it crosses; each piece lies in one cell and
    adds ``dy·(1 - x̄)`` to that cell and ``dy·x̄`` to the next accumulator column (``x̄`` its mean
    position in the cell); a cumulative sum along each row then yields the exact covered area
    (the coverage is piecewise linear inside a cell for each straight piece). Pieces left of the
    window are clamped onto its left edge, which leaves the winding number to their right
    unchanged, so clipping is exact.
    """
    H, W = int(shape[0]), int(shape[1])
    r0, c0, r1, c1 = (0, 0, H, W) if window is None else (int(v) for v in window)
    h, w = r1 - r0, c1 - c0
    out = np.zeros((max(h, 0), max(w, 0)))
    if h <= 0 or w <= 0:
        return out
    polys = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polygons]
    if signs is None:
        signs = [1.0] * len(polys)
    xs0, ys0, xs1, ys1, wts = [], [], [], [], []
    for poly, sgn in zip(polys, signs):
        if len(poly) < 3 or sgn == 0:
            continue
        # cell coordinates of the window: cell (0, 0) = [0, 1]², pixel (r0, c0)
        u = poly[:, 0] + 0.5 - c0
        v = poly[:, 1] + 0.5 - r0
        un, vn = np.roll(u, -1), np.roll(v, -1)
        twice_area = float(np.sum(u * vn - un * v))
        if twice_area == 0.0 or not np.isfinite(twice_area):
            continue
        xs0.append(u), ys0.append(v), xs1.append(un), ys1.append(vn)
        # the accumulation yields −(signed area) for a positive shoelace orientation
        wts.append(np.full(len(u), -math.copysign(1.0, twice_area) * float(sgn)))
    if not xs0:
        return out
    u0, v0, u1, v1, wt = (np.concatenate(a) for a in (xs0, ys0, xs1, ys1, wts))
    keep = ~((v0 <= 0) & (v1 <= 0) | (v0 >= h) & (v1 >= h) | (u0 >= w) & (u1 >= w) | (v0 == v1))
    u0, v0, u1, v1, wt = u0[keep], v0[keep], u1[keep], v1[keep], wt[keep]
    n_edges = len(u0)
    if n_edges == 0:
        return out
    du, dv = u1 - u0, v1 - v0

    def crossings(a0, a1, d, limit):
        # parameters t in (0, 1) where the edge crosses integer lines k, 0 <= k <= limit
        lo = np.maximum(np.floor(np.minimum(a0, a1)) + 1, 0)
        hi = np.minimum(np.ceil(np.maximum(a0, a1)) - 1, limit)
        count = np.maximum(hi - lo + 1, 0).astype(np.int64)
        total = int(count.sum())
        edge = np.repeat(np.arange(n_edges), count)
        start = np.repeat(np.cumsum(count) - count, count)
        k = lo[edge] + (np.arange(total) - start)
        return edge, (k - a0[edge]) / d[edge]

    ex, tx = crossings(u0, u1, du, w)
    ey, ty = crossings(v0, v1, dv, h)
    ar = np.arange(n_edges)
    edge = np.concatenate([ar, ar, ex, ey])
    t = np.concatenate([np.zeros(n_edges), np.ones(n_edges), tx, ty])
    order = np.lexsort((t, edge))
    edge, t = edge[order], t[order]
    same = edge[:-1] == edge[1:]
    e, ta, tb = edge[:-1][same], t[:-1][same], t[1:][same]
    ua, ub = u0[e] + ta * du[e], u0[e] + tb * du[e]
    va, vb = v0[e] + ta * dv[e], v0[e] + tb * dv[e]
    dy = vb - va
    row = np.floor(0.5 * (va + vb))
    inside = (row >= 0) & (row < h) & (dy != 0)
    ua, ub, dy, wgt = ua[inside], ub[inside], dy[inside], wt[e][inside]
    row = row[inside].astype(np.int64)
    um = 0.5 * (np.clip(ua, 0, w) + np.clip(ub, 0, w))
    col = np.minimum(np.floor(um), w).astype(np.int64)
    frac = um - col
    idx = row * (w + 2) + col
    dyw = dy * wgt
    acc = np.bincount(idx, weights=dyw * (1.0 - frac), minlength=h * (w + 2))
    acc += np.bincount(idx + 1, weights=dyw * frac, minlength=h * (w + 2))
    coverage = np.cumsum(acc.reshape(h, w + 2), axis=1)[:, :w]
    # rounding leaves ~1e-15 residues right of each polygon; areas < 1e-9 px² are zero
    coverage[np.abs(coverage) < 1e-9] = 0.0
    return coverage


# ============================================================================================
# geometry: dense contours of 3-D circles in distorted pixels
def _distortion_valid_radius(camera: CameraModel) -> float:
    """Normalised radius up to which the radial distortion is monotonic (inf without it)."""
    if not camera.has_distortion:
        return math.inf
    r = np.linspace(0.0, 3.0, 3001)
    px = camera.distort(np.column_stack([r, np.zeros_like(r)]))
    radial = px[:, 0] - camera.K[0, 2]
    bad = np.nonzero(np.diff(radial) <= 0)[0]
    return float(r[bad[0]]) if bad.size else 3.0


class _Scene:
    """Camera, pose and derived quantities shared by the contour builders."""

    def __init__(self, camera: CameraModel, flange2cam) -> None:
        self.camera = camera
        self.flange2cam = check_transform(flange2cam, "flange2cam")
        self.R = self.flange2cam[:3, :3]
        self.t = self.flange2cam[:3, 3]
        self.camera_in_flange = invert_transform(self.flange2cam)[:3, 3]
        self.r_valid = _distortion_valid_radius(camera)

    def normalised(self, P_flange: np.ndarray) -> np.ndarray:
        P = transform_points(self.flange2cam, P_flange)
        return P[:, :2] / P[:, 2:3]

    def circle_points(self, center_xy, radius, z, angles) -> np.ndarray:
        c = np.asarray(center_xy, dtype=np.float64)
        return np.column_stack([c[0] + radius * np.cos(angles), c[1] + radius * np.sin(angles),
                                np.full(len(angles), float(z))])

    def check_in_front(self, P_flange: np.ndarray, what: str) -> bool:
        """False if any point is behind the camera or beyond the distortion model's range."""
        P = transform_points(self.flange2cam, P_flange)
        if np.any(P[:, 2] <= 1e-6):
            return False
        r = np.hypot(P[:, 0] / P[:, 2], P[:, 1] / P[:, 2])
        return bool(np.all(r < self.r_valid))

    def arc_angles(self, center_xy, radius, z, theta0=0.0, theta1=2 * math.pi,
                   closed=True) -> np.ndarray:
        """Angles sampling an arc so that the distorted polygon's chord error < CHORD_TOL_PX."""
        span = theta1 - theta0
        n = max(16, int(math.ceil(96 * abs(span) / (2 * math.pi))))
        for _ in range(6):
            ang = theta0 + span * np.arange(n + 1) / n
            mid = ang[:-1] + 0.5 * span / n
            pts = self.camera.distort(self.normalised(
                self.circle_points(center_xy, radius, z, ang)))
            m = self.camera.distort(self.normalised(self.circle_points(center_xy, radius, z, mid)))
            chord = pts[1:] - pts[:-1]
            length = np.maximum(np.hypot(chord[:, 0], chord[:, 1]), 1e-300)
            rel = m - pts[:-1]
            sagitta = float(np.max(np.abs(chord[:, 0] * rel[:, 1] - chord[:, 1] * rel[:, 0])
                                   / length))
            if sagitta <= CHORD_TOL_PX:
                break
            n = int(math.ceil(n * math.sqrt(sagitta / CHORD_TOL_PX) * 1.15)) + 1
        return ang[:-1] if closed else ang

    def circle_px(self, center_xy, radius, z=0.0):
        """(angles (M,), pixels (M, 2)) of a full circle in the plane z of the flange frame."""
        ang = self.arc_angles(center_xy, radius, z)
        P = self.circle_points(center_xy, radius, z, ang)
        return ang, self.camera.project(transform_points(self.flange2cam, P))

    def arc_px(self, center_xy, radius, z, theta0, theta1) -> np.ndarray:
        ang = self.arc_angles(center_xy, radius, z, theta0, theta1, closed=False)
        P = self.circle_points(center_xy, radius, z, ang)
        return self.camera.project(transform_points(self.flange2cam, P))

    def cylinder_silhouette_px(self, radius, z_front, z_back) -> np.ndarray:
        """Outline (M, 2) px of the solid cylinder x²+y² ≤ r², z_back ≤ z ≤ z_front.

        Under perspective it is the convex hull of the two rim ellipses (computed in normalised
        coordinates, where rims are conics and the generators straight lines), including the
        exact tangent generators, then densified and distorted.
        """
        angle_sets = []
        for z in (z_front, z_back):
            angle_sets.append(self.arc_angles((0.0, 0.0), radius, z))
        lateral = self.camera_in_flange[:2]
        dist = float(np.hypot(*lateral))
        extra = []
        if dist > radius:
            # silhouette generators: radial direction u with u·(camera_xy) = r
            base = math.atan2(lateral[1], lateral[0])
            half = math.acos(radius / dist)
            extra = [base - half, base + half]
        pts = np.vstack([self.normalised(self.circle_points((0.0, 0.0), radius, z,
                                                             np.concatenate([a, extra])))
                         for z, a in zip((z_front, z_back), angle_sets)])
        hull = pts[ConvexHull(pts).vertices]
        px = self.camera.distort(hull)
        seg = np.roll(px, -1, axis=0) - px
        n_sub = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / MAX_LINE_SEGMENT_PX)
                           ).astype(np.int64)
        if np.all(n_sub == 1):
            return px
        nxt = np.roll(hull, -1, axis=0)
        idx = np.repeat(np.arange(len(hull)), n_sub)
        first = np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
        frac = (np.arange(int(n_sub.sum())) - first) / n_sub[idx]
        dense = hull[idx] + frac[:, None] * (nxt[idx] - hull[idx])
        return self.camera.distort(dense)

    def hole_bottom_px(self, center_xy, radius, depth) -> np.ndarray | None:
        """Outline (M, 2) px of the visible part of a hole's bottom, or None if hidden.

        Seen from the camera, the bottom disc (z = -depth) maps along the viewing rays onto the
        face plane z = 0 by a homothety about the camera's foot point: a disc of radius ``s·r``
        centred at ``(1-s)·C_xy + s·c`` with ``s = C_z / (C_z + depth)``. The visible bottom is
        the image of that disc's intersection with the opening (a lens of two circular arcs in
        the face plane), sampled exactly on both circles.
        """
        cam = self.camera_in_flange
        c = np.asarray(center_xy, dtype=np.float64)
        s = cam[2] / (cam[2] + depth)
        c2 = (1 - s) * cam[:2] + s * c
        r2 = s * radius
        D = float(np.hypot(*(c2 - c)))
        if D >= radius + r2:
            return None
        if D <= radius - r2:
            _, px = self.circle_px(c2, r2, 0.0)
            return px
        alpha = math.atan2(c2[1] - c[1], c2[0] - c[0])
        beta = math.acos(np.clip((D * D + radius * radius - r2 * r2) / (2 * D * radius), -1, 1))
        p1 = c + radius * np.array([math.cos(alpha - beta), math.sin(alpha - beta)])
        p2 = c + radius * np.array([math.cos(alpha + beta), math.sin(alpha + beta)])
        arc_opening = self.arc_px(c, radius, 0.0, alpha - beta, alpha + beta)
        a2 = math.atan2(p2[1] - c2[1], p2[0] - c2[0])
        a1 = math.atan2(p1[1] - c2[1], p1[0] - c2[0])
        if a1 <= a2:
            a1 += 2 * math.pi
        arc_shadow = self.arc_px(c2, r2, 0.0, a2, a1)
        return np.vstack([arc_opening[:-1], arc_shadow[:-1]])


def _check_pose(scene: _Scene, flange: FlangeModel, thickness: float) -> None:
    R = flange.outer_radius
    ang = np.linspace(0, 2 * math.pi, 720, endpoint=False)
    rims = np.vstack([scene.circle_points((0, 0), R, z, ang) for z in {0.0, -thickness}])
    if not scene.check_in_front(rims, "flange"):
        raise InputError("flange2cam puts part of the flange behind the camera or outside the "
                         "range where the camera's distortion model is monotonic (normalised "
                         f"radius {scene.r_valid:.2f}); expected the whole flange in front of it.")
    if scene.camera_in_flange[2] <= 0:
        raise InputError("flange2cam shows the back of the flange (the camera is at z ≤ 0 of "
                         "the flange frame); expected the face (+z) towards the camera.")


def _approx_normalised(camera: CameraModel, px: np.ndarray) -> np.ndarray:
    """Undistorted normalised coordinates by a few fixed-point steps (for shading only)."""
    xn = camera.pinhole_normalize(px)
    target = px
    for _ in range(4):
        err = camera.distort(xn) - target
        xn = xn - np.column_stack([err[:, 0] / camera.K[0, 0], err[:, 1] / camera.K[1, 1]])
    return xn


def _window_pixels(window) -> np.ndarray:
    r0, c0, r1, c1 = window
    jj, ii = np.meshgrid(np.arange(c0, c1, dtype=np.float64), np.arange(r0, r1, dtype=np.float64))
    return np.column_stack([jj.ravel(), ii.ravel()])


def _cylinder_shade(scene: _Scene, radius: float, window, light: np.ndarray,
                    shading: float) -> np.ndarray:
    """Lambert factor (h, w) of the cylinder mantle x²+y² = r² seen through each pixel."""
    r0, c0, r1, c1 = window
    h, w = max(r1 - r0, 0), max(c1 - c0, 0)
    if shading == 0 or h == 0 or w == 0:
        return np.ones((h, w))
    # shading is smooth: evaluate at the centres of 4×4 blocks, interpolate bilinearly
    step = 4
    nh, nw = -(-h // step), -(-w // step)
    jj, ii = np.meshgrid(c0 + step * np.arange(nw) + 0.5 * (step - 1),
                         r0 + step * np.arange(nh) + 0.5 * (step - 1))
    xn = _approx_normalised(scene.camera, np.column_stack([jj.ravel(), ii.ravel()]))
    D = np.column_stack([xn, np.ones(len(xn))]) @ scene.R  # rays in the flange frame (R^T d)
    C = scene.camera_in_flange
    a = np.maximum(D[:, 0] ** 2 + D[:, 1] ** 2, 1e-300)
    b = 2 * (C[0] * D[:, 0] + C[1] * D[:, 1])
    c = C[0] ** 2 + C[1] ** 2 - radius ** 2
    s = (-b - np.sqrt(np.maximum(b * b - 4 * a * c, 0.0))) / (2 * a)
    X = C[:2] + s[:, None] * D[:, :2]
    u = X / np.maximum(np.hypot(X[:, 0], X[:, 1]), 1e-300)[:, None]
    normal_cam = np.column_stack([u, np.zeros(len(u))]) @ scene.R.T
    lambert = np.clip(normal_cam @ light, 0.0, 1.0).reshape(nh, nw)
    fine = cv2.resize(lambert, (nw * step, nh * step), interpolation=cv2.INTER_LINEAR)[:h, :w]
    return (1 - shading) + shading * fine


def _bbox_window(points_list, shape, pad: int = 2):
    H, W = shape
    pts = np.vstack(points_list)
    x0 = int(np.clip(math.floor(pts[:, 0].min() + 0.5) - pad, 0, W))
    x1 = int(np.clip(math.ceil(pts[:, 0].max() + 0.5) + pad, 0, W))
    y0 = int(np.clip(math.floor(pts[:, 1].min() + 0.5) - pad, 0, H))
    y1 = int(np.clip(math.ceil(pts[:, 1].max() + 0.5) + pad, 0, H))
    return y0, x0, y1, x1


# ============================================================================================
# the flange as disjoint regions
@dataclass
class _FlangeLayers:
    window: tuple
    outer_px: np.ndarray
    silhouette_px: np.ndarray
    openings_px: dict
    bottoms_px: dict
    coverage: np.ndarray        # total flange coverage in the window (silhouette)
    face: np.ndarray            # face disc minus holes
    wall: np.ndarray            # side wall: silhouette minus face disc
    hole_wall: np.ndarray       # Σ openings minus visible bottoms
    hole_bottom: np.ndarray     # Σ visible bottoms


def _flange_layers(scene: _Scene, flange: FlangeModel, thickness: float, hole_depth: float,
                   shape) -> _FlangeLayers:
    _, outer = scene.circle_px((0.0, 0.0), flange.outer_radius)
    silhouette = (scene.cylinder_silhouette_px(flange.outer_radius, 0.0, -thickness)
                  if thickness > 0 else outer)
    window = _bbox_window([silhouette], shape)
    openings, bottoms = {}, {}
    for h in flange.holes:
        openings[h.name] = scene.circle_px(h.center, h.radius)[1]
        bottom = scene.hole_bottom_px(h.center, h.radius, hole_depth) if hole_depth > 0 else None
        if hole_depth == 0:
            bottom = openings[h.name]
        bottoms[h.name] = bottom
    cov = lambda polys, signs=None: polygon_coverage(polys, shape, signs, window)  # noqa: E731
    outer_cov = cov([outer])
    total = cov([silhouette]) if thickness > 0 else outer_cov
    open_cov = cov(list(openings.values()))
    vis = [b for b in bottoms.values() if b is not None]
    bottom_cov = cov(vis) if vis else np.zeros_like(outer_cov)
    return _FlangeLayers(window, outer, silhouette, openings, bottoms,
                         coverage=np.clip(total, 0, 1),
                         face=np.clip(outer_cov - open_cov, 0, 1),
                         wall=np.clip(total - outer_cov, 0, 1),
                         hole_wall=np.clip(open_cov - bottom_cov, 0, 1),
                         hole_bottom=np.clip(bottom_cov, 0, 1))


def _thickness(options: RenderOptions, flange: FlangeModel) -> float:
    return float(flange.thickness if options.thickness is None else options.thickness)


# ============================================================================================
# scene composition
def _composite(image: np.ndarray, window, coverage: np.ndarray, radiance) -> None:
    """Painter's "over" of an opaque layer with area coverage (``radiance`` premultiplied)."""
    r0, c0, r1, c1 = window
    sub = image[r0:r1, c0:c1]
    sub *= 1.0 - coverage
    sub += radiance


def _clutter_polygon(rng: np.random.Generator, center: np.ndarray, size: float) -> np.ndarray:
    kind = rng.integers(4)
    rot = rng.uniform(0, math.pi)
    cr, sr = math.cos(rot), math.sin(rot)
    if kind in (0, 1):  # disc or ellipse
        a = size
        b = size if kind == 0 else size * rng.uniform(0.3, 0.9)
        n = int(math.ceil(2 * math.pi / math.sqrt(8 * CHORD_TOL_PX * b * b / a ** 3))) + 8
        ang = np.linspace(0, 2 * math.pi, n, endpoint=False)
        local = np.column_stack([a * np.cos(ang), b * np.sin(ang)])
    elif kind == 2:  # rectangle
        a, b = size, size * rng.uniform(0.2, 1.0)
        local = np.array([[-a, -b], [a, -b], [a, b], [-a, b]])
    else:  # triangle
        ang = rng.uniform(0, 2 * math.pi) + np.array([0, 2.1, 4.2]) + rng.uniform(-0.4, 0.4, 3)
        local = size * np.column_stack([np.cos(ang), np.sin(ang)])
    return center + local @ np.array([[cr, sr], [-sr, cr]])


def _draw_clutter(image, rng, options, keepout, flange_center_px, silhouette_px) -> None:
    H, W = image.shape
    placed = 0
    for _ in range(int(options.clutter) * 40):
        if placed >= options.clutter:
            break
        size = rng.uniform(10.0, 0.12 * max(H, W))
        if rng.random() < 0.5:
            # close to the flange: just outside a random point of its silhouette
            edge = silhouette_px[rng.integers(len(silhouette_px))]
            out = edge - flange_center_px
            out /= max(float(np.hypot(*out)), 1e-9)
            reach = (options.clutter_gap_px + 3 * options.blur_sigma_px
                     + size * rng.uniform(0.7, 1.4))
            center = edge + reach * out
        else:
            center = rng.uniform([0, 0], [W - 1, H - 1])
        poly = _clutter_polygon(rng, center, size)
        window = _bbox_window([poly], (H, W))
        if window[2] <= window[0] or window[3] <= window[1]:
            continue
        cov = np.clip(polygon_coverage([poly], (H, W), window=window), 0, 1)
        r0, c0, r1, c1 = window
        if np.any((cov > 0) & keepout[r0:r1, c0:c1]):
            continue
        level = options.face_level if rng.random() < 0.35 else rng.uniform(0.02, 0.95)
        _composite(image, window, cov, level * cov)
        placed += 1
    if placed < options.clutter:
        log.debug("placed %d of %d clutter objects", placed, options.clutter)


def render_linear(camera: CameraModel, flange: FlangeModel, flange2cam, options: RenderOptions,
                  rng: np.random.Generator) -> np.ndarray:
    """The image in linear radiance, before sensor noise, gamma and quantisation.

    Parameters
    ----------
    camera, flange, flange2cam, options, rng
        As for :func:`render_flange`.

    Returns
    -------
    radiance : ndarray, shape (H, W) or (H, W, 3), float64
        After PSF, illumination ramp and vignetting (and channel gains if ``options.color``);
        not clipped. With ``blur_sigma_px = 0`` and no illumination effects, each pixel is the
        exact area-weighted mean radiance of the scene over the pixel square.

    Raises
    ------
    InputError
        If the flange is (partly) behind the camera, outside the distortion model's range, or
        shows its back to the camera.
    """
    if not isinstance(options, RenderOptions):
        raise InputError("render_flange: options must be a RenderOptions (e.g. "
                         "RenderOptions.realistic()).")
    H, W = camera.height, camera.width
    shape = (H, W)
    scene = _Scene(camera, flange2cam)
    thickness = _thickness(options, flange)
    _check_pose(scene, flange, thickness)
    light = np.asarray(options.light_dir, dtype=np.float64)
    light = light / np.linalg.norm(light)

    layers = _flange_layers(scene, flange, thickness, options.hole_depth, shape)
    fw = layers.window

    # wrist body behind the flange (shortened if it would leave the distortion model's range)
    wrist = None
    if options.wrist:
        w_radius = 0.5 * (options.wrist_diameter if options.wrist_diameter is not None
                          else 1.4 * flange.outer_diameter)
        if w_radius <= flange.outer_radius:
            raise InputError(f"RenderOptions.wrist_diameter is {2 * w_radius:g} mm, expected "
                             f"more than the flange's Ø{flange.outer_diameter:g} mm.")
        length = float(options.wrist_length)
        ang = np.linspace(0, 2 * math.pi, 360, endpoint=False)
        while length > 1.0:
            back = scene.circle_points((0, 0), w_radius, -thickness - length, ang)
            if scene.check_in_front(back, "wrist"):
                break
            length *= 0.5
        if length > 1.0:
            front_z = -thickness
            w_sil = scene.cylinder_silhouette_px(w_radius, front_z, front_z - length)
            w_front = scene.circle_px((0.0, 0.0), w_radius, front_z)[1]
            wrist = (w_radius, w_sil, w_front)

    image = np.full(shape, float(options.background_level))

    # keep-out mask for the clutter: flange and wrist silhouettes, dilated by the gap
    keepout = np.zeros(shape, dtype=bool)
    silhouettes = [layers.silhouette_px] + ([wrist[1]] if wrist else [])
    for sil in silhouettes:
        win = _bbox_window([sil], shape)
        r0, c0, r1, c1 = win
        keepout[r0:r1, c0:c1] |= polygon_coverage([sil], shape, window=win) > 0
    gap = int(math.ceil(options.clutter_gap_px + 3 * options.blur_sigma_px))
    if options.clutter > 0 and gap > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * gap + 1, 2 * gap + 1))
        keepout = cv2.dilate(keepout.astype(np.uint8), kernel).astype(bool)
    center_px = camera.project(scene.t[None, :])[0]
    radius_px = float(np.max(np.hypot(*(layers.outer_px - center_px).T)))
    if options.clutter > 0:
        _draw_clutter(image, rng, options, keepout, center_px, layers.silhouette_px)

    if wrist is not None:
        w_radius, w_sil, w_front = wrist
        ww = _bbox_window([w_sil], shape)
        total = np.clip(polygon_coverage([w_sil], shape, window=ww), 0, 1)
        front = np.clip(polygon_coverage([w_front], shape, window=ww), 0, 1)
        shade = _cylinder_shade(scene, w_radius, ww, light, options.wall_shading)
        mantle = np.clip(total - front, 0, 1)
        _composite(image, ww, total, options.wrist_level * (front + shade * mantle))

    # the flange: disjoint regions, one "over" against what lies behind its silhouette
    face_field = np.full(layers.face.shape, float(options.face_level))
    if (options.face_texture > 0 or options.highlight > 0) and face_field.size:
        px = _window_pixels(fw)
        xn = _approx_normalised(camera, px)
        D = np.column_stack([xn, np.ones(len(xn))]) @ scene.R
        C = scene.camera_in_flange
        s = -C[2] / np.where(np.abs(D[:, 2]) > 1e-12, D[:, 2], 1e-12)
        on_face = C[:2] + s[:, None] * D[:, :2]  # ray ∩ plane z = 0, flange frame (mm)
        if options.face_texture > 0:
            rho = np.hypot(on_face[:, 0], on_face[:, 1])
            pitch = rng.uniform(0.5, 1.0)
            ph = rng.uniform(0, 2 * math.pi, 2)
            ripple = (0.6 * np.sin(2 * math.pi * rho / pitch + ph[0])
                      + 0.4 * np.sin(2 * math.pi * rho / (7.3 * pitch) + ph[1]))
            face_field *= (1 + options.face_texture * ripple).reshape(face_field.shape)
        if options.highlight > 0:
            r_f = flange.outer_radius
            spot = rng.uniform(-0.5, 0.5, 2) * r_f
            sigma_mm = rng.uniform(0.15, 0.35) * r_f
            d2 = np.sum((on_face - spot) ** 2, axis=1)
            face_field += (options.highlight * np.exp(-0.5 * d2 / sigma_mm ** 2)
                           ).reshape(face_field.shape)
    wall_shade = (_cylinder_shade(scene, flange.outer_radius, fw, light, options.wall_shading)
                  if thickness > 0 else 1.0)
    radiance = (face_field * layers.face + options.wall_level * wall_shade * layers.wall
                + options.hole_wall_level * layers.hole_wall
                + options.hole_level * layers.hole_bottom)
    _composite(image, fw, layers.coverage, radiance)
    log.debug("flange radius %.1f px, window %s", radius_px, fw)

    # optics (linear): PSF, illumination, vignetting
    image = apply_psf(image, options)
    if options.illumination_gradient > 0 or options.vignetting > 0:
        jj, ii = np.meshgrid(np.arange(W) - (W - 1) / 2, np.arange(H) - (H - 1) / 2)
        half_diag = math.hypot((W - 1) / 2, (H - 1) / 2)
        gain = np.ones(shape)
        if options.illumination_gradient > 0:
            psi = rng.uniform(0, 2 * math.pi)
            ramp = (math.cos(psi) * jj + math.sin(psi) * ii) / half_diag
            gain *= 1 + options.illumination_gradient * ramp
        if options.vignetting > 0:
            gain *= 1 - options.vignetting * (jj * jj + ii * ii) / half_diag ** 2
        image *= gain
    if options.color:
        gains = np.array([0.92, 1.0, 1.06]) * (1 + rng.uniform(-0.02, 0.02, 3))
        image = image[:, :, None] * gains
    return image


def defocus_kernel(radius_px: float, supersample: int = 16) -> np.ndarray:
    """Normalised kernel of a uniform disc of ``radius_px``, each tap the disc's area over the
    pixel (by ``supersample``² point samples)."""
    half = int(math.ceil(radius_px)) + 1
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    grid = np.arange(-half, half + 1)
    fine = (grid[:, None] + sub[None, :]).ravel()
    inside = (fine[:, None] ** 2 + fine[None, :] ** 2) <= radius_px ** 2
    n = len(grid)
    kernel = inside.reshape(n, supersample, n, supersample).mean(axis=(1, 3))
    if kernel.sum() == 0:  # a disc smaller than the sample spacing: all of it in one pixel
        kernel[half, half] = 1.0
    return kernel / kernel.sum()


def apply_psf(image: np.ndarray, options: RenderOptions) -> np.ndarray:
    """The optics' point-spread function on linear radiance: the Gaussian of
    ``blur_sigma_px``, convolved with a defocus disc of ``defocus_radius_px``, plus a halo of
    ``halo_fraction`` of the light (all normalised: the flux is unchanged)."""
    out = image
    if options.blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), options.blur_sigma_px,
                               borderType=cv2.BORDER_REPLICATE)
    if options.defocus_radius_px > 0:
        out = cv2.filter2D(out, -1, defocus_kernel(options.defocus_radius_px),
                           borderType=cv2.BORDER_REPLICATE)
    if options.halo_fraction > 0:
        halo = cv2.GaussianBlur(out, (0, 0), options.halo_sigma_px,
                                borderType=cv2.BORDER_REPLICATE)
        out = (1.0 - options.halo_fraction) * out + options.halo_fraction * halo
    return out


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 (sRGB) transfer function of linear values in [0, 1]."""
    x = np.asarray(linear, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308),
                                                                   1 / 2.4) - 0.055)


def encode(radiance: np.ndarray, options: RenderOptions, rng: np.random.Generator) -> np.ndarray:
    """Sensor and encoding: Poisson photons, read noise, clipping, gamma, quantisation.

    Parameters
    ----------
    radiance : ndarray, shape (H, W) or (H, W, 3)
        Linear signal, 1.0 = full scale.
    options : RenderOptions
        ``shot_noise`` (photons at full scale), ``read_noise`` (1σ, DN at ``bit_depth``,
        linear), ``gamma``, ``bit_depth``.
    rng : numpy.random.Generator

    Returns
    -------
    image : ndarray, uint8 (bit_depth 8) or uint16
        ``round((clip(N/photons + read, 0, 1))**gamma · (2**bit_depth - 1))`` with
        ``N ~ Poisson(photons · clip(radiance, 0, 1))``: noise arises in the linear sensor
        signal and is then gamma encoded, as in a camera's pipeline (``response="srgb"``: the
        sRGB curve instead of the power law).
    """
    full = float(2 ** options.bit_depth - 1)
    signal = np.clip(np.asarray(radiance, dtype=np.float64), 0.0, 1.0)
    if options.shot_noise > 0:
        signal = rng.poisson(signal * options.shot_noise) / options.shot_noise
    if options.read_noise > 0:
        signal = signal + rng.normal(0.0, options.read_noise / full, signal.shape)
    signal = np.clip(signal, 0.0, 1.0)
    if options.response == "srgb":
        signal = srgb_encode(signal)
    elif options.gamma != 1.0:
        signal = signal ** options.gamma
    dtype = np.uint8 if options.bit_depth == 8 else np.uint16
    return np.rint(signal * full).astype(dtype)


def render_flange(camera: CameraModel, flange: FlangeModel, flange2cam,
                  options: RenderOptions | None = None,
                  rng: np.random.Generator | None = None) -> np.ndarray:
    """Render a photograph of the flange.

    Parameters
    ----------
    camera : CameraModel
        Intrinsics, distortion and image size; all geometry goes through its model.
    flange : FlangeModel
        Outer rim, holes; ``thickness`` unless ``options.thickness`` overrides it.
    flange2cam : ndarray, shape (4, 4)
        Pose of the flange in the camera frame, mm.
    options : RenderOptions, optional
        Default :meth:`RenderOptions.clean`.
    rng : numpy.random.Generator, optional
        Clutter, lighting direction, highlight, texture and noise; default a fixed seed (0) so
        that a call without it is reproducible.

    Returns
    -------
    image : ndarray, shape (H, W) uint8 (or (H, W, 3) BGR with ``options.color``; uint16 for
        ``bit_depth`` > 8)

    Raises
    ------
    InputError
        If the flange is (partly) behind the camera, beyond the distortion model's range, or
        turned away from the camera.

    Convention
    ----------
    ``flange2cam`` maps flange points (mm) into the OpenCV camera frame; pixel (0, 0) is the
    centre of the top-left pixel. See :func:`render_truth` for the exact projected contours.
    """
    options = RenderOptions.clean() if options is None else options
    rng = np.random.default_rng(0) if rng is None else rng
    return encode(render_linear(camera, flange, flange2cam, options, rng), options, rng)


def render_truth(camera: CameraModel, flange: FlangeModel, flange2cam,
                 thickness: float | None = None, hole_depth: float | None = None) -> dict:
    """Exact projected geometry of a flange view, for tests and overlays.

    Parameters
    ----------
    camera : CameraModel
    flange : FlangeModel
    flange2cam : ndarray, shape (4, 4)
    thickness : float, optional
        Side-wall height for the silhouette, mm (default ``flange.thickness``).
    hole_depth : float, optional
        Depth of the holes for ``"hole_bottoms"``, mm (default ``RenderOptions().hole_depth``).

    Returns
    -------
    dict
        ``"outer"`` and each hole name: (M, 2) distorted pixel contour of the circle, closed
        implicitly, chord error < 1e-4 px; ``"angles"``: {name: (M,) angle (rad) of each contour
        point about its circle centre, flange frame}; ``"centers_px"``: {name: (2,) projection
        of the 3-D circle centre} (not the image ellipse's centre); ``"radii_mm"``: {name: r};
        ``"centers_cam"``: {name: (3,) mm}; ``"normal_cam"`` (3,) face normal (towards the
        camera); ``"center_cam"`` (3,) flange origin, mm; ``"silhouette"`` (M, 2) px outline
        of the flange including its side wall; ``"face_coverage"`` (H, W) exact fraction of
        each pixel covered by the face (rim disc minus holes); ``"hole_bottoms"``: {hole name:
        (M, 2) px outline of the visible part of the hole's dark bottom, or None when the rim
        hides it}; ``"flange2cam"`` (4, 4).

    Raises
    ------
    InputError
        For a pose with the flange behind the camera or turned away from it.
    """
    scene = _Scene(camera, flange2cam)
    t = float(flange.thickness if thickness is None else thickness)
    _check_pose(scene, flange, t)
    out: dict = {"angles": {}, "centers_px": {}, "centers_cam": {}, "radii_mm": {}}
    for name, center, radius in flange.circles():
        ang, px = scene.circle_px(center, radius)
        out[name] = px
        out["angles"][name] = ang
        c3 = transform_points(scene.flange2cam, np.array([[center[0], center[1], 0.0]]))[0]
        out["centers_cam"][name] = c3
        out["centers_px"][name] = camera.project(c3[None, :])[0]
        out["radii_mm"][name] = float(radius)
    out["normal_cam"] = scene.R[:, 2].copy()
    out["center_cam"] = scene.t.copy()
    out["flange2cam"] = scene.flange2cam.copy()
    out["silhouette"] = (scene.cylinder_silhouette_px(flange.outer_radius, 0.0, -t) if t > 0
                         else out["outer"])
    shape = (camera.height, camera.width)
    holes = [out[h.name] for h in flange.holes]
    depth = float(RenderOptions().hole_depth if hole_depth is None else hole_depth)
    out["hole_bottoms"] = {h.name: (scene.hole_bottom_px(h.center, h.radius, depth) if depth > 0
                                    else out[h.name]) for h in flange.holes}
    out["face_coverage"] = np.clip(polygon_coverage([out["outer"]] + holes, shape,
                                                    [1.0] + [-1.0] * len(holes)), 0, 1)
    return out
