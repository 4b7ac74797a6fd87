"""Synthetic cameras and flange poses for the simulators and the tests.

Convention
----------
``flange2cam`` maps flange-frame points (mm; face at z = 0, z out of the face, x towards the pin)
into the OpenCV camera frame (x right, y down, z forward). Pixel coordinates have the centre of
the top-left pixel at (0, 0). Angles given to these functions are in degrees.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from ..camera import CameraModel
from ..errors import InputError
from ..flange import FlangeModel
from ..geometry.transforms import transform_from, transform_points

log = logging.getLogger(__name__)

#: Focal length of :func:`default_camera` as a multiple of the image width: a Ø50 mm flange at
#: 400 mm is then 200 px wide on a 1280 px sensor (160 px on 1024 px).
FOCAL_PER_WIDTH = 1.25


def default_camera(width: int = 1280, height: int = 960) -> CameraModel:
    """A realistic industrial camera (≈ 8 mm lens on a 2/3" sensor) for simulations.

    Parameters
    ----------
    width, height : int
        Image size in pixels (1280×960 and 1024×768 are the project's test sizes).

    Returns
    -------
    CameraModel
        ``fx = 1.25·width`` (``fy`` 0.03 % larger: non-square pixels), principal point a few
        pixels off the image centre, and OpenCV distortion ``k1 k2 p1 p2 k3`` =
        ``-0.16, 0.09, 4e-4, -3e-4, -0.02`` (about 3.5 % barrel, ~28 px, in the image corners;
        monotonic far beyond the image).

    Convention
    ----------
    Pixel centre of the top-left pixel at (0, 0); the principal point is given in that origin.
    """
    if int(width) <= 0 or int(height) <= 0:
        raise InputError(f"default_camera: image size {width}×{height} px, expected positive "
                         f"integers.")
    scale = width / 1280.0
    fx = FOCAL_PER_WIDTH * width
    K = np.array([[fx, 0.0, (width - 1) / 2.0 + 3.7 * scale],
                  [0.0, fx * 1.0003, (height - 1) / 2.0 - 2.9 * scale],
                  [0.0, 0.0, 1.0]])
    dist = np.array([-0.16, 0.09, 4e-4, -3e-4, -0.02])
    return CameraModel(K, dist, int(width), int(height), source=f"default_camera({width}x{height})")


def _orthonormal_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``axis`` (unit, (3,)) to a right-handed basis."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def _flange_outline_cam(flange: FlangeModel, flange2cam: np.ndarray, n: int = 256) -> np.ndarray:
    """Camera-frame points (2n, 3) of the face rim and, for a thick flange, its back rim."""
    ang = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    R = flange.outer_radius
    rims = [np.column_stack([R * np.cos(ang), R * np.sin(ang), np.full(n, z)])
            for z in sorted({0.0, -float(flange.thickness)})]
    return transform_points(flange2cam, np.vstack(rims))


def sample_flange2cam(rng: np.random.Generator, camera: CameraModel, flange: FlangeModel,
                      distance_mm=(280.0, 520.0), tilt_deg=(5.0, 55.0), margin_px: float = 20.0,
                      max_tries: int = 2000) -> np.ndarray:
    """A random flange pose whose whole face lies inside the image.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    camera : CameraModel
    flange : FlangeModel
        Its outer radius and thickness (the back rim of a thick flange must be in view too).
    distance_mm : (float, float)
        Range of the Euclidean distance from the optical centre to the flange centre, mm
        (uniform).
    tilt_deg : (float, float)
        Range of the tilt, degrees (uniform): the angle between the face normal and the
        direction from the flange centre back to the camera (0 = the face looks straight at
        the camera along the viewing ray; this is *not* the angle to the optical axis).
    margin_px : float
        Every point of the rim(s) is at least this far inside the image border.
    max_tries : int
        Rejection-sampling budget before giving up.

    Returns
    -------
    flange2cam : ndarray, shape (4, 4)
        Face towards the camera, random azimuth of the tilt, random spin about the normal, the
        flange centre's image position uniform over the image (minus the margin).

    Raises
    ------
    InputError
        If no pose satisfying the constraints is found within ``max_tries`` (e.g. the flange is
        too large for the image at that distance).

    Convention
    ----------
    ``flange2cam`` maps flange points (mm) into the OpenCV camera frame.
    """
    d_lo, d_hi = (float(v) for v in distance_mm)
    t_lo, t_hi = (float(v) for v in tilt_deg)
    if not (0 < d_lo <= d_hi) or not (0 <= t_lo <= t_hi < 90):
        raise InputError(f"sample_flange2cam: distance_mm={distance_mm} must be positive and "
                         f"increasing, tilt_deg={tilt_deg} within [0, 90).")
    W, H = camera.width, camera.height
    lo = np.array([margin_px, margin_px])
    hi = np.array([W - 1 - margin_px, H - 1 - margin_px])
    if np.any(hi <= lo):
        raise InputError(f"sample_flange2cam: margin_px={margin_px} leaves no room in a "
                         f"{W}×{H} px image.")
    for _ in range(int(max_tries)):
        distance = rng.uniform(d_lo, d_hi)
        center_px = rng.uniform(lo, hi)
        ray = camera.ray(center_px[None, :])[0]
        if not np.all(np.isfinite(ray)):
            continue
        towards_camera = -ray
        e1, e2 = _orthonormal_basis(towards_camera)
        tilt = math.radians(rng.uniform(t_lo, t_hi))
        azimuth = rng.uniform(0.0, 2.0 * math.pi)
        normal = (math.cos(tilt) * towards_camera
                  + math.sin(tilt) * (math.cos(azimuth) * e1 + math.sin(azimuth) * e2))
        n1, n2 = _orthonormal_basis(normal)
        spin = rng.uniform(0.0, 2.0 * math.pi)
        x_axis = math.cos(spin) * n1 + math.sin(spin) * n2
        R = np.column_stack([x_axis, np.cross(normal, x_axis), normal])
        flange2cam = transform_from(R, distance * ray)
        P = _flange_outline_cam(flange, flange2cam)
        if np.any(P[:, 2] <= 1.0):
            continue
        px = camera.project(P)
        if np.all(np.isfinite(px)) and np.all(px >= lo) and np.all(px <= hi):
            return flange2cam
    raise InputError(f"sample_flange2cam: no pose of the Ø{flange.outer_diameter:g} mm flange at "
                     f"{d_lo:g}–{d_hi:g} mm fits in the {W}×{H} px image with a {margin_px:g} px "
                     f"margin after {max_tries} tries.")
