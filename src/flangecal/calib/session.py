"""The session reader: ``session.yaml`` + ``shots.csv`` (formats.md, ``flangecal.session/1``).

A session names the camera intrinsics, the flange, the robots' pose format, the shots (image +
both robots' flange-pose readings + role) and how the base link ``tbase2vbase`` is obtained
(tracker files, a known matrix, or estimated from the shots). Every path is relative to the
session file. Every problem is reported as one :class:`~flangecal.errors.InputError` sentence
naming the file, the field or CSV line, and what was expected.

Superset of formats.md accepted here (documented in ``docs/calibration.md``):

- ``robots: {target: {noise: {rotation_deg, translation_mm}}, vision: {...}}`` — the 1σ noise of
  each robot's flange-pose reading (repeatability), used by the joint estimate;
- ``tbase2vbase: {matrix: ..., std: {rotation_deg, translation_mm}}`` or ``cov: 6×6`` — the
  uncertainty of a known base link (without it the matrix is held fixed);
- ``pose_format`` defaults to ``abb``; the ``format`` key may be omitted.

Convention
----------
Robot readings are ``tflange2tbase`` (target robot) and ``vflange2vbase`` (vision robot), 4×4 in
mm, as :func:`flangecal.geometry.transforms.transform_from_pose` reads them for the session's
``pose_format``. A covariance is 6×6 over the left perturbation ``[rotation vector (rad),
translation (mm)]`` (conventions.md).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._io import check_known_keys, finite_array, load_yaml, parse_float, read_csv_rows
from ..camera import CameraModel, read_camera
from ..errors import InputError
from ..flange import PRESETS as FLANGE_PRESETS
from ..flange import FlangeModel, read_flange
from ..geometry.transforms import (MATRIX_ORTHONORMAL_TOL, POSE_FORMATS, check_transform,
                                   orthonormalize, pose_fields, rotation_angle_deg,
                                   transform_from_pose)
from ..robots.kinematics import PRESETS as KINEMATICS_PRESETS
from ..robots.readings import MIN_FLANGE_DISTANCE_MM, check_kuka_degrees, check_reading_units

SESSION_FORMAT = "flangecal.session/1"
ROLES = ("calibrate", "validate")
BASE_LINK_MODES = ("tracker", "matrix", "estimate")
#: The keys of ``session.yaml`` (formats.md); any other is an error, since a misspelt optional
#: key (``flang:``, ``pose_fromat:``) would silently take its default (the paper flange, abb).
SESSION_KEYS = ("format", "camera", "flange", "pose_format", "robots", "shots", "tbase2vbase")

#: Default 1σ noise of a robot's flange-pose reading (repeatability of a mid-size industrial arm,
#: e.g. ABB IRB 1400: ±0.05 mm pose repeatability, i.e. about 0.02 mm 1σ, and a few millidegrees).
DEFAULT_READING_NOISE = {"rotation_deg": 0.002, "translation_mm": 0.02}


@dataclass(frozen=True)
class ReadingNoise:
    """1σ noise of one robot's flange-pose reading: rotation (deg) and translation (mm) per axis.

    Convention
    ----------
    Isotropic left perturbation of ``flange2base``: each rotation-vector component has
    ``radians(rotation_deg)`` and each translation component ``translation_mm`` standard deviation.
    """

    rotation_deg: float = DEFAULT_READING_NOISE["rotation_deg"]
    translation_mm: float = DEFAULT_READING_NOISE["translation_mm"]

    def sigma6(self) -> np.ndarray:
        """Per-component 1σ of the 6-vector perturbation ``[rad, rad, rad, mm, mm, mm]``."""
        return np.array([math.radians(self.rotation_deg)] * 3 + [self.translation_mm] * 3)

    def scaled(self, factor: float) -> "ReadingNoise":
        """Both levels multiplied by ``factor``."""
        return ReadingNoise(self.rotation_deg * float(factor), self.translation_mm * float(factor))


@dataclass(frozen=True)
class RobotSpec:
    """One robot of the cell: kinematic model reference (file path or preset, or None) and noise."""

    kinematics: str | None
    noise: ReadingNoise


@dataclass(frozen=True)
class Shot:
    """One image and the two robots' readings when it was taken.

    Parameters
    ----------
    image : str
        The image path as written in ``shots.csv``.
    path : Path
        The resolved image path.
    role : str
        ``"calibrate"`` or ``"validate"``.
    tflange2tbase : ndarray, shape (4, 4)
        Target robot's flange pose in its base (controller reading), mm.
    vflange2vbase : ndarray, shape (4, 4)
        Vision robot's flange pose in its base (controller reading), mm.
    line : int
        Line number in ``shots.csv`` (for messages).
    """

    image: str
    path: Path
    role: str
    tflange2tbase: np.ndarray
    vflange2vbase: np.ndarray
    line: int = 0


@dataclass(frozen=True)
class TrackerSpec:
    """The paper's way to the base link: one tracker file per robot (formats.md)."""

    target: Path
    vision: Path
    smr_in_flange: dict = field(default_factory=dict)  # {"target": (3,)|None, "vision": (3,)|None}


