"""Laser-tracker files (formats.md "Tracker file"): reader, per-sweep grouping, writer.

Convention
----------
One row per SMR measurement: ``sweep`` (label of one motion), ``joint`` (1–6 = the joint that
moved; empty or 0 = a general pose), ``x y z`` (SMR centre in the **tracker** frame, mm), then the
robot's reading: ``q1 … qn`` (joint readings, degrees) and/or the flange pose reading
``f_<field>`` in a robot pose format (``flange2base``; e.g. ``f_x … f_q4`` for ``abb``).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import numpy as np

from .._io import parse_float, read_csv_rows, write_csv
from ..errors import InputError
from ..geometry.transforms import pose_fields, pose_from_transform, transform_from_pose
from ..robots.readings import (MIN_FLANGE_DISTANCE_MM, check_joint_degrees,
                               check_kuka_degrees, check_reading_units)

WHAT = "tracker"


@dataclass(frozen=True, eq=False)
class TrackerData:
    """Measurements of one robot's SMR by a laser tracker.

    Attributes
    ----------
    points : ndarray, shape (N, 3)
        SMR centres in the tracker frame (mm).
    sweep : tuple of str, length N
        Sweep label of each row.
    joint : ndarray of int, shape (N,)
        Joint moved in the row's sweep (0 = general pose).
    q : ndarray, shape (N, n) or None
        Joint readings (degrees).
    flange2base : ndarray, shape (N, 4, 4) or None
        Flange pose readings (mm).
    lines : ndarray of int, shape (N,)
        1-based line numbers in the source file (0 for simulated rows).
    source : str
        The file name (or a description) for messages.
    """

    points: np.ndarray
    sweep: tuple
    joint: np.ndarray
    q: np.ndarray | None = None
    flange2base: np.ndarray | None = None
    lines: np.ndarray | None = None
    source: str = "tracker data"

    def __post_init__(self) -> None:
        N = len(self.points)
        object.__setattr__(self, "points", np.asarray(self.points, np.float64).reshape(N, 3))
        object.__setattr__(self, "joint", np.asarray(self.joint, int).reshape(N))
        object.__setattr__(self, "sweep", tuple(str(s) for s in self.sweep))
        if self.lines is None:
            object.__setattr__(self, "lines", np.zeros(N, int))
        if len(self.sweep) != N:
            raise InputError(f"{self.source}: {len(self.sweep)} sweep labels for {N} points.")
        if self.q is None and self.flange2base is None:
            raise InputError(f"{self.source}: needs joint readings q1..q6 or flange pose "
                             f"readings f_* for every point.")

    def __len__(self) -> int:
        return len(self.points)

    def sweeps(self) -> list[tuple[str, int, np.ndarray]]:
        """``(label, joint, row indices)`` per sweep, in order of first appearance."""
        order: dict[str, list[int]] = {}
        for i, s in enumerate(self.sweep):
            order.setdefault(s, []).append(i)
        return [(s, int(self.joint[idx[0]]), np.asarray(idx)) for s, idx in order.items()]

    def subset(self, index) -> "TrackerData":
        idx = np.asarray(index)
        return TrackerData(self.points[idx], tuple(np.asarray(self.sweep, object)[idx]),
                           self.joint[idx], None if self.q is None else self.q[idx],
                           None if self.flange2base is None else self.flange2base[idx],
                           self.lines[idx], self.source)


_Q_RE = re.compile(r"^q(\d+)$")


def read_tracker(path: str | os.PathLike, pose_format: str = "abb") -> TrackerData:
    """Read a tracker CSV (formats.md); every problem is one sentence naming file, line and field.

    Parameters
    ----------
    path : path-like
    pose_format : str
        Format of the optional ``f_`` columns (``abb``, ``kuka``, ``ur``, ``matrix``).

    Returns
    -------
    TrackerData
    """
    fields = pose_fields(pose_format)
    header, rows = read_csv_rows(path, WHAT)
    where0 = f"tracker file '{path}'"
    for col in ("sweep", "x", "y", "z"):
        if col not in header:
            raise InputError(f"{where0}: the header has no column '{col}'; expected sweep, joint, "
                             f"x, y, z and q1..q6 and/or f_ pose columns.")
    q_cols = sorted((int(m.group(1)), h) for h in header if (m := _Q_RE.match(h)))
    if q_cols:
        numbers = [k for k, _ in q_cols]
        if numbers != list(range(1, len(numbers) + 1)):
            raise InputError(f"{where0}: joint columns {', '.join(h for _, h in q_cols)} are not "
                             f"q1..q{len(numbers)} without gaps.")
    f_cols = [f"f_{f}" for f in fields]
    f_present = [c for c in f_cols if c in header]
    if f_present and len(f_present) != len(f_cols):
        missing = [c for c in f_cols if c not in header]
        raise InputError(f"{where0}: flange pose columns for pose_format '{pose_format}' are "
                         f"incomplete, missing {', '.join(missing)}.")
    other_f = [h for h in header if h.startswith("f_") and h not in f_cols]
    if other_f and not f_present:
        raise InputError(f"{where0}: column '{other_f[0]}' is not a field of pose_format "
                         f"'{pose_format}' (expected {', '.join(f_cols)}).")
    if not q_cols and not f_present:
        raise InputError(f"{where0}: no robot readings; expected columns q1..q6 and/or "
                         f"{', '.join(f_cols)}.")
    if not rows:
        raise InputError(f"{where0}: the file has a header but no measurement rows.")

    N = len(rows)
    points = np.empty((N, 3))
    joint = np.zeros(N, int)
    sweeps = []
    q = np.empty((N, len(q_cols))) if q_cols else None
    f2b = np.empty((N, 4, 4)) if f_present else None
    lines = np.empty(N, int)
    f_values: list = []
    for k, (lineno, row) in enumerate(rows):
        where = f"{where0} line {lineno}"
        lines[k] = lineno
        label = row["sweep"]
        if not label:
            raise InputError(f"{where}: field 'sweep' is empty, expected a sweep label.")
        sweeps.append(label)
        jtext = row.get("joint", "")
        if jtext not in ("", None):
            jv = parse_float(jtext, where, "joint")
            if jv != int(jv) or not 0 <= jv <= max(6, len(q_cols)):
                raise InputError(f"{where}: field 'joint' is '{jtext}', expected an integer 1–6 "
                                 f"(or 0 / empty for a general pose).")
            joint[k] = int(jv)
        points[k] = [parse_float(row[c], where, c) for c in ("x", "y", "z")]
        if q is not None:
            q[k] = [parse_float(row[h], where, h) for _, h in q_cols]
        if f2b is not None:
            vals = [parse_float(row[c], where, c) for c in f_cols]
            f_values.append(vals)
            f2b[k] = transform_from_pose(vals, pose_format, where)
    # one joint per sweep
    first: dict[str, tuple[int, int]] = {}
    for k, label in enumerate(sweeps):
        if label not in first:
            first[label] = (joint[k], lines[k])
        elif joint[k] != first[label][0]:
            raise InputError(f"{where0} line {lines[k]}: field 'joint' is {joint[k]} but sweep "
                             f"'{label}' started with joint {first[label][0]} (line "
                             f"{first[label][1]}); one sweep moves one joint.")
    # units, over the whole file: an SMR is never within 10 mm of the tracker's origin (inside
    # its head) at every measurement, nor a flange of its base
    reach = float(np.linalg.norm(points, axis=1).max())
    if 0.0 < reach < MIN_FLANGE_DISTANCE_MM:
        raise InputError(f"{where0}: every SMR position x y z is within {reach:.3g} mm of the "
                         f"tracker's origin, expected millimetres (metres by mistake?).")
    if q is not None:
        check_joint_degrees(q, joint, where0)
    if f2b is not None:
        check_reading_units(f_values, pose_format, where0, "f_")
        if pose_format == "kuka":
            check_kuka_degrees(f_values, where0, "f_a f_b f_c")
    return TrackerData(points, tuple(sweeps), joint, q, f2b, lines, where0)


def write_tracker(path: str | os.PathLike, data: TrackerData, pose_format: str = "abb",
                  include_q: bool = True, include_flange: bool = True) -> None:
    """Write ``data`` as a tracker CSV (atomic). Either reading kind may be left out."""
    fields = pose_fields(pose_format)
    include_q = include_q and data.q is not None
    include_flange = include_flange and data.flange2base is not None
    if not include_q and not include_flange:
        raise InputError("write_tracker: nothing to write for the robot reading; keep q or f_.")
    header = ["sweep", "joint", "x", "y", "z"]
    if include_q:
        header += [f"q{k + 1}" for k in range(data.q.shape[1])]
    if include_flange:
        header += [f"f_{f}" for f in fields]
    rows = []
    for i in range(len(data)):
        row: list = [data.sweep[i], int(data.joint[i])]
        row += [f"{v:.6f}" for v in data.points[i]]
        if include_q:
            row += [f"{v:.6f}" for v in data.q[i]]
        if include_flange:
            row += [f"{v:.9g}" for v in pose_from_transform(data.flange2base[i], pose_format)]
        rows.append(row)
    write_csv(path, header, rows)
