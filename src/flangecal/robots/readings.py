"""Unit checks over all of one file's flange-pose readings (``shots.csv``, tracker ``f_`` columns).

A single reading cannot tell metres from millimetres or radians from degrees; a whole file can,
because a real arm's flange never stays within a few millimetres of its own base origin, and a
robot that is moved to calibrate turns its flange by far more than π degrees somewhere.
:func:`flangecal.geometry.transforms.transform_from_pose` checks each reading on its own (unit
quaternion, rotation matrix, the ``ur`` ranges); these checks run once all rows are read.

Convention
----------
``values`` are the readings in file order, one row per reading, with the fields of
``pose_format`` (formats.md): ``abb``, ``kuka`` and ``matrix`` positions in mm, ``kuka`` angles
in degrees.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..geometry.transforms import POSE_FORMATS

#: A flange closer than this to its robot's base origin in every reading of a file (mm) is a
#: file written in metres: the flange of an arm is hundreds of mm from its base origin (the
#: base frame sits at the foot), and even a work-object frame is not met to within 10 mm by
#: every pose of a calibration run.
MIN_FLANGE_DISTANCE_MM = 10.0

#: The position fields of each millimetre pose format, in the order of its fields.
_POSITION_INDEX = {"abb": (0, 1, 2), "kuka": (0, 1, 2), "matrix": (3, 7, 11)}


def check_reading_units(values, pose_format: str, where: str, columns: str) -> None:
    """InputError when every reading of one robot in a file is within
    :data:`MIN_FLANGE_DISTANCE_MM` of its base: positions in metres, not millimetres.

    Parameters
    ----------
    values : array_like, shape (N, n_fields)
        The robot's readings as read (finite), fields in ``pose_format`` order.
    pose_format : str
        ``abb``, ``kuka``, ``ur`` or ``matrix`` (``ur`` is checked per reading already).
    where : str
        The file, for the message (``"shots file 'x.csv'"``).
    columns : str
        The columns' prefix for the message (``"t_"``, ``"v_"``, ``"f_"``).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2 or len(v) == 0 or pose_format not in _POSITION_INDEX:
        return
    index = _POSITION_INDEX[pose_format]
    dist = np.linalg.norm(v[:, list(index)], axis=1)
    names = " ".join(columns + POSE_FORMATS[pose_format][i] for i in index)
    if 0.0 < dist.max() < MIN_FLANGE_DISTANCE_MM:
        raise InputError(f"{where}: every position {names} is within "
                         f"{dist.max():.3g} mm of the robot's base, expected millimetres for "
                         f"pose_format '{pose_format}' (metres by mistake?).")
    # All zero while the orientation changes: the positions are missing (a matrix written
    # column by column has them in a fourth row, which the format does not read). All zero with
    # a constant orientation is left to the motion checks (a controller reporting zeros).
    turning = [k for k in range(v.shape[1]) if k not in index]
    if dist.max() == 0.0 and len(v) >= 2 and np.ptp(v[:, turning], axis=0).max() > 1e-9:
        raise InputError(f"{where}: every position {names} is 0 though the orientation changes, "
                         f"expected the flange positions (mm; for pose_format 'matrix' the top "
                         f"three rows of the 4×4, row by row).")


#: Spread of an angle over a file's ``kuka`` readings above which the robot moved (in radians
#: or degrees alike: a still robot's readings differ by its repeatability, millidegrees).
MOVED_ANGLE_SPREAD = 0.05


def check_kuka_degrees(values, where: str, fields: str) -> None:
    """InputError when every ``kuka`` angle A B C of a file is within ±π although the robot
    moved: radians written where degrees are expected.

    In degrees that would be a robot whose flange stays within π degrees (3°) of the base axes
    in every pose — no calibration run: the target robot turns by tens of degrees. ``values``
    (N, 6) may hold both robots' readings of a shots file (one pose_format, one unit);
    ``fields`` names their columns for the message (``"t_a t_b t_c, v_a v_b v_c"``).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2 or len(v) < 2:
        return
    angles = v[:, 3:6]
    if np.abs(angles).max() <= math.pi and np.ptp(angles, axis=0).max() > MOVED_ANGLE_SPREAD:
        raise InputError(f"{where}: every angle {fields} is within ±π (at most "
                         f"{np.abs(angles).max():.4g}) though the robot moves, expected degrees "
                         f"for pose_format 'kuka' (radians by mistake?).")


def check_joint_degrees(q, swept, where: str) -> None:
    """InputError when every joint reading ``q`` (N, n) of a file is within ±2π although its
    single-joint sweeps move: radians written where degrees are expected.

    ``swept`` (N,) is each row's swept joint (1…n; 0 for a row of general poses, which are not
    checked).  In degrees that would be an arm whose every joint stays within 6.3° of zero while
    its sweeps turn a joint — by tens of degrees in a tracker sweep (a circle fitted to a few
    degrees of arc says nothing about the axis).
    """
    v = np.asarray(q, dtype=np.float64)
    j = np.asarray(swept, dtype=int).reshape(-1)
    rows = j > 0
    if v.ndim != 2 or rows.sum() < 2:
        return
    # the largest turn of a swept joint over the rows that sweep it
    turn = max((float(np.ptp(v[j == k, k - 1])) for k in np.unique(j[rows])
                if 1 <= k <= v.shape[1]), default=0.0)
    if np.abs(v).max() <= 2.0 * math.pi and turn > MOVED_ANGLE_SPREAD:
        raise InputError(f"{where}: every joint reading q1..q{v.shape[1]} is within ±2π (at "
                         f"most {np.abs(v).max():.4g}) though the sweeps turn their joints, "
                         f"expected degrees (radians by mistake?).")