@dataclass(frozen=True)
class BaseLinkSpec:
    """How ``tbase2vbase`` is obtained: ``mode`` is ``tracker``, ``matrix`` or ``estimate``.

    ``matrix`` is the known ``tbase2vbase`` (mode ``matrix``); ``cov`` its optional 6×6
    left-perturbation covariance (None: held fixed); ``tracker`` the tracker files (mode
    ``tracker``).
    """

    mode: str
    matrix: np.ndarray | None = None
    cov: np.ndarray | None = None
    tracker: TrackerSpec | None = None


@dataclass(frozen=True)
class Session:
    """A parsed calibration session (everything validated, paths resolved)."""

    path: Path
    camera: CameraModel
    flange: FlangeModel
    pose_format: str
    robots: dict  # {"target": RobotSpec, "vision": RobotSpec}
    shots: tuple[Shot, ...]
    base_link: BaseLinkSpec
    camera_path: Path | None = None
    flange_source: str = ""

    @property
    def root(self) -> Path:
        return self.path.parent

    def shots_with_role(self, role: str) -> tuple[Shot, ...]:
        return tuple(s for s in self.shots if s.role == role)


# --------------------------------------------------------------------------------------------
def _resolve(root: Path, value: Any, where: str, field_name: str) -> Path:
    if not isinstance(value, (str, os.PathLike)) or not str(value).strip():
        raise InputError(f"{where}: field '{field_name}' must be a file path (relative to the "
                         f"session file).")
    p = Path(os.path.expanduser(str(value)))
    return p if p.is_absolute() else root / p


def _std_to_cov(node: Any, where: str, field_name: str) -> np.ndarray:
    if not isinstance(node, dict) or not {"rotation_deg", "translation_mm"} <= set(node):
        raise InputError(f"{where}: field '{field_name}' must be a mapping {{rotation_deg, "
                         f"translation_mm}} (1σ per axis).")
    r = parse_float(node["rotation_deg"], where, f"{field_name}.rotation_deg")
    t = parse_float(node["translation_mm"], where, f"{field_name}.translation_mm")
    if r < 0 or t < 0:
        raise InputError(f"{where}: field '{field_name}' must hold non-negative 1σ values.")
    return np.diag([math.radians(r) ** 2] * 3 + [t ** 2] * 3)


def _read_noise(node: Any, where: str, field_name: str) -> ReadingNoise:
    if node is None:
        return ReadingNoise()
    if not isinstance(node, dict):
        raise InputError(f"{where}: field '{field_name}' must be a mapping {{rotation_deg, "
                         f"translation_mm}}.")
    unknown = set(node) - {"rotation_deg", "translation_mm"}
    if unknown:
        raise InputError(f"{where}: field '{field_name}' has unknown key '{sorted(unknown)[0]}', "
                         f"expected rotation_deg and translation_mm.")
    vals = {}
    for k, default in DEFAULT_READING_NOISE.items():
        v = parse_float(node.get(k, default), where, f"{field_name}.{k}")
        if v <= 0:
            raise InputError(f"{where}: field '{field_name}.{k}' is {v:g}, expected a positive "
                             f"1σ value.")
        vals[k] = v
    return ReadingNoise(**vals)


