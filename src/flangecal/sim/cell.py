"""A simulated dual-robot cell with complete ground truth, behind ``simulate`` and ``demo``.

Two ABB IRB 1400 arms face each other. The **vision robot** carries a camera on its flange
(``cam2vflange``); the **target robot** shows its bare flange to that camera. Every shot is a
reachable robot configuration: the wanted flange poses are turned into joint values by a
numerical inverse kinematics of the same kinematic model the tracker fit uses, and the robots'
readings are the forward kinematics of those joints plus a small controller reading error. The
images are rendered from the *true* ``tflange2cam``; the laser-tracker sweeps of both robots
(joints 1, 3 and 4) come from :mod:`flangecal.sim.tracker`.

Presets
-------
``paper``
    The paper's layout (Wei, Zhang & Zhang 2011, §3): the vision robot stands still, the target
    flange is moved to five coplanar positions about 360 mm from the camera (one near the image
    centre, four towards the corners, as the paper's Fig. 7) and to two validation poses whose
    normals in the target base are tilted 40° and 45°; both robots are swept for the tracker.
``free``
    Tracker-free: both robots move between 12 calibration shots, the camera's orientation
    varying by about ±12°; ``tbase2vbase`` is to be estimated from the shots (A X = Y B).

Convention
----------
Transforms are ``a2b`` 4×4 matrices in mm (conventions.md). For every shot
``tflange2cam = inv(cam2vflange) @ inv(vflange2vbase) @ tbase2vbase @ tflange2tbase`` with the
*true* flange poses; ``*_reading`` are what the controllers report,
``reading = exp_pose(δ) @ true`` with δ ~ N(0, diag(σ_rot², σ_rot², σ_rot², σ_t², σ_t², σ_t²))
(``ReadingNoise.pose_frame="flange"``: ``reading = true @ exp_pose(δ)``). Joint values are in
degrees, as the controller reports them.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from ..camera import CameraModel
from ..errors import InputError
from ..flange import FlangeModel, paper_flange
from ..geometry.transforms import (
    exp_pose,
    invert_transform,
    log_pose,
    matrix_from_rotvec,
    transform_from,
    transform_points,
)

log = logging.getLogger(__name__)

PRESETS = ("paper", "free")

#: ABB IRB 1400 axis ranges (degrees, product specification), used as IK bounds.
IRB1400_LIMITS_DEG = np.array([[-170, 170], [-70, 70], [-65, 70], [-150, 150], [-115, 115],
                               [-300, 300]], dtype=np.float64)

#: The paper's hand-eye result (§3, single image), the centre of the simulated mounting.
PAPER_CAM2VFLANGE = transform_from([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                                   [60.0, 1.0, 104.0])


@dataclass(frozen=True)
class ReadingNoise:
    """1σ noise levels of the simulated measurements.

    Parameters
    ----------
    pose_rot_deg, pose_trans_mm : float
        Per-axis 1σ of a controller's flange-pose reading (left perturbation; degrees, mm).
    joint_deg : float
        Per-joint 1σ of the joint readings logged with the tracker points (degrees).
    tracker_mm, tracker_mm_per_m : float
        Laser-tracker point noise, 1σ per axis: ``tracker_mm + tracker_mm_per_m · range_m``.
    pose_frame : {"base", "flange"}
        Where the reading error acts: ``base`` (default) ``reading = exp(δ) @ true``, the left
        perturbation of conventions.md that the joint estimate assumes (a rotation about the
        base's origin, like a joint-1 error, also moves the flange); ``flange``
        ``reading = true @ exp(δ)``, an error about the flange itself (repeatability as a data
        sheet states it).
    """

    pose_rot_deg: float = 0.002
    pose_trans_mm: float = 0.015
    joint_deg: float = 0.0005
    tracker_mm: float = 0.010
    tracker_mm_per_m: float = 0.003
    pose_frame: str = "base"

    def __post_init__(self) -> None:
        if self.pose_frame not in ("base", "flange"):
            raise InputError(f"ReadingNoise.pose_frame is '{self.pose_frame}', expected 'base' or "
                             f"'flange'.")

    def scaled(self, factor: float) -> "ReadingNoise":
        """All robot-reading noise levels multiplied by ``factor`` (tracker noise unchanged)."""
        return replace(self, pose_rot_deg=self.pose_rot_deg * factor,
                       pose_trans_mm=self.pose_trans_mm * factor,
                       joint_deg=self.joint_deg * factor)


@dataclass(frozen=True)
class SimShot:
    """One simulated shot: both robots' configurations, readings, the true relative pose, image.

    Attributes
    ----------
    name : str
        Image file name relative to the session folder (``images/shot_01.png``).
    role : str
        ``calibrate`` or ``validate``.
    q_target_deg, q_vision_deg : ndarray, shape (6,)
        Joint values of each robot (degrees), as the controller reports them.
    tflange2tbase, vflange2vbase : ndarray, shape (4, 4)
        True flange poses (mm).
    tflange2tbase_reading, vflange2vbase_reading : ndarray, shape (4, 4)
        The controllers' readings (true pose with reading noise).
    tflange2cam : ndarray, shape (4, 4)
        True pose of the target flange in the camera, from which the image was rendered.
    image : ndarray, shape (H, W), uint8, or None
        The rendered image (None when the cell was simulated with ``render=False``).
    """

    name: str
    role: str
    q_target_deg: np.ndarray
    q_vision_deg: np.ndarray
    tflange2tbase: np.ndarray
    vflange2vbase: np.ndarray
    tflange2tbase_reading: np.ndarray
    vflange2vbase_reading: np.ndarray
    tflange2cam: np.ndarray
    image: np.ndarray | None = field(default=None, repr=False)


@dataclass(frozen=True)
class SimulatedCell:
    """A simulated dual-robot cell and all of its ground truth.

    Attributes
    ----------
    preset : str
        ``paper`` or ``free``.
    camera : CameraModel
    flange : FlangeModel
    kinematics_name : str
        Preset name of both robots' kinematic model (``abb_irb1400``).
    kinematics : object
        The kinematic model (``flange2base(q_deg)``), the same for both robots.
    cam2vflange : ndarray, shape (4, 4)
        True hand-eye transform (camera in the vision robot's flange frame), mm.
    tbase2vbase : ndarray, shape (4, 4)
        True base link (target base in the vision base), mm.
    tbase2tracker, vbase2tracker : ndarray, shape (4, 4)
        True robot bases in the laser-tracker frame, mm.
    smr_in_tflange, smr_in_vflange : ndarray, shape (3,)
        True tracker-sphere centres in each flange frame, mm.
    shots : tuple of SimShot
    tracker_target, tracker_vision : flangecal.metrology.tracker_io.TrackerData
        Simulated tracker sweeps of each robot (:func:`flangecal.sim.tracker.simulate_sweeps`),
        joints 1, 3, 4 over 80°, 60°, 180°.
    estimate_tbase2vbase : bool
        True for the tracker-free preset: its session says ``tbase2vbase: {estimate: true}``.
    noise : ReadingNoise
    seed : int or None
        The seed the generator came from, if known (recorded in truth.json).
    """

    preset: str
    camera: CameraModel
    flange: FlangeModel
    kinematics_name: str
    kinematics: Any
    cam2vflange: np.ndarray
    tbase2vbase: np.ndarray
    tbase2tracker: np.ndarray
    vbase2tracker: np.ndarray
    smr_in_tflange: np.ndarray
    smr_in_vflange: np.ndarray
    shots: tuple[SimShot, ...]
    tracker_target: Any
    tracker_vision: Any
    estimate_tbase2vbase: bool
    noise: ReadingNoise
    seed: int | None = None

    def truth(self) -> dict:
        """All ground truth as a JSON-ready dict (``flangecal.truth/1``; matrices mm, q deg)."""
        return {
            "format": "flangecal.truth/1",
            "preset": self.preset,
            "seed": self.seed,
            "cam2vflange": self.cam2vflange,
            "tbase2vbase": self.tbase2vbase,
            "tbase2tracker": self.tbase2tracker,
            "vbase2tracker": self.vbase2tracker,
            "smr_in_flange": {"target": self.smr_in_tflange, "vision": self.smr_in_vflange},
            "camera": {"K": self.camera.K, "dist": self.camera.dist,
                       "width": self.camera.width, "height": self.camera.height},
            "flange": self.flange.name,
            "kinematics": self.kinematics_name,
            "noise": {"pose_rot_deg": self.noise.pose_rot_deg,
                      "pose_trans_mm": self.noise.pose_trans_mm,
                      "joint_deg": self.noise.joint_deg,
                      "tracker_mm": self.noise.tracker_mm,
                      "tracker_mm_per_m": self.noise.tracker_mm_per_m,
                      "pose_frame": self.noise.pose_frame},
            "shots": [{"image": s.name, "role": s.role, "tflange2cam": s.tflange2cam,
                       "tflange2tbase": s.tflange2tbase, "vflange2vbase": s.vflange2vbase,
                       "q_target_deg": s.q_target_deg, "q_vision_deg": s.q_vision_deg}
                      for s in self.shots],
        }


# --------------------------------------------------------------------------------------------
# inverse kinematics
def solve_ik(kinematics, flange2base, q_seed_deg, limits_deg=IRB1400_LIMITS_DEG,
             tol_mm: float = 1e-7) -> np.ndarray | None:
    """Joint values (degrees) whose forward kinematics reach ``flange2base``, or None.

    A bounded trust-region least-squares fit of the pose error (rotation vector scaled by
    1000 mm/rad, translation mm) from ``q_seed_deg``, within the axis ranges.

    Parameters
    ----------
    kinematics : object
        Has ``flange2base(q_deg) -> (4, 4)``.
    flange2base : ndarray, shape (4, 4)
        Wanted flange pose in the robot base, mm.
    q_seed_deg : ndarray, shape (6,)
        Start configuration (picks the IK branch).
    limits_deg : ndarray, shape (6, 2)
        Axis ranges; the solution stays strictly inside them.
    tol_mm : float
        Acceptance: pose error below ``tol_mm`` (and 1e-9 rad).

    Returns
    -------
    q_deg : ndarray, shape (6,) or None
        None when the pose is out of reach within the axis ranges.
    """
    target = np.asarray(flange2base, dtype=np.float64)
    lo, hi = limits_deg[:, 0] + 1e-6, limits_deg[:, 1] - 1e-6
    q0 = np.clip(np.asarray(q_seed_deg, dtype=np.float64), lo, hi)

    def residual(q):
        d = log_pose(target, kinematics.flange2base(q))
        return np.concatenate([d[:3] * 1000.0, d[3:]])

    sol = least_squares(residual, q0, bounds=(lo, hi), xtol=1e-15, ftol=1e-15, gtol=1e-15,
                        max_nfev=400)
    err = residual(sol.x)
    if np.abs(err).max() > max(tol_mm, 1e-6) * 10:
        return None
    return sol.x


# --------------------------------------------------------------------------------------------
def _perturbed(rng: np.random.Generator, a2b, rot_deg: float, trans_mm: float) -> np.ndarray:
    delta = np.concatenate([rng.normal(scale=math.radians(rot_deg), size=3),
                            rng.normal(scale=trans_mm, size=3)])
    return exp_pose(delta) @ a2b


def _reading(rng: np.random.Generator, true_pose, noise: ReadingNoise) -> np.ndarray:
    if noise.pose_frame == "flange":
        # true @ exp(δ) = (exp(δ) acting on the identity) expressed in the flange frame
        return true_pose @ _perturbed(rng, np.eye(4), noise.pose_rot_deg, noise.pose_trans_mm)
    return _perturbed(rng, true_pose, noise.pose_rot_deg, noise.pose_trans_mm)


def _flange_in_image(camera: CameraModel, flange: FlangeModel, flange2cam,
                     margin_px: float) -> bool:
    """True when the whole outer rim (and the side wall) projects inside the image with margin."""
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    r = flange.outer_radius
    rim = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(ang)])
    pts = np.vstack([rim, rim - [0.0, 0.0, max(flange.thickness, 0.0)]])
    P = transform_points(flange2cam, pts)
    if np.any(P[:, 2] <= 1.0):
        return False
    px = camera.project(P)
    return bool(np.all(px[:, 0] >= margin_px) and np.all(px[:, 0] <= camera.width - 1 - margin_px)
                and np.all(px[:, 1] >= margin_px)
                and np.all(px[:, 1] <= camera.height - 1 - margin_px))


def _ray_plane(camera: CameraModel, pixel, plane_point, plane_normal) -> np.ndarray:
    """Camera-frame point where the viewing ray of ``pixel`` meets a plane."""
    ray = np.append(camera.undistort(np.asarray(pixel, dtype=np.float64).reshape(1, 2))[0], 1.0)
    s = np.dot(plane_normal, plane_point) / np.dot(plane_normal, ray)
    return s * ray


def _facing_rotation(normal_cam, spin_rad: float) -> np.ndarray:
    """Rotation of a flange whose +z (out of the face) is ``normal_cam``, spun about it."""
    z = np.asarray(normal_cam, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = helper - z * np.dot(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    return R @ matrix_from_rotvec([0.0, 0.0, spin_rad])


def _normal_tilted(tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """A flange normal (camera frame) facing the camera (−z), tilted ``tilt_deg`` away from it."""
    t, a = math.radians(tilt_deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), -math.cos(t)])


# --------------------------------------------------------------------------------------------
def _default_render_options():
    from .render import RenderOptions

    return RenderOptions.thick()


def _load_parts():
    """The cell's collaborators (kinematics preset, default camera)."""
    from ..robots.kinematics import read_kinematics
    from .poses import default_camera

    return read_kinematics("abb_irb1400"), default_camera()


def simulate_cell(rng: np.random.Generator, preset: str = "paper", render_options=None, *,
                  render: bool = True, noise: ReadingNoise | None = None,
                  camera: CameraModel | None = None, flange: FlangeModel | None = None,
                  n_calibrate: int | None = None, n_validate: int = 2,
                  distance_mm: float = 360.0, seed: int | None = None) -> SimulatedCell:
    """Simulate a dual-robot cell with ground truth, images and tracker sweeps.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    preset : {"paper", "free"}
        Layout (module docstring).
    render_options : flangecal.sim.render.RenderOptions or callable, optional
        Image realism; default ``RenderOptions.thick()`` (8 mm side wall, dark wrist behind).
        A callable ``(camera, flange, flange2cam, rng) -> image`` renders each shot instead
        (e.g. with :func:`flangecal.sim.raycast.raycast_flange`).
    render : bool
        False skips rendering (truth and readings only; fast, for tests of the geometry).
    noise : ReadingNoise, optional
        Robot-reading and tracker noise levels (default :class:`ReadingNoise`).
    camera : CameraModel, optional
        Default ``flangecal.sim.poses.default_camera()`` (1280×960).
    flange : FlangeModel, optional
        Default the paper's flange with an 8 mm thick side wall.
    n_calibrate : int, optional
        Calibration shots: 5 for ``paper`` (the paper's five coplanar poses), 12 for ``free``.
    n_validate : int
        Validation shots (the paper: 2, normals tilted 40° and 45° in the target base).
    distance_mm : float
        Camera-to-flange distance of the ``paper`` preset's calibration plane.
    seed : int, optional
        Recorded in the truth for reproducibility (the randomness itself comes from ``rng``).

    Returns
    -------
    SimulatedCell
    """
    if preset not in PRESETS:
        raise InputError(f"simulate: preset '{preset}' is unknown, expected one of "
                         f"{', '.join(PRESETS)}.")
    noise = noise or ReadingNoise()
    kin, default_cam = _load_parts()
    camera = camera or default_cam
    flange = flange or paper_flange(thickness=8.0)
    if render and render_options is None:
        render_options = _default_render_options()
    n_cal = n_calibrate if n_calibrate is not None else (5 if preset == "paper" else 12)
    if n_cal < 1 or n_validate < 0:
        raise InputError(f"simulate: n_calibrate is {n_cal} and n_validate {n_validate}, "
                         f"expected at least one calibration shot.")

    # ---- the cell's fixed geometry (truth) ------------------------------------------------
    cam2vflange = _perturbed(rng, PAPER_CAM2VFLANGE, 1.0, 2.0)
    # target base ≈ 1.9 m in front of the vision base, turned to face it
    tbase2vbase = transform_from(
        matrix_from_rotvec([0, 0, math.pi])
        @ matrix_from_rotvec(rng.normal(scale=math.radians(1.5), size=3)),
        [1900.0 + rng.normal(scale=20.0), rng.normal(scale=30.0), rng.normal(scale=15.0)])
    # tracker ≈ 2 m from both robots, beside the cell, z roughly up
    tracker2vbase = transform_from(
        matrix_from_rotvec([0, 0, rng.uniform(-math.pi, math.pi)])
        @ matrix_from_rotvec(rng.normal(scale=math.radians(0.5), size=3)),
        [950.0, -2000.0, 200.0] + rng.normal(scale=[50.0, 50.0, 30.0]))
    vbase2tracker = invert_transform(tracker2vbase)
    tbase2tracker = vbase2tracker @ tbase2vbase
    smr_in_tflange = np.array([35.0, -25.0, 60.0]) + rng.normal(scale=3.0, size=3)
    smr_in_vflange = np.array([-40.0, 45.0, 70.0]) + rng.normal(scale=3.0, size=3)

    # the vision robot's home for the shots: flange ≈ 750 mm out, z (and the camera) along +x
    # looking 15° down, which keeps the wrist (axis 5) away from its singularity at 0°
    vflange_home = transform_from(matrix_from_rotvec([0.0, math.radians(15.0), 0.0])
                                  @ kin.flange2base(np.zeros(6))[:3, :3], [750.0, 0.0, 1100.0])
    q_vision_home = solve_ik(kin, vflange_home, [0, 20, 10, 0, 0, 0])
    if q_vision_home is None:
        raise RuntimeError("simulated vision robot home pose is out of reach")  # a design bug
    q_target_seed = np.array([0.0, 20.0, 10.0, 0.0, 0.0, 0.0])

    plans: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = []  # role, q_v, q_t, tflange2cam
    if preset == "paper":
        plans += _paper_plan(rng, kin, camera, flange, cam2vflange, tbase2vbase, q_vision_home,
                             q_target_seed, n_cal, n_validate, distance_mm)
    else:
        plans += _free_plan(rng, kin, camera, flange, cam2vflange, tbase2vbase, q_vision_home,
                            q_target_seed, n_cal, n_validate)

    shots = []
    for i, (role, q_v, q_t, _) in enumerate(plans):
        vflange2vbase = kin.flange2base(q_v)
        tflange2tbase = kin.flange2base(q_t)
        # the rendered pose follows from the reached joints (exactly consistent with the chain)
        tflange2cam = (invert_transform(cam2vflange) @ invert_transform(vflange2vbase)
                       @ tbase2vbase @ tflange2tbase)
        name = f"images/{'shot' if role == 'calibrate' else 'check'}_{i + 1:02d}.png"
        image = None
        if render:
            if callable(render_options):
                image = render_options(camera, flange, tflange2cam, rng)
            else:
                from .render import render_flange

                image = render_flange(camera, flange, tflange2cam, render_options, rng)
        shots.append(SimShot(name=name, role=role, q_target_deg=q_t, q_vision_deg=q_v,
                             tflange2tbase=tflange2tbase, vflange2vbase=vflange2vbase,
                             tflange2tbase_reading=_reading(rng, tflange2tbase, noise),
                             vflange2vbase_reading=_reading(rng, vflange2vbase, noise),
                             tflange2cam=tflange2cam, image=image))

    # the tracker sweeps are cheap: every cell has them, a session may leave them out
    tracker_target = _sweeps(rng, kin, tbase2tracker, smr_in_tflange, noise)
    tracker_vision = _sweeps(rng, kin, vbase2tracker, smr_in_vflange, noise)

    return SimulatedCell(preset=preset, camera=camera, flange=flange,
                         kinematics_name="abb_irb1400", kinematics=kin,
                         cam2vflange=cam2vflange, tbase2vbase=tbase2vbase,
                         tbase2tracker=tbase2tracker, vbase2tracker=vbase2tracker,
                         smr_in_tflange=smr_in_tflange, smr_in_vflange=smr_in_vflange,
                         shots=tuple(shots), tracker_target=tracker_target,
                         tracker_vision=tracker_vision, estimate_tbase2vbase=(preset == "free"),
                         noise=noise, seed=seed)


def _target_joints(kin, tflange2cam, vflange2vbase, cam2vflange, tbase2vbase, q_seed):
    """IK of the target robot for a wanted ``tflange2cam`` (None if unreachable)."""
    tflange2tbase = (invert_transform(tbase2vbase) @ vflange2vbase @ cam2vflange @ tflange2cam)
    q = solve_ik(kin, tflange2tbase, q_seed)
    if q is None:
        # the wrist-flipped branch is often the reachable one when the flange faces back
        q = solve_ik(kin, tflange2tbase, np.asarray(q_seed) + [0, 0, 0, 180, 0, 0])
    return q


def _paper_plan(rng, kin, camera, flange, cam2vflange, tbase2vbase, q_vision, q_seed,
                n_cal, n_val, distance_mm):
    """Five coplanar calibration poses (Fig. 7) and validation poses tilted 40°/45° in tbase."""
    vflange2vbase = kin.flange2base(q_vision)
    plans = []
    # calibration plane: the face tilted ≈ 30° from facing the camera, its centre on the axis
    tilt = rng.uniform(25.0, 35.0)
    normal = _normal_tilted(tilt, rng.uniform(-180.0, 180.0))
    center0 = np.array([0.0, 0.0, distance_mm])
    c = camera.K[:2, 2]
    half = np.array([camera.width, camera.height]) / 2.0
    spots = [c] + [c + half * np.array(s) * 0.55 for s in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    k = 0
    attempts = 0
    while k < n_cal:
        attempts += 1
        if attempts > 50 * n_cal:
            raise RuntimeError("could not place the paper preset's calibration shots")  # design bug
        # beyond the paper's five, further shots scatter around the same five spots
        jitter = 6.0 if k < len(spots) else 40.0
        spot = spots[k % len(spots)] + rng.normal(scale=jitter, size=2)
        center = _ray_plane(camera, spot, center0, normal)
        R = _facing_rotation(normal, math.radians(rng.uniform(-10.0, 10.0)) + math.pi)
        tflange2cam = transform_from(R, center)
        if not _flange_in_image(camera, flange, tflange2cam, 20.0):
            continue
        q_t = _target_joints(kin, tflange2cam, vflange2vbase, cam2vflange, tbase2vbase, q_seed)
        if q_t is None:
            continue
        plans.append(("calibrate", q_vision, q_t, tflange2cam))
        k += 1
    # validation: normals in the target base tilted 40°, 45°, ... upwards, facing the camera
    cam2tbase = invert_transform(tbase2vbase) @ vflange2vbase @ cam2vflange
    for j in range(n_val):
        elev = math.radians(40.0 + 5.0 * j)
        for _ in range(200):
            normal_tbase = np.array([math.cos(elev), 0.0, math.sin(elev)])
            azimuth = matrix_from_rotvec([0, 0, math.radians(rng.uniform(-8, 8))])
            normal_tbase = azimuth @ normal_tbase
            normal_cam = cam2tbase[:3, :3].T @ normal_tbase
            if normal_cam[2] > -0.3:
                raise RuntimeError("validation normal faces away from the camera")  # design bug
            spot = c + half * rng.uniform(-0.3, 0.3, size=2)
            center = _ray_plane(camera, spot, [0, 0, distance_mm + rng.uniform(-20, 20)],
                                [0, 0, 1.0])
            R = _facing_rotation(normal_cam, rng.uniform(-math.pi, math.pi))
            tflange2cam = transform_from(R, center)
            if not _flange_in_image(camera, flange, tflange2cam, 20.0):
                continue
            q_t = _target_joints(kin, tflange2cam, vflange2vbase, cam2vflange, tbase2vbase, q_seed)
            if q_t is not None:
                plans.append(("validate", q_vision, q_t, tflange2cam))
                break
        else:
            raise RuntimeError("could not place a validation shot")  # design bug
    return plans


def _free_plan(rng, kin, camera, flange, cam2vflange, tbase2vbase, q_vision_home, q_seed,
               n_cal, n_val):
    """Both robots move: the camera orientation varies ±12°, the flange faces it from 300–450 mm."""
    home = kin.flange2base(q_vision_home)
    plans = []
    attempts = 0
    while len(plans) < n_cal + n_val:
        attempts += 1
        if attempts > 100 * (n_cal + n_val):
            raise RuntimeError("could not place the free preset's shots")  # design bug
        # camera orientation: rotations about its x and y (and z) axes, ±12°
        rot_cam = matrix_from_rotvec(np.radians(rng.uniform([-12, -12, -12], [12, 12, 12])))
        cam2vbase_home = home @ cam2vflange
        cam2vbase = transform_from(cam2vbase_home[:3, :3] @ rot_cam,
                                   cam2vbase_home[:3, 3] + rng.uniform(-60, 60, size=3))
        vflange2vbase = cam2vbase @ invert_transform(cam2vflange)
        q_v = solve_ik(kin, vflange2vbase, q_vision_home)
        if q_v is None:
            continue
        tilt = rng.uniform(15.0, 45.0)
        normal = _normal_tilted(tilt, rng.uniform(-180, 180))
        size = np.array([camera.width, camera.height])
        spot = camera.K[:2, 2] + size * rng.uniform(-0.25, 0.25, 2)
        center = _ray_plane(camera, spot, [0, 0, rng.uniform(300.0, 450.0)], [0, 0, 1.0])
        R = _facing_rotation(normal, rng.uniform(-math.pi, math.pi))
        tflange2cam = transform_from(R, center)
        if not _flange_in_image(camera, flange, tflange2cam, 20.0):
            continue
        q_t = _target_joints(kin, tflange2cam, kin.flange2base(q_v), cam2vflange, tbase2vbase,
                             q_seed)
        if q_t is None:
            continue
        role = "calibrate" if len(plans) < n_cal else "validate"
        plans.append((role, q_v, q_t, tflange2cam))
    return plans


def _sweeps(rng, kin, base2tracker, smr_in_flange, noise: ReadingNoise):
    """Tracker sweeps of joints 1, 3, 4 over 80°, 60°, 180° (:mod:`flangecal.sim.tracker`)."""
    from . import tracker as sim_tracker

    return sim_tracker.simulate_sweeps(
        rng, kin, base2tracker, smr_in_flange, home_q=sim_tracker.DEFAULT_HOME_Q,
        sweeps=sim_tracker.DEFAULT_SWEEPS, n_points=30,
        noise=(noise.tracker_mm, noise.tracker_mm_per_m), joint_noise_deg=noise.joint_deg)
