"""Simulated laser-tracker measurements of an SMR on a robot flange (ground truth for tests).

Convention
----------
``base2tracker`` maps the robot's base into the tracker frame (mm); ``smr_in_flange`` is the SMR
centre in the flange frame (mm); readings are degrees. Tracker noise is Gaussian with 1σ per
coordinate ``a + b·d`` (``a`` mm, ``b`` mm/m, ``d`` distance from the tracker origin); joint
readings are the true angles plus Gaussian noise. With ``dh_errors`` the *true* robot differs
from ``model`` (the controller's nominal model), which still produces the recorded flange poses.
"""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np

from ..errors import InputError
from ..geometry.transforms import matrix_from_euler_zyx_deg, transform_from
from ..metrology.tracker_io import TrackerData, write_tracker
from ..robots.kinematics import KinematicModel, read_kinematics

#: The issue's acceptance settings: joints 1, 3, 4 swept over 80°, 60°, 180°.
DEFAULT_SWEEPS = {1: (-40.0, 80.0), 3: (-30.0, 60.0), 4: (-90.0, 180.0)}
#: A sensible home pose for an IRB 1400 (wrist bent so the SMR is off the joint-4 axis).
DEFAULT_HOME_Q = (0.0, 10.0, 10.0, 0.0, 40.0, 0.0)


def _measure(rng, true_model, model, base2tracker, smr, q_true, noise, joint_noise_deg):
    T_true = true_model.flange2base(q_true)
    x = T_true[:, :3, :3] @ smr + T_true[:, :3, 3]
    p = x @ base2tracker[:3, :3].T + base2tracker[:3, 3]
    a, b = noise
    sigma = a + b * np.linalg.norm(p, axis=1) / 1000.0
    p_meas = p + rng.normal(size=p.shape) * sigma[:, None]
    q_read = q_true + rng.normal(scale=joint_noise_deg, size=q_true.shape)
    return p_meas, q_read, model.flange2base(q_read)


def simulate_sweeps(rng: np.random.Generator, model: KinematicModel | str, base2tracker,
                    smr_in_flange, home_q=DEFAULT_HOME_Q,
                    sweeps: Mapping[int, tuple[float, float]] = DEFAULT_SWEEPS,
                    n_points: int = 30, noise: tuple[float, float] = (0.010, 0.003),
                    joint_noise_deg: float = 0.0005, dh_errors=None) -> TrackerData:
    """Single-axis sweeps of a robot measured by a laser tracker.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    model : KinematicModel or str
        The nominal (controller) model, or a preset name.
    base2tracker : array_like, shape (4, 4)
        True robot base pose in the tracker frame (mm).
    smr_in_flange : array_like, shape (3,)
        True SMR centre in the flange frame (mm).
    home_q : array_like, shape (n,)
        Readings of the joints that do not move (degrees).
    sweeps : mapping joint -> (start_deg, span_deg)
        For each swept joint (1-based), its reading goes from ``start`` to ``start + span`` in
        ``n_points`` equal steps while the others stay at ``home_q``. Sweep labels are ``j<k>``.
    n_points : int
        Points per sweep.
    noise : (a, b)
        Tracker 1σ per coordinate ``a`` mm + ``b`` mm per metre of distance.
    joint_noise_deg : float
        1σ of the recorded joint readings (degrees).
    dh_errors : array_like, shape (n, 4), optional
        Errors of the true robot's DH rows (dalpha deg, da mm, dd mm, dtheta deg).

    Returns
    -------
    TrackerData
        Rows in sweep order, with both the joint readings ``q`` and the nominal flange pose
        readings ``flange2base`` (write with :func:`write_tracker_csv`).
    """
    model = read_kinematics(model)
    true_model = model if dh_errors is None else model.with_errors(dh_errors)
    base2tracker = np.asarray(base2tracker, dtype=np.float64)
    smr = np.asarray(smr_in_flange, dtype=np.float64).reshape(3)
    home = np.asarray(home_q, dtype=np.float64).reshape(model.n_joints)
    if n_points < 1:
        raise InputError(f"n_points is {n_points}, expected at least 1.")
    q_rows, labels, joints = [], [], []
    for joint, (start, span) in sweeps.items():
        if not 1 <= int(joint) <= model.n_joints:
            raise InputError(f"sweep joint {joint} is not in 1..{model.n_joints}.")
        q = np.repeat(home[None], n_points, axis=0)
        q[:, int(joint) - 1] = start + np.linspace(0.0, span, n_points)
        q_rows.append(q)
        labels += [f"j{int(joint)}"] * n_points
        joints += [int(joint)] * n_points
    q_true = np.vstack(q_rows)
    p, q_read, f2b = _measure(rng, true_model, model, base2tracker, smr, q_true, noise,
                              joint_noise_deg)
    return TrackerData(p, tuple(labels), np.array(joints), q_read, f2b, None, "simulated sweeps")