def _read_robots(doc: dict, root: Path, where: str) -> dict:
    node = doc.get("robots") or {}
    if not isinstance(node, dict):
        raise InputError(f"{where}: field 'robots' must be a mapping with 'target' and 'vision'.")
    unknown = set(node) - {"target", "vision"}
    if unknown:
        raise InputError(f"{where}: field 'robots' has unknown key '{sorted(unknown)[0]}', "
                         f"expected 'target' and 'vision'.")
    robots = {}
    for name in ("target", "vision"):
        r = node.get(name) or {}
        if not isinstance(r, dict):
            raise InputError(f"{where}: field 'robots.{name}' must be a mapping "
                             f"{{kinematics, noise}}.")
        check_known_keys(r, ("kinematics", "noise"), where, f"robots.{name}")
        kin = r.get("kinematics")
        if kin is not None:
            if not isinstance(kin, str) or not kin.strip():
                raise InputError(f"{where}: field 'robots.{name}.kinematics' must be a file path "
                                 f"or a preset name.")
            candidate = _resolve(root, kin, where, f"robots.{name}.kinematics")
            # A file beside the session wins over a preset of the same name.
            # absolute: a bare "abb_irb1400" beside a session named without a folder would
            # otherwise read as the preset of that name
            kin = str(candidate.resolve()) if candidate.is_file() else kin
            if not candidate.is_file() and kin.lower().endswith((".yaml", ".yml")):
                raise InputError(f"{where}: field 'robots.{name}.kinematics': file '{candidate}' "
                                 f"does not exist.")
            if not candidate.is_file() and kin not in KINEMATICS_PRESETS:
                raise InputError(f"{where}: field 'robots.{name}.kinematics' is '{kin}', neither "
                                 f"a file beside the session nor a preset "
                                 f"({', '.join(KINEMATICS_PRESETS)}).")
        robots[name] = RobotSpec(kin, _read_noise(r.get("noise"), where, f"robots.{name}.noise"))
    return robots


def _read_base_link(doc: dict, root: Path, where: str) -> BaseLinkSpec:
    if "tbase2vbase" not in doc:
        raise InputError(f"{where}: missing field 'tbase2vbase', expected exactly one of "
                         f"'tracker', 'matrix' or 'estimate: true'.")
    node = doc["tbase2vbase"]
    if not isinstance(node, dict):
        raise InputError(f"{where}: field 'tbase2vbase' must be a mapping with exactly one of "
                         f"'tracker', 'matrix' or 'estimate: true'.")
    given = [k for k in BASE_LINK_MODES if k in node and node[k] not in (None, False)]
    if len(given) != 1:
        found = ", ".join(given) if given else "none"
        raise InputError(f"{where}: field 'tbase2vbase' must give exactly one of 'tracker', "
                         f"'matrix' or 'estimate: true', found {found}.")
    mode = given[0]
    unknown = set(node) - set(BASE_LINK_MODES) - {"std", "cov"}
    if unknown:
        raise InputError(f"{where}: field 'tbase2vbase' has unknown key '{sorted(unknown)[0]}'.")
    if node.get("std") is not None and node.get("cov") is not None:
        raise InputError(f"{where}: field 'tbase2vbase' gives both 'std' and 'cov', expected one "
                         f"of them (the covariance, or its 1σ per axis).")
    if mode == "estimate":
        if node["estimate"] is not True:
            raise InputError(f"{where}: field 'tbase2vbase.estimate' is {node['estimate']!r}, "
                             f"expected true.")
        return BaseLinkSpec("estimate")
    if mode == "matrix":
        M = finite_array(node["matrix"], where, "tbase2vbase.matrix", (4, 4))
        try:
            M = check_transform(M, "tbase2vbase.matrix", tol=MATRIX_ORTHONORMAL_TOL)
        except InputError as exc:
            raise InputError(f"{where}: field {exc}") from None
        M = M.copy()
        M[:3, :3] = orthonormalize(M[:3, :3])  # printed decimals: the nearest rotation
        # Two robot bases are never within 10 mm of each other; an exact identity is the one
        # legitimate small value (both robots reporting in one shared world frame).
        distance = float(np.linalg.norm(M[:3, 3]))
        if 0.0 < distance < MIN_FLANGE_DISTANCE_MM and rotation_angle_deg(M, np.eye(4)) > 1.0:
            raise InputError(f"{where}: field 'tbase2vbase.matrix' puts the two robot bases "
                             f"{distance:.3g} mm apart, expected millimetres (metres by mistake?).")
        cov = None
        if node.get("cov") is not None:
            cov = finite_array(node["cov"], where, "tbase2vbase.cov", (6, 6))
            scale = max(float(np.abs(cov).max()), 1e-300)
            if np.abs(cov - cov.T).max() > 1e-9 * scale or \
                    np.linalg.eigvalsh(0.5 * (cov + cov.T)).min() < -1e-12 * scale:
                raise InputError(f"{where}: field 'tbase2vbase.cov' must be a symmetric positive "
                                 f"semi-definite 6×6 matrix ([rad, mm] left perturbation).")
        elif node.get("std") is not None:
            cov = _std_to_cov(node["std"], where, "tbase2vbase.std")
        return BaseLinkSpec("matrix", matrix=M, cov=cov)
    # tracker
    tr = node["tracker"]
    if not isinstance(tr, dict) or "target" not in tr or "vision" not in tr:
        raise InputError(f"{where}: field 'tbase2vbase.tracker' must be a mapping with 'target' "
                         f"and 'vision' tracker files.")
    check_known_keys(tr, ("target", "vision", "smr_in_flange"), where, "tbase2vbase.tracker")
    paths = {}
    for name in ("target", "vision"):
        p = _resolve(root, tr[name], where, f"tbase2vbase.tracker.{name}")
        if not p.exists():
            raise InputError(f"{where}: field 'tbase2vbase.tracker.{name}': tracker file '{p}' "
                             f"does not exist.")
        paths[name] = p
    smr_node = tr.get("smr_in_flange")
    smr: dict = {"target": None, "vision": None}
    if isinstance(smr_node, dict):
        unknown = set(smr_node) - {"target", "vision"}
        if unknown:
            raise InputError(f"{where}: field 'tbase2vbase.tracker.smr_in_flange' has unknown "
                             f"key '{sorted(unknown)[0]}', expected 'target' and 'vision'.")
        for name in ("target", "vision"):
            if smr_node.get(name) is not None:
                smr[name] = finite_array(smr_node[name], where,
                                         f"tbase2vbase.tracker.smr_in_flange.{name}", (3,))
    elif smr_node is not None:
        v = finite_array(smr_node, where, "tbase2vbase.tracker.smr_in_flange", (3,))
        smr = {"target": v, "vision": v.copy()}
    return BaseLinkSpec("tracker", tracker=TrackerSpec(paths["target"], paths["vision"], smr))


