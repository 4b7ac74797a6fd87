"""Write a simulated cell as a complete session folder, in exactly the formats of formats.md.

The folder is what a user would bring from a real cell, plus the ground truth::

    DIR/
      session.yaml           flangecal.session/1
      shots.csv              image, role, t_* and v_* readings in the chosen pose format
      images/shot_01.png ... rendered 8-bit images (calibrate), images/check_06.png ... (validate)
      camera.yaml            OpenCV FileStorage intrinsics
      flange.yaml            flange geometry
      abb_irb1400.yaml       kinematic model of both robots (the preset, written out)
      tracker_target.csv     laser-tracker sweeps with q1..q6 and f_* readings (tracker presets)
      tracker_vision.csv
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

from .._io import atomic_write_bytes, atomic_write_text, dumps_json, write_csv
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
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output '{out}' exists and is not a directory.")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise InputError(f"output directory '{out}' is not empty; choose another one or pass "
                         f"--force to overwrite its files.")
    return out


def session_yaml_text(cell: SimulatedCell, pose_format: str, kinematics_file: str,
                      with_tracker: bool) -> str:
    """The ``session.yaml`` of a simulated cell (paths relative to the session folder)."""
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
    if with_tracker:
        doc["tbase2vbase"] = {"tracker": {"target": "tracker_target.csv",
                                          "vision": "tracker_vision.csv",
                                          "smr_in_flange": None}}
    else:
        doc["tbase2vbase"] = {"estimate": True}
    header = (f"# Simulated {cell.preset} cell written by flangecal simulate"
              + (f" (seed {cell.seed})" if cell.seed is not None else "") + ".\n"
              "# robots.*.noise: 1σ of the flange-pose readings (the simulated level).\n")
    return header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=False)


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
                  force: bool = False) -> dict[str, Path]:
    """Write ``cell`` as a session folder (every file written atomically).

    Parameters
    ----------
    cell : SimulatedCell
        A cell simulated with ``render=True`` (its shots carry images).
    out_dir : path
        Target folder; created if missing. A non-empty folder is refused unless ``force``.
    pose_format : {"abb", "kuka", "ur", "matrix"}
        How the readings are written in ``shots.csv`` and the tracker files.
    force : bool
        Overwrite the files of a non-empty folder.

    Returns
    -------
    dict
        ``{"session", "shots", "camera", "flange", "kinematics", "truth", "images": [...],
        "tracker_target", "tracker_vision"}`` → paths (tracker entries only with a tracker).
    """
    pose_fields(pose_format)  # validates the name
    if any(s.image is None for s in cell.shots):
        raise InputError("write_session: the cell was simulated without images (render=False).")
    out = check_output_dir(out_dir, force)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict = {"images": []}

    for s in cell.shots:
        ok, png = cv2.imencode(".png", s.image)
        if not ok:  # pragma: no cover - OpenCV always encodes uint8 images
            raise RuntimeError(f"PNG encoding of {s.name} failed")
        p = out / s.name
        atomic_write_bytes(p, png.tobytes())
        paths["images"].append(p)

    header, rows = shots_csv_rows(cell, pose_format)
    paths["shots"] = out / "shots.csv"
    write_csv(paths["shots"], header, rows)

    paths["camera"] = out / "camera.yaml"
    atomic_write_text(paths["camera"], cell.camera.to_opencv_yaml())
    paths["flange"] = out / "flange.yaml"
    atomic_write_text(paths["flange"], cell.flange.to_yaml())
    kin_file = f"{cell.kinematics_name}.yaml"
    paths["kinematics"] = out / kin_file
    atomic_write_text(paths["kinematics"],
                      f"# kinematic model of both simulated robots ({cell.kinematics_name})\n"
                      + yaml.safe_dump(cell.kinematics.to_dict(), sort_keys=False))

    with_tracker = cell.tracker_target is not None and not cell.estimate_tbase2vbase
    if with_tracker:
        from .tracker import write_tracker_csv

        for robot, data in (("target", cell.tracker_target), ("vision", cell.tracker_vision)):
            p = out / f"tracker_{robot}.csv"
            write_tracker_csv(p, data, pose_format)
            paths[f"tracker_{robot}"] = p

    paths["session"] = out / SESSION_FILE
    atomic_write_text(paths["session"], session_yaml_text(cell, pose_format, kin_file, with_tracker))
    truth = cell.truth()
    truth["pose_format"] = pose_format
    paths["truth"] = out / TRUTH_FILE
    atomic_write_text(paths["truth"], dumps_json(truth))
    log.debug("wrote session %s (%d shots)", out, len(cell.shots))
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