def simulate_poses(rng: np.random.Generator, model: KinematicModel | str, base2tracker,
                   smr_in_flange, q_deg, noise: tuple[float, float] = (0.010, 0.003),
                   joint_noise_deg: float = 0.0005, dh_errors=None,
                   label: str = "poses") -> TrackerData:
    """Tracker measurements at general robot poses ``q_deg`` (N, n): one sweep ``label``,
    joint 0. Same noise model and outputs as :func:`simulate_sweeps`."""
    model = read_kinematics(model)
    true_model = model if dh_errors is None else model.with_errors(dh_errors)
    q_true = np.atleast_2d(np.asarray(q_deg, dtype=np.float64))
    p, q_read, f2b = _measure(rng, true_model, model, np.asarray(base2tracker, float),
                              np.asarray(smr_in_flange, float).reshape(3), q_true, noise,
                              joint_noise_deg)
    N = len(q_true)
    return TrackerData(p, (label,) * N, np.zeros(N, int), q_read, f2b, None, "simulated poses")


def write_tracker_csv(path: str | os.PathLike, data: TrackerData, pose_format: str = "abb",
                      include_q: bool = True, include_flange: bool = True) -> None:
    """Write simulated (or any) tracker data in the formats.md tracker CSV format."""
    write_tracker(path, data, pose_format, include_q, include_flange)


def dual_robot_cell(rng: np.random.Generator | None = None) -> dict:
    """A reference cell: two IRB 1400s facing each other, a tracker about 2 m from each base.

    Returns ``{"tbase2tracker", "vbase2tracker", "smr_target", "smr_vision", "home_q"}``
    (mm, degrees). With ``rng`` the poses and SMR offsets get small random variations.
    """
    jitter = (lambda s, n=3: rng.normal(scale=s, size=n)) if rng is not None else \
        (lambda s, n=3: np.zeros(n))
    # Tracker at the origin, z up; the robots 1.6 m to either side, 1.2 m in front, 0.8 m below
    # the tracker head (distances ≈ 2.1 m to each base).
    e_t = np.array([35.0, 0.4, -0.3]) + jitter(2.0)
    e_v = np.array([-145.0, -0.5, 0.2]) + jitter(2.0)
    tbase2tracker = transform_from(matrix_from_euler_zyx_deg(*e_t),
                                   np.array([1600.0, 1200.0, -800.0]) + jitter(50.0))
    vbase2tracker = transform_from(matrix_from_euler_zyx_deg(*e_v),
                                   np.array([-1600.0, 1200.0, -800.0]) + jitter(50.0))
    return {"tbase2tracker": tbase2tracker, "vbase2tracker": vbase2tracker,
            "smr_target": np.array([45.0, -30.0, 65.0]) + jitter(5.0),
            "smr_vision": np.array([-35.0, 40.0, 55.0]) + jitter(5.0),
            "home_q": np.array(DEFAULT_HOME_Q)}