def _image_path(image: str, root: Path, csv_dir: Path) -> Path:
    """The file an image cell names: relative to the session file (formats.md) or, accepted too,
    to the CSV's own folder; a Windows path (``images\\shot_01.png``, from a CSV written there)
    is tried with ``/`` when it does not exist as written."""
    candidates = [image]
    if "\\" in image:
        candidates.append(image.replace("\\", "/"))
    for name in candidates:
        p = Path(name)
        if p.is_absolute():
            if p.exists():
                return p
            continue
        for base in (root, csv_dir):
            if (base / p).exists():
                return base / p
    p = Path(image)
    return p if p.is_absolute() else root / p


def read_shots(path: str | os.PathLike, pose_format: str) -> tuple[Shot, ...]:
    """Read ``shots.csv``: ``image``, optional ``role``, ``t_*`` and ``v_*`` pose columns.

    Parameters
    ----------
    path : str or PathLike
        The CSV file; relative image paths in it are resolved against its folder.
    pose_format : str
        One of ``abb``, ``kuka``, ``ur``, ``matrix`` (formats.md).

    Returns
    -------
    tuple of Shot
    """
    p = Path(path)
    pose_format = pose_format.lower() if isinstance(pose_format, str) else pose_format
    pose_fields(pose_format)  # an unknown format: one sentence
    return _read_shots(p, pose_format, p.parent)


def _read_shots(path: Path, pose_format: str, root: Path) -> tuple[Shot, ...]:
    fields = POSE_FORMATS[pose_format]
    header, rows = read_csv_rows(path, "shots")
    where = f"shots file '{path}'"
    need = ["image"] + [f"{p}_{f}" for p in ("t", "v") for f in fields]
    for col in need:
        if col not in header:
            raise InputError(f"{where}: missing column '{col}' (pose_format '{pose_format}' needs "
                             f"image, t_{' t_'.join(fields)}, v_{' v_'.join(fields)}).")
    if not rows:
        raise InputError(f"{where}: no shots, expected at least one row after the header.")
    shots = []
    seen: dict[str, int] = {}
    readings: dict[str, list] = {"t": [], "v": []}
    for lineno, row in rows:
        lw = f"{where} line {lineno}"
        image = row["image"]
        if not image:
            raise InputError(f"{lw}: field 'image' is empty, expected an image path.")
        role_text = row.get("role", "") or "calibrate"
        role = role_text.lower()
        if role not in ROLES:
            raise InputError(f"{lw}: role is '{role_text}', expected 'calibrate' or 'validate'.")
        img_path = _image_path(image, root, path.parent)
        if img_path.is_dir():
            raise InputError(f"{lw}: image '{img_path}' is a directory, expected an image file.")
        if not img_path.is_file():
            raise InputError(f"{lw}: image file '{img_path}' does not exist.")
        # one file however it is spelt (./images/a.png, images/a.png, an absolute path, a link)
        key = str(img_path.resolve())
        if key in seen:
            raise InputError(f"{lw}: image '{image}' is listed twice (first at line "
                             f"{seen[key]}), expected one row per image.")
        seen[key] = lineno
        poses = {}
        for prefix in ("t", "v"):
            values = [parse_float(row[f"{prefix}_{f}"], lw, f"{prefix}_{f}") for f in fields]
            readings[prefix].append(values)
            robot = "target" if prefix == "t" else "vision"
            poses[prefix] = transform_from_pose(values, pose_format,
                                                where=f"{lw} ({robot} robot reading {prefix}_*)")
        shots.append(Shot(image, img_path, role, poses["t"], poses["v"], lineno))
    for prefix in ("t", "v"):
        check_reading_units(readings[prefix], pose_format, where, f"{prefix}_")
    if pose_format == "kuka":
        check_kuka_degrees(readings["t"] + readings["v"], where, "t_a t_b t_c, v_a v_b v_c")
    return tuple(shots)


