"""Write a simulated cell as a complete session folder, in exactly the formats of formats.md.

The folder is what a user would bring from a real cell, plus the ground truth::

    DIR/
      session.yaml           flangecal.session/1
      shots.csv              image, role, t_* and v_* readings in the chosen pose format
      images/shot_01.png ... rendered 8-bit images (calibrate), images/check_06.png ... (validate)
      camera.yaml            OpenCV FileStorage intrinsics
      flange.yaml            flange geometry
      abb_irb1400.yaml       kinematic model of both robots (the preset, written out)
      tracker_target.csv     laser-tracker sweeps with q1..q6 and f_* readings (always written;
      tracker_vision.csv     session.yaml names them when the base link comes from the tracker)
      truth.json             everything the simulation knows (flangecal.truth/1)

Convention
----------
Readings are the controllers' ``tflange2tbase`` / ``vflange2vbase`` in the session's
``pose_format`` (formats.md); truth.json holds 4×4 matrices in mm (``a2b`` naming) and joint
values in degrees.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np
import yaml

from .._io import (OutputFolder, atomic_write_bytes, atomic_write_text, check_writable_dir,
                   dumps_json, write_csv)
from ..errors import InputError
from ..geometry.transforms import pose_fields, pose_from_transform
from .cell import SimulatedCell

log = logging.getLogger(__name__)

SESSION_FILE = "session.yaml"
TRUTH_FILE = "truth.json"


def _fmt(v: float) -> str:
    return f"{float(v):.12g}"


def check_output_dir(out_dir: str | os.PathLike, force: bool) -> Path:
    """The output folder, refusing a non-empty one unless ``force`` (InputError)."""
    # Refused here, before any rendering, rather than half-way through writing.
    out = check_writable_dir(out_dir, "output")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise InputError(f"output directory '{out}' is not empty; choose another one or pass "
                         f"--force to overwrite its files.")
    return out


#: 1σ per axis of the "known" base link written for ``base_link="matrix"`` (an earlier survey).
KNOWN_BASE_LINK_STD = {"rotation_deg": 0.005, "translation_mm": 0.05}
BASE_LINK_MODES = ("tracker", "matrix", "estimate")


def known_base_link(cell: SimulatedCell, rng: np.random.Generator) -> np.ndarray:
    """The true ``tbase2vbase`` with the error of an earlier survey (:data:`KNOWN_BASE_LINK_STD`,
    left perturbation)."""
    from ..geometry.transforms import exp_pose

    s = KNOWN_BASE_LINK_STD
    delta = np.concatenate([rng.normal(scale=np.radians(s["rotation_deg"]), size=3),
                            rng.normal(scale=s["translation_mm"], size=3)])
    return exp_pose(delta) @ cell.tbase2vbase


def session_yaml_text(cell: SimulatedCell, pose_format: str, kinematics_file: str,
                      base_link: str, known_tbase2vbase=None) -> str:
    """The ``session.yaml`` of a simulated cell (paths relative to the session folder).

    ``base_link`` is ``tracker`` (the two tracker files), ``matrix`` (``known_tbase2vbase`` with
    its 1σ) or ``estimate`` (tracker-free).
    """
    noise = {"rotation_deg": float(cell.noise.pose_rot_deg),
             "translation_mm": float(cell.noise.pose_trans_mm)}
    doc = {
        "format": "flangecal.session/1",
        "camera": "camera.yaml",
        "flange": "flange.yaml",
        "pose_format": pose_format,
        "robots": {"target": {"kinematics": kinematics_file, "noise": dict(noise)},
                   "vision": {"kinematics": kinematics_file, "noise": dict(noise)}},
        "shots": "shots.csv",
    }
    if base_link == "tracker":
        doc["tbase2vbase"] = {"tracker": {"target": "tracker_target.csv",
                                          "vision": "tracker_vision.csv",
                                          "smr_in_flange": None}}
    elif base_link == "matrix":
        doc["tbase2vbase"] = {"matrix": [[float(v) for v in row] for row in known_tbase2vbase],
                              "std": dict(KNOWN_BASE_LINK_STD)}
    else:
        doc["tbase2vbase"] = {"estimate": True}
    header = (f"# Simulated {cell.preset} cell written by flangecal simulate"
              + (f" (seed {cell.seed})" if cell.seed is not None else "") + ".\n"
              "# robots.*.noise: 1σ of the flange-pose readings (the simulated level).\n")
    return header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120)


def shots_csv_rows(cell: SimulatedCell, pose_format: str) -> tuple[list[str], list[list[str]]]:
    """Header and rows of ``shots.csv`` (readings, not the truth)."""
    fields = pose_fields(pose_format)
    header = ["image", "role"] + [f"t_{f}" for f in fields] + [f"v_{f}" for f in fields]
    rows = []
    for s in cell.shots:
        t = pose_from_transform(s.tflange2tbase_reading, pose_format)
        v = pose_from_transform(s.vflange2vbase_reading, pose_format)
        rows.append([s.name, s.role] + [_fmt(x) for x in t] + [_fmt(x) for x in v])
    return header, rows


def write_session(cell: SimulatedCell, out_dir: str | os.PathLike, pose_format: str = "abb",
                  force: bool = False, base_link: str | None = None,
                  rng: np.random.Generator | None = None) -> dict[str, Path]:
    """Write ``cell`` as a session folder, all or nothing (:class:`~flangecal._io.OutputFolder`:
    a failure leaves no new folder, and an existing one as it was).

    Parameters
    ----------
    cell : SimulatedCell
        A cell simulated with ``render=True`` (its shots carry images).
    out_dir : path
        Target folder; created if missing (with its missing parents, removed again on a
        failure). A non-empty folder is refused unless ``force``.
    pose_format : {"abb", "kuka", "ur", "matrix"}
        How the readings are written in ``shots.csv`` and the tracker files.
    force : bool
        Overwrite the files of a non-empty folder.
    base_link : {"tracker", "matrix", "estimate"}, optional
        How the session obtains ``tbase2vbase`` (formats.md): the tracker files (default for a
        tracker preset), a known matrix — the truth with the error of an earlier survey, written
        with its 1σ (:data:`KNOWN_BASE_LINK_STD`) — or estimated from the shots (default for the
        ``free`` preset). The tracker files are written in every case.
    rng : numpy.random.Generator, optional
        Draws the known matrix's error (``base_link="matrix"``); default seeded from the cell.

    Returns
    -------
    dict
        ``{"session", "shots", "camera", "flange", "kinematics", "truth", "images": [...],
        "tracker_target", "tracker_vision"}`` → paths (tracker entries only with a tracker).
    """
    pose_fields(pose_format)  # validates the name
    base_link = base_link or ("estimate" if cell.estimate_tbase2vbase else "tracker")
    if base_link not in BASE_LINK_MODES:
        raise InputError(f"write_session: base_link '{base_link}' is unknown, expected one of "
                         f"{', '.join(BASE_LINK_MODES)}.")
    if any(s.image is None for s in cell.shots):
        raise InputError("write_session: the cell was simulated without images (render=False).")
    out = check_output_dir(out_dir, force)
    # all or nothing: a failure (a full disk) leaves no folder, or the earlier files as they were
    with OutputFolder(out, "output") as staged:
        paths = _write_session_files(cell, staged.path, pose_format, base_link, rng)
        staged.commit()
    log.debug("wrote session %s (%d shots)", out, len(cell.shots))
    return {k: [out / p for p in v] if k == "images" else out / v for k, v in paths.items()}


def _write_session_files(cell: SimulatedCell, root: Path, pose_format: str, base_link: str,
                         rng: np.random.Generator | None) -> dict:
    """Write the files of :func:`write_session` into the folder ``root``; their paths relative
    to it, in the layout of write_session's result."""
    paths: dict = {"images": []}

    for s in cell.shots:
        ok, png = cv2.imencode(".png", s.image)
        if not ok:  # pragma: no cover - OpenCV always encodes uint8 images
            raise RuntimeError(f"PNG encoding of {s.name} failed")
        atomic_write_bytes(root / s.name, png.tobytes())
        paths["images"].append(Path(s.name))

    header, rows = shots_csv_rows(cell, pose_format)
    paths["shots"] = Path("shots.csv")
    write_csv(root / paths["shots"], header, rows)

    paths["camera"] = Path("camera.yaml")
    atomic_write_text(root / paths["camera"], cell.camera.to_opencv_yaml())
    paths["flange"] = Path("flange.yaml")
    atomic_write_text(root / paths["flange"], cell.flange.to_yaml())
    kin_file = f"{cell.kinematics_name}.yaml"
    paths["kinematics"] = Path(kin_file)
    atomic_write_text(root / kin_file,
                      f"# kinematic model of both simulated robots ({cell.kinematics_name})\n"
                      + yaml.safe_dump(cell.kinematics.to_dict(), sort_keys=False))

    if cell.tracker_target is not None:
        from .tracker import write_tracker_csv

        for robot, data in (("target", cell.tracker_target), ("vision", cell.tracker_vision)):
            paths[f"tracker_{robot}"] = Path(f"tracker_{robot}.csv")
            write_tracker_csv(root / paths[f"tracker_{robot}"], data, pose_format)
    elif base_link == "tracker":
        raise InputError("write_session: base_link 'tracker' needs the cell's tracker sweeps.")
    known = None
    if base_link == "matrix":
        rng = rng if rng is not None else np.random.default_rng(
            [cell.seed if cell.seed is not None else 0, 7])
        known = known_base_link(cell, rng)

    paths["session"] = Path(SESSION_FILE)
    atomic_write_text(root / SESSION_FILE,
                      session_yaml_text(cell, pose_format, kin_file, base_link, known))
    truth = cell.truth()
    truth["pose_format"] = pose_format
    truth["base_link"] = base_link
    if known is not None:
        truth["tbase2vbase_given"] = known
        truth["tbase2vbase_given_std"] = dict(KNOWN_BASE_LINK_STD)
    paths["truth"] = Path(TRUTH_FILE)
    atomic_write_text(root / TRUTH_FILE, dumps_json(truth))
    return paths


def read_truth(path: str | os.PathLike) -> dict:
    """truth.json back as a dict with the matrices as float64 arrays."""
    import json

    from .._io import read_text

    doc = json.loads(read_text(path, "truth"))
    for key in ("cam2vflange", "tbase2vbase", "tbase2tracker", "vbase2tracker"):
        if doc.get(key) is not None:
            doc[key] = np.asarray(doc[key], dtype=np.float64)
    return doc