def read_session(path: str | os.PathLike) -> Session:
    """Read and validate a ``session.yaml`` (formats.md) and everything it names.

    Parameters
    ----------
    path : str or PathLike
        The session file. Camera, flange, shots, tracker and kinematics paths in it are relative to
        its folder; the flange may be a preset name (``paper``), the kinematics a preset name.

    Returns
    -------
    Session

    Raises
    ------
    InputError
        One sentence naming the file, the field or CSV line and what was expected: missing file,
        malformed YAML/CSV, unknown ``pose_format`` or role, a NaN, a non-unit quaternion, a missing
        image, zero or two ways to obtain ``tbase2vbase``, ...
    """
    spath = Path(path)
    doc = load_yaml(spath, "session")
    where = f"session file '{spath}'"
    root = spath.parent
    check_known_keys(doc, SESSION_KEYS, where)
    fmt = doc.get("format", SESSION_FORMAT)
    if fmt != SESSION_FORMAT:
        raise InputError(f"{where}: format is '{fmt}', expected '{SESSION_FORMAT}'.")
    for key in ("camera", "shots"):
        if key not in doc:
            raise InputError(f"{where}: missing field '{key}' (a file path relative to the session "
                             f"file).")
    pose_format = doc.get("pose_format", "abb")
    pose_format = pose_format.lower() if isinstance(pose_format, str) else pose_format
    if pose_format not in POSE_FORMATS:
        raise InputError(f"{where}: field 'pose_format' is '{pose_format}', expected one of "
                         f"{', '.join(POSE_FORMATS)}.")
    cam_path = _resolve(root, doc["camera"], where, "camera")
    if not cam_path.exists():
        raise InputError(f"{where}: field 'camera': camera file '{cam_path}' does not exist.")
    camera = read_camera(cam_path)
    flange_ref = doc.get("flange", "paper")
    if not isinstance(flange_ref, str) or not flange_ref.strip():
        raise InputError(f"{where}: field 'flange' must be a flange YAML file or a preset name "
                         f"({', '.join(FLANGE_PRESETS)}).")
    flange_path = _resolve(root, flange_ref, where, "flange")
    # a file beside the session wins over a preset of the same name; the preset itself is not
    # looked up as a path again (that would be relative to the working directory)
    if flange_path.is_file():
        flange = read_flange(flange_path)
        flange_source = str(flange_path)
    elif flange_ref in FLANGE_PRESETS:
        flange = FLANGE_PRESETS[flange_ref]()
        flange_source = flange_ref
    else:
        raise InputError(f"{where}: field 'flange': '{flange_ref}' is neither a file beside the "
                         f"session nor a preset ({', '.join(FLANGE_PRESETS)}).")
    robots = _read_robots(doc, root, where)
    base_link = _read_base_link(doc, root, where)
    shots_path = _resolve(root, doc["shots"], where, "shots")
    if not shots_path.exists():
        raise InputError(f"{where}: field 'shots': shots file '{shots_path}' does not exist.")
    # formats.md: every path in the session is relative to the session file, image paths included.
    shots = _read_shots(shots_path, pose_format, root)
    if not any(s.role == "calibrate" for s in shots):
        raise InputError(f"shots file '{shots_path}': no shot has role 'calibrate', expected at "
                         f"least one.")
    return Session(spath, camera, flange, pose_format, robots, shots, base_link,
                   camera_path=cam_path, flange_source=flange_source)
