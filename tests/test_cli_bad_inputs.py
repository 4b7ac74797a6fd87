"""Bad input through every subcommand of ``flangecal.cli.main``: one sentence, non-zero exit.

The project brief: a missing file, a malformed YAML/CSV, a NaN, a non-unit quaternion, an image
with no flange, degenerate motion gets one clear sentence (file, field, what was expected) and a
non-zero exit status — never a traceback, never a silent identity matrix, never a half-written
output. Each case below corrupts a copy of one good simulated session (built once per module)
and checks, through the CLI entry point in-process:

- ``main`` returns (no exception escapes: that would be a traceback) a non-zero status, the
  documented one (2 input, 3 detection, 4 degenerate data; ``pose``: any non-zero status for
  failed images);
- stderr — Python's and the descriptor C code (OpenCV) writes to — holds exactly one line,
  ``flangecal <command>: ...``, one sentence ending in a full stop, naming the file and the
  field / line / option and what was expected;
- stdout is empty (no result, no half-printed summary; so no silent identity matrix either), or
  for ``pose --json`` one document reporting the failed image with ``ok: false`` and no matrix;
- no output (``--out``, ``--overlay``) exists afterwards, not even a temporary file beside it.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
import yaml

from flangecal.cli import main
from flangecal.geometry.transforms import (POSE_FORMATS, matrix_from_quaternion,
                                          pose_from_transform, quaternion_from_matrix,
                                          transform_from_pose)


# ---------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    code: int
    out: str
    err: str
    exception: BaseException | None = None


def run_cli(argv: list[str]) -> Outcome:
    """``flangecal.cli.main(argv)`` with stdout/stderr captured; an escaping exception is kept."""
    out, err = io.StringIO(), io.StringIO()
    exc = None
    # Log records reach stderr as in a real run (main's basicConfig: INFO and up, on stderr).
    root = logging.getLogger()
    handler = logging.StreamHandler(err)
    handler.setLevel(logging.INFO)
    level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in argv])
            except SystemExit as e:  # argparse
                code = e.code if isinstance(e.code, int) else 1
            except Exception as e:  # noqa: BLE001 - a traceback in a real run
                code, exc = -1, e
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
    return Outcome(code, out.getvalue(), err.getvalue(), exc)


@dataclass
class Case:
    """One corruption: ``build(d)`` edits the session copy ``d`` and returns the argv."""

    id: str
    build: Callable[[Path], list]
    code: int | None  # None: any non-zero status
    must: tuple = ()  # substrings the message must contain (file name, field, expectation)
    outputs: tuple = ("result", "ov", "sim_out", "demo_out")  # must not exist afterwards
    json_out: bool = True  # stdout must be empty or one JSON document
    extra: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# Editing helpers (all on the copy ``d`` of the good session).
class _PlainLoader(yaml.SafeLoader):
    """SafeLoader reading OpenCV's ``!!opencv-matrix`` as a plain mapping."""


_PlainLoader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                             lambda ld, node: ld.construct_mapping(node, deep=True))


def _yaml_edit(d: Path, name: str, fn: Callable[[dict], object]) -> None:
    p = d / name
    text = p.read_text()
    if text.startswith("%YAML"):
        text = text.split("\n", 1)[1]
    # The OpenCV camera file has !!opencv-matrix tags: keep them as plain mappings.
    doc = yaml.load(text, Loader=_PlainLoader)  # noqa: S506 - a SafeLoader
    new = fn(doc)
    p.write_text(yaml.safe_dump(doc if new is None else new, sort_keys=False))


def _session(fn: Callable[[dict], object]) -> Callable[[Path], None]:
    return lambda d: _yaml_edit(d, "session.yaml", fn)


def _keys(path: str) -> list:
    """``"holes.0.role"`` -> ``["holes", 0, "role"]`` (integers index lists)."""
    return [int(k) if k.isdigit() else k for k in path.split(".")]


def _set(path: str, value) -> Callable[[dict], None]:
    keys = _keys(path)

    def fn(doc: dict) -> None:
        node = doc
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    return fn


def _delete(path: str) -> Callable[[dict], None]:
    keys = _keys(path)

    def fn(doc: dict) -> None:
        node = doc
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]
    return fn


def _write(name: str, text: str) -> Callable[[Path], None]:
    return lambda d: (d / name).write_text(text)


def _csv_cell(name: str, row: int, column: str, value: str) -> Callable[[Path], None]:
    """Set one cell (``row`` 0 = the first data row) of a CSV."""
    def fn(d: Path) -> None:
        lines = (d / name).read_text().splitlines()
        header = lines[0].split(",")
        cells = lines[row + 1].split(",")
        cells[header.index(column)] = value
        lines[row + 1] = ",".join(cells)
        (d / name).write_text("\n".join(lines) + "\n")
    return fn


def _csv_lines(name: str, fn: Callable[[list], list]) -> Callable[[Path], None]:
    def edit(d: Path) -> None:
        lines = (d / name).read_text().splitlines()
        (d / name).write_text("\n".join(fn(lines)) + "\n")
    return edit


def _then(*edits: Callable[[Path], None]) -> Callable[[Path], None]:
    """The edits one after the other."""
    def fn(d: Path) -> None:
        for edit in edits:
            edit(d)
    return fn


def _drop_column(name: str, column: str) -> Callable[[Path], None]:
    def fn(lines: list) -> list:
        i = lines[0].split(",").index(column)
        return [",".join(c for k, c in enumerate(line.split(",")) if k != i) for line in lines]
    return _csv_lines(name, fn)


def _tracker_rows(name: str, keep: Callable[[list, list], bool]) -> Callable[[Path], None]:
    """Keep the header and the data rows for which ``keep(header, cells)`` is true."""
    def fn(lines: list) -> list:
        header = lines[0].split(",")
        return [lines[0]] + [line for line in lines[1:] if keep(header, line.split(","))]
    return _csv_lines(name, fn)


def _flat_sweep(name: str, sweep: str) -> Callable[[Path], None]:
    """Every row of ``sweep`` a copy of its first row: the joint did not move."""
    def fn(lines: list) -> list:
        header = lines[0].split(",")
        first = None
        out = [lines[0]]
        for line in lines[1:]:
            cells = line.split(",")
            if cells[header.index("sweep")] == sweep:
                first = first or line
                line = first
            out.append(line)
        return out
    return _csv_lines(name, fn)


def _image(name: str, make: Callable[[np.ndarray], np.ndarray]) -> Callable[[Path], None]:
    def fn(d: Path) -> None:
        p = d / "images" / name
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert cv2.imwrite(str(p), make(img))
    return fn


def _no_flange(img: np.ndarray) -> np.ndarray:
    """A textured image without any flange: smooth noise around the image's mean grey."""
    rng = np.random.default_rng(5)
    noise = cv2.GaussianBlur(rng.normal(0, 40, img.shape[:2]), (0, 0), 6)
    return np.clip(float(img.mean()) + 3 * noise, 0, 255).astype(np.uint8)


def _vision_rotations(axis_mode: str) -> Callable[[Path], None]:
    """Rewrite the vision robot's readings (abb): ``still`` = the paper's fixed vision robot
    already; ``one_axis`` = rotations about the flange z axis only (10° apart)."""
    def fn(d: Path) -> None:
        lines = (d / "shots.csv").read_text().splitlines()
        header = lines[0].split(",")
        qi = [header.index(f"v_q{k}") for k in range(1, 5)]
        out = [lines[0]]
        for k, line in enumerate(lines[1:]):
            cells = line.split(",")
            R = matrix_from_quaternion(np.array([float(cells[i]) for i in qi]))
            a = np.radians(10.0 * k)
            Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
            q = quaternion_from_matrix(R @ Rz)
            for i, v in zip(qi, q):
                cells[i] = f"{v:.12f}"
            out.append(",".join(cells))
        (d / "shots.csv").write_text("\n".join(out) + "\n")
    return fn


def _rewrite_shots(d: Path, pose_format: str, edit=None) -> None:
    """Rewrite ``shots.csv`` (abb) in ``pose_format``; ``edit(values)`` may spoil the values."""
    _yaml_edit(d, "session.yaml", _set("pose_format", pose_format))
    for name in ("tracker_target.csv", "tracker_vision.csv"):  # keep joint readings only
        for f in POSE_FORMATS["abb"]:
            _drop_column(name, f"f_{f}")(d)
    lines = (d / "shots.csv").read_text().splitlines()
    header = lines[0].split(",")
    fields = POSE_FORMATS[pose_format]
    out = [",".join(["image", "role"] + [f"{p}_{f}" for p in "tv" for f in fields])]
    for line in lines[1:]:
        row = dict(zip(header, line.split(",")))
        cells = [row["image"], row["role"]]
        for p in "tv":
            T = transform_from_pose([float(row[f"{p}_{f}"]) for f in POSE_FORMATS["abb"]], "abb")
            values = np.asarray(pose_from_transform(T, pose_format), float)
            if edit is not None:
                edit(values)
            cells += [f"{v:.12g}" for v in values]
        out.append(",".join(cells))
    (d / "shots.csv").write_text("\n".join(out) + "\n")


def _ur_in_mm(d: Path) -> None:
    """pose_format ``ur`` with the translations left in mm by mistake."""
    _rewrite_shots(d, "ur", lambda v: v.__setitem__(slice(0, 3), v[:3] * 1000.0))


def _ur_in_degrees(d: Path) -> None:
    """pose_format ``ur`` with the rotation vectors written in degrees by mistake."""
    _rewrite_shots(d, "ur", lambda v: v.__setitem__(slice(3, 6), np.degrees(v[3:6])))


def _as_matrix_format(d: Path) -> None:
    _rewrite_shots(d, "matrix")


def _as_kuka_format(d: Path) -> None:
    _rewrite_shots(d, "kuka")


def _identity_readings(name: str) -> Callable[[Path], None]:
    """Every flange pose reading f_* the identity (a controller reporting zeros)."""
    def fn(d: Path) -> None:
        for k, v in enumerate(("0", "0", "0", "1", "0", "0", "0")):
            field_name = "f_" + POSE_FORMATS["abb"][k]
            n_rows = len((d / name).read_text().splitlines()) - 1
            for row in range(n_rows):
                _csv_cell(name, row, field_name, v)(d)
    return fn


def _seq_doc(*fns: Callable[[dict], None]) -> Callable[[dict], None]:
    """Several edits of one YAML document."""
    def fn(doc: dict) -> None:
        for f in fns:
            f(doc)
    return fn


def _seq(*fns: Callable[[Path], None]) -> Callable[[Path], None]:
    def fn(d: Path) -> None:
        for f in fns:
            f(d)
    return fn


# ---------------------------------------------------------------------------------------------
# The argv of each command on the session copy ``d``.
def calibrate(edit: Callable[[Path], None] | None = None, *extra) -> Callable[[Path], list]:
    def build(d: Path) -> list:
        if edit:
            edit(d)
        return ["calibrate", d / "session.yaml", "--json", "--out", d / "result", *extra]
    return build


def pose(edit=None, images=("shot_01.png",), camera="camera.yaml", flange="flange.yaml",
         *extra) -> Callable[[Path], list]:
    def build(d: Path) -> list:
        if edit:
            edit(d)
        return ["pose", *[d / "images" / i for i in images], "--camera", d / camera, "--flange",
                flange if flange == "paper" else d / flange, "--json", "--overlay", d / "ov",
                *extra]
    return build


def tracker(edit=None, file="tracker_target.csv", kinematics="abb_irb1400.yaml",
            *extra) -> Callable[[Path], list]:
    def build(d: Path) -> list:
        if edit:
            edit(d)
        kin = [] if kinematics is None else ["--kinematics", kinematics if
                                              not kinematics.endswith(".yaml") else d / kinematics]
        return ["tracker", d / file, *kin, "--json", *extra]
    return build


def base_link(edit=None, kinematics=("abb_irb1400.yaml",), *extra) -> Callable[[Path], list]:
    def build(d: Path) -> list:
        if edit:
            edit(d)
        kin = []
        for k in kinematics:
            kin += ["--kinematics", d / k if k.endswith(".yaml") else k]
        return ["base-link", d / "tracker_target.csv", d / "tracker_vision.csv", *kin, "--json",
                *extra]
    return build


def _under_file(build: Callable[[Path], list]) -> Callable[[Path], list]:
    """The argv of ``build`` after creating the regular file ``afile`` (an --out parent)."""
    def fn(d: Path) -> list:
        (d / "afile").write_text("not a folder\n")
        return build(d)
    return fn


def _unwritable(d: Path) -> Path:
    """A folder no new file can be created in: read-only for a user, ``/proc`` for root (whom
    permissions do not stop)."""
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        return Path("/proc")
    ro = d / "read_only"
    ro.mkdir()
    ro.chmod(0o555)
    return ro


def _touch_file(name: str) -> Callable[[Path], None]:
    def fn(d: Path) -> None:
        (d / name).write_text("not a folder\n")
    return fn


def _nonempty_dir(name: str) -> Callable[[Path], None]:
    def fn(d: Path) -> None:
        (d / name).mkdir()
        (d / name / "keep.txt").write_text("user data\n")
    return fn


def simulate(edit=None, out="sim_out", *extra) -> Callable[[Path], list]:
    def build(d: Path) -> list:
        if edit:
            edit(d)
        return ["simulate", "--out", d / out, "--images", "clean", "--shots", "1",
                "--validate", "0", "--json", *extra]
    return build


def demo(edit=None, out="demo_out", *extra) -> Callable[[Path], list]:
    def build(d: Path) -> list:
        if edit:
            edit(d)
        return ["demo", "--out", d / out, "--json", *extra]
    return build


TRACKER_FLANGE_ONLY = _seq(*[_drop_column("tracker_target.csv", f"q{k}") for k in range(1, 7)])
NONUNIT_Q = "0.61"  # t_q1 0.6026 -> 0.61: quaternion norm off by ~5e-3 (> 1e-3)


CASES = [
    # --- calibrate: the session file itself -------------------------------------------------
    Case("calibrate/session-missing", lambda d: ["calibrate", d / "nope.yaml", "--json"], 2,
         ("nope.yaml", "does not exist")),
    Case("calibrate/session-is-dir", lambda d: ["calibrate", d / "images", "--json"], 2,
         ("images", "directory")),
    Case("calibrate/session-yaml-syntax", calibrate(_write("session.yaml", "format: [a, b\n")),
         2, ("session.yaml", "YAML")),
    Case("calibrate/session-yaml-list", calibrate(_write("session.yaml", "- camera.yaml\n")),
         2, ("session.yaml", "mapping")),
    Case("calibrate/session-empty", calibrate(_write("session.yaml", "")), 2,
         ("session.yaml", "empty", "mapping")),
    Case("calibrate/session-comments-only", calibrate(_write("session.yaml", "# nothing\n")), 2,
         ("session.yaml", "empty", "mapping")),
    Case("calibrate/session-not-utf8", calibrate(lambda d: (d / "session.yaml").write_bytes(
        b"\xff\xfe\x00camera: \x9c\n")), 2, ("session.yaml",)),
    Case("calibrate/format-version", calibrate(_session(_set("format", "flangecal.session/2"))),
         2, ("session.yaml", "format", "flangecal.session/1")),
    Case("calibrate/format-not-string", calibrate(_session(_set("format", 1))), 2,
         ("session.yaml", "format", "flangecal.session/1")),
    Case("calibrate/missing-camera-field", calibrate(_session(_delete("camera"))), 2,
         ("session.yaml", "camera")),
    Case("calibrate/missing-shots-field", calibrate(_session(_delete("shots"))), 2,
         ("session.yaml", "shots")),
    Case("calibrate/camera-path-wrong", calibrate(_session(_set("camera", "cam.yaml"))), 2,
         ("session.yaml", "camera", "cam.yaml")),
    Case("calibrate/camera-path-number", calibrate(_session(_set("camera", 3))), 2,
         ("session.yaml", "camera")),
    Case("calibrate/flange-path-wrong", calibrate(_session(_set("flange", "flang.yaml"))), 2,
         ("session.yaml", "flange", "flang.yaml")),
    Case("calibrate/shots-path-wrong", calibrate(_session(_set("shots", "shot.csv"))), 2,
         ("session.yaml", "shots", "shot.csv")),
    Case("calibrate/tracker-path-wrong",
         calibrate(_session(_set("tbase2vbase.tracker.target", "t.csv"))), 2,
         ("session.yaml", "tbase2vbase.tracker.target", "t.csv")),
    Case("calibrate/kinematics-path-wrong",
         calibrate(_session(_set("robots.target.kinematics", "irb.yaml"))), 2,
         ("session.yaml", "robots.target.kinematics", "irb.yaml")),
    Case("calibrate/kinematics-preset-unknown",
         calibrate(_session(_set("robots.target.kinematics", "abb_irb9999"))), 2,
         ("abb_irb9999", "preset")),
    Case("calibrate/pose-format-unknown", calibrate(_session(_set("pose_format", "fanuc"))), 2,
         ("session.yaml", "pose_format", "fanuc")),
    Case("calibrate/robots-not-mapping", calibrate(_session(_set("robots", [1, 2]))), 2,
         ("session.yaml", "robots")),
    Case("calibrate/noise-negative",
         calibrate(_session(_set("robots.vision.noise.rotation_deg", -1))), 2,
         ("session.yaml", "robots.vision.noise.rotation_deg")),
    Case("calibrate/noise-nan",
         calibrate(_session(_set("robots.vision.noise.translation_mm", float("nan")))), 2,
         ("session.yaml", "robots.vision.noise.translation_mm")),
    Case("calibrate/tbase2vbase-missing", calibrate(_session(_delete("tbase2vbase"))), 2,
         ("session.yaml", "tbase2vbase")),
    Case("calibrate/tbase2vbase-none", calibrate(_session(_set("tbase2vbase", {}))), 2,
         ("session.yaml", "tbase2vbase", "exactly one")),
    Case("calibrate/tbase2vbase-two",
         calibrate(_session(_set("tbase2vbase.estimate", True))), 2,
         ("session.yaml", "tbase2vbase", "exactly one")),
    Case("calibrate/tbase2vbase-list", calibrate(_session(_set("tbase2vbase", ["tracker"]))), 2,
         ("session.yaml", "tbase2vbase")),
    Case("calibrate/estimate-not-true",
         calibrate(_session(_set("tbase2vbase", {"estimate": "yes"}))), 2,
         ("session.yaml", "tbase2vbase.estimate")),
    Case("calibrate/matrix-shape",
         calibrate(_session(_set("tbase2vbase", {"matrix": [[1, 0, 0], [0, 1, 0]]}))), 2,
         ("session.yaml", "tbase2vbase.matrix", "4×4")),
    Case("calibrate/matrix-nan", calibrate(_session(_set("tbase2vbase", {"matrix": [
        [1, 0, 0, float("nan")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}))), 2,
         ("session.yaml", "tbase2vbase.matrix")),
    Case("calibrate/matrix-not-rigid", calibrate(_session(_set("tbase2vbase", {"matrix": [
        [2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}))), 2,
         ("session.yaml", "tbase2vbase.matrix")),
    Case("calibrate/matrix-text", calibrate(_session(_set("tbase2vbase", {"matrix": "eye"}))),
         2, ("session.yaml", "tbase2vbase.matrix")),
    Case("calibrate/smr-wrong-length",
         calibrate(_session(_set("tbase2vbase.tracker.smr_in_flange", [1, 2]))), 2,
         ("session.yaml", "smr_in_flange")),
    # --- calibrate: camera file -------------------------------------------------------------
    Case("calibrate/camera-yaml-syntax", calibrate(_write("camera.yaml", "image_width: [\n")),
         2, ("camera.yaml", "YAML")),
    Case("calibrate/camera-missing-K",
         calibrate(lambda d: _yaml_edit(d, "camera.yaml", _delete("camera_matrix"))), 2,
         ("camera.yaml", "camera_matrix")),
    Case("calibrate/camera-K-nan",
         calibrate(lambda d: _yaml_edit(d, "camera.yaml", _set(
             "camera_matrix.data", [float("nan"), 0, 640, 0, 1600, 480, 0, 0, 1]))), 2,
         ("camera.yaml", "camera_matrix")),
    Case("calibrate/camera-K-singular",
         calibrate(lambda d: _yaml_edit(d, "camera.yaml", _set(
             "camera_matrix.data", [0, 0, 640, 0, 0, 480, 0, 0, 1]))), 2,
         ("camera.yaml", "camera_matrix")),
    Case("calibrate/camera-dist-3",
         calibrate(lambda d: _yaml_edit(d, "camera.yaml", _set(
             "distortion_coefficients", {"rows": 1, "cols": 3, "dt": "d", "data": [0, 0, 0]}))),
         2, ("camera.yaml", "distortion_coefficients", "4, 5, 8, 12")),
    Case("pose/camera-distortion-folds",  # k1 = -160: was 'too few edge points' (exit 3)
         pose(lambda d: _yaml_edit(d, "camera.yaml", _set(
             "distortion_coefficients", {"rows": 5, "cols": 1, "dt": "d",
                                         "data": [-160.0, 0, 0, 0, 0]}))), 2,
         ("camera.yaml", "fold", "invertible")),
    Case("calibrate/camera-width-negative",
         calibrate(lambda d: _yaml_edit(d, "camera.yaml", _set("image_width", -1280))), 2,
         ("camera.yaml", "image_width")),
    # --- calibrate: flange file -------------------------------------------------------------
    Case("calibrate/flange-yaml-list", calibrate(_write("flange.yaml", "- 50\n")), 2,
         ("flange.yaml", "mapping")),
    Case("calibrate/flange-no-pin",
         calibrate(lambda d: _yaml_edit(d, "flange.yaml", _set("holes.0.role", "bolt"))), 2,
         ("flange.yaml", "pin")),
    Case("calibrate/flange-missing-diameter",
         calibrate(lambda d: _yaml_edit(d, "flange.yaml", _delete("outer_diameter"))), 2,
         ("flange.yaml", "outer_diameter")),
    Case("calibrate/flange-hole-nan",
         calibrate(lambda d: _yaml_edit(d, "flange.yaml", _set("holes.1.x", float("nan")))), 2,
         ("flange.yaml", "x")),
    Case("calibrate/flange-units-inch",
         calibrate(lambda d: _yaml_edit(d, "flange.yaml", _set("units", "inch"))), 2,
         ("flange.yaml", "units", "mm")),
    # --- calibrate: shots.csv ---------------------------------------------------------------
    Case("calibrate/shots-missing-column", calibrate(_drop_column("shots.csv", "v_q4")), 2,
         ("shots.csv", "v_q4")),
    Case("calibrate/shots-extra-field", calibrate(_csv_lines(
        "shots.csv", lambda ls: ls[:2] + [ls[2] + ",7"] + ls[3:])), 2,
         ("shots.csv", "line 3", "fields")),
    Case("calibrate/shots-text-number", calibrate(_csv_cell("shots.csv", 1, "t_x", "8l2.3")), 2,
         ("shots.csv", "line 3", "t_x", "number")),
    Case("calibrate/shots-nan", calibrate(_csv_cell("shots.csv", 0, "v_z", "nan")), 2,
         ("shots.csv", "line 2", "v_z", "finite")),
    Case("calibrate/shots-inf", calibrate(_csv_cell("shots.csv", 2, "t_q3", "inf")), 2,
         ("shots.csv", "line 4", "t_q3", "finite")),
    Case("calibrate/shots-empty-cell", calibrate(_csv_cell("shots.csv", 0, "t_y", "")), 2,
         ("shots.csv", "line 2", "t_y", "number")),
    Case("calibrate/shots-empty-file", calibrate(_write("shots.csv", "")), 2,
         ("shots.csv", "empty")),
    Case("calibrate/shots-header-only", calibrate(_csv_lines("shots.csv", lambda ls: ls[:1])),
         2, ("shots.csv", "row")),
    Case("calibrate/shots-unknown-role", calibrate(_csv_cell("shots.csv", 0, "role", "train")),
         2, ("shots.csv", "line 2", "role", "calibrate")),
    Case("calibrate/shots-no-calibrate-role", calibrate(_csv_lines("shots.csv", lambda ls: [
        ls[0]] + [line.replace(",calibrate,", ",validate,") for line in ls[1:]])), 2,
         ("shots.csv", "calibrate")),
    Case("calibrate/shots-nonunit-quaternion",
         calibrate(_csv_cell("shots.csv", 0, "t_q1", NONUNIT_Q)), 2,
         ("shots.csv", "line 2", "quaternion")),
    Case("calibrate/shots-zero-quaternion", calibrate(_seq(*[
        _csv_cell("shots.csv", 0, f"v_q{k}", "0") for k in range(1, 5)])), 2,
         ("shots.csv", "line 2", "quaternion")),
    Case("calibrate/shots-image-missing",
         calibrate(_csv_cell("shots.csv", 0, "image", "images/shot_99.png")), 2,
         ("shots.csv", "line 2", "shot_99.png", "does not exist")),
    Case("calibrate/shots-image-twice",
         calibrate(_csv_cell("shots.csv", 1, "image", "images/shot_01.png")), 2,
         ("shots.csv", "line 3", "shot_01.png", "twice")),
    Case("calibrate/shots-duplicate-header", calibrate(_csv_lines("shots.csv", lambda ls: [
        ls[0].replace("t_x", "t_y", 1)] + ls[1:])), 2, ("shots.csv", "duplicate")),
    Case("calibrate/ur-pose-in-mm", calibrate(_ur_in_mm), 2,
         ("shots.csv", "line 2", "metres")),
    Case("calibrate/ur-rotvec-in-degrees", calibrate(_ur_in_degrees), 2,
         ("shots.csv", "line 2", "radians")),
    Case("calibrate/matrix-pose-not-rigid", calibrate(_seq(_as_matrix_format, _csv_cell(
        "shots.csv", 1, "v_m00", "1.5"))), 2, ("shots.csv", "line 3", "rotation")),
    Case("calibrate/kuka-text", calibrate(_seq(_as_kuka_format, _csv_cell(
        "shots.csv", 0, "t_b", "12,5"))), 2, ("shots.csv", "line 2", "fields")),
    Case("calibrate/kinematics-needed", calibrate(_seq(
        _session(_delete("robots")), *[_drop_column(n, f"f_{f}") for n in (
            "tracker_target.csv", "tracker_vision.csv") for f in POSE_FORMATS["abb"]])), 2,
         ("session.yaml", "robots.target.kinematics")),
    Case("calibrate/estimate-two-shots", calibrate(_seq(
        _session(_set("tbase2vbase", {"estimate": True})),
        _csv_lines("shots.csv", lambda ls: ls[:3]))), 4, ("at least 3",)),
    # --- calibrate: images ------------------------------------------------------------------
    Case("calibrate/image-wrong-size",
         calibrate(_image("shot_02.png", lambda im: cv2.resize(im, (640, 480)))), 2,
         ("shot_02.png", "640×480", "1280×960")),
    Case("calibrate/image-not-an-image",
         calibrate(lambda d: (d / "images" / "shot_03.png").write_bytes(b"not an image at all")),
         2, ("shot_03.png", "image")),
    Case("calibrate/image-black", calibrate(_image("shot_01.png", lambda im: im * 0)), 3,
         ("shot_01.png",)),
    Case("calibrate/image-no-flange", calibrate(_image("check_06.png", _no_flange)), 3,
         ("check_06.png",)),
    # --- calibrate: tracker and kinematics files ----------------------------------------------
    Case("calibrate/tracker-missing-column",
         calibrate(_drop_column("tracker_vision.csv", "z")), 2,
         ("tracker_vision.csv", "z")),
    Case("calibrate/tracker-nan", calibrate(_csv_cell("tracker_target.csv", 3, "q2", "NaN")), 2,
         ("tracker_target.csv", "line 5", "q2", "finite")),
    Case("calibrate/tracker-header-only",
         calibrate(_csv_lines("tracker_target.csv", lambda ls: ls[:1])), 2,
         ("tracker_target.csv", "rows")),
    Case("calibrate/tracker-one-sweep", calibrate(_tracker_rows(
        "tracker_vision.csv", lambda h, c: c[h.index("sweep")] == "j1")), 4,
         ("tracker_vision.csv",)),
    Case("calibrate/kinematics-wrong-convention",
         calibrate(lambda d: _yaml_edit(d, "abb_irb1400.yaml", _set("convention", "dh")))
         , 2, ("abb_irb1400.yaml", "convention", "modified_dh")),
    Case("calibrate/kinematics-missing-joint",
         calibrate(lambda d: _yaml_edit(d, "abb_irb1400.yaml", _delete("joints.5"))),
         2, ("tracker_target.csv", "6 joint columns", "'abb_irb1400' has 5 joints")),
    # --- calibrate: degenerate motion (tracker-free) ------------------------------------------
    Case("calibrate/estimate-vision-still",
         calibrate(_session(_set("tbase2vbase", {"estimate": True}))), 4,
         ("vision robot", "rotate")),
    Case("calibrate/estimate-one-axis",
         calibrate(_seq(_session(_set("tbase2vbase", {"estimate": True})),
                        _vision_rotations("one_axis"))), 4,
         ("vision robot", "one axis")),
    # --- calibrate: output ------------------------------------------------------------------
    Case("calibrate/out-is-file", calibrate(_touch_file("result")), 2, ("result", "directory"),
         outputs=("result/result.json",)),
    # --- pose -------------------------------------------------------------------------------
    Case("pose/camera-missing", pose(camera="cam.yaml"), 2, ("cam.yaml", "does not exist")),
    Case("pose/camera-yaml-list", pose(_write("camera.yaml", "- 1\n- 2\n")), 2,
         ("camera.yaml", "mapping")),
    Case("pose/camera-missing-width",
         pose(lambda d: _yaml_edit(d, "camera.yaml", _delete("image_width"))), 2,
         ("camera.yaml", "image_width")),
    Case("pose/flange-missing", pose(flange="flang.yaml"), 2, ("flang.yaml",)),
    Case("pose/flange-two-pins",
         pose(lambda d: _yaml_edit(d, "flange.yaml", _set("holes.2.role", "pin"))), 2,
         ("flange.yaml", "pin")),
    Case("pose/flange-yaml-syntax", pose(_write("flange.yaml", "holes: {a: 1\n")), 2,
         ("flange.yaml", "YAML")),
    Case("pose/overlay-is-file", lambda d: _touch_file("ovf")(d) or [
        "pose", d / "images" / "shot_01.png", "--camera", d / "camera.yaml", "--flange",
        "paper", "--json", "--overlay", d / "ovf"], 2, ("ovf", "directory")),
    Case("pose/image-missing", pose(images=("shot_99.png",)), None,
         ("shot_99.png", "does not exist")),
    Case("pose/image-not-an-image", pose(lambda d: (d / "images" / "shot_01.png").write_bytes(
        b"not an image at all")), None, ("shot_01.png", "image")),
    Case("pose/image-truncated-png", pose(lambda d: (d / "images" / "shot_01.png").write_bytes(
        b"\x89PNG\r\n\x1a\n")), None, ("shot_01.png", "image")),
    Case("pose/image-wrong-size",
         pose(_image("shot_01.png", lambda im: cv2.resize(im, (640, 480)))), None,
         ("shot_01.png", "640×480", "1280×960")),
    Case("pose/image-black", pose(_image("shot_01.png", lambda im: im * 0)), None,
         ("shot_01.png",)),
    Case("pose/image-no-flange", pose(_image("shot_01.png", _no_flange)), None,
         ("shot_01.png",)),
    Case("pose/one-good-one-black", pose(_image("shot_02.png", lambda im: im * 0), (
        "shot_01.png", "shot_02.png")), None, ("shot_02.png",),
         outputs=("ov/shot_02_overlay.png",)),
    # --- tracker ----------------------------------------------------------------------------
    Case("tracker/file-missing", tracker(file="nope.csv"), 2, ("nope.csv", "does not exist")),
    Case("tracker/empty-file", tracker(_write("tracker_target.csv", "\n")), 2,
         ("tracker_target.csv", "empty")),
    Case("tracker/header-only", tracker(_csv_lines("tracker_target.csv", lambda ls: ls[:1])), 2,
         ("tracker_target.csv", "rows")),
    Case("tracker/missing-column", tracker(_drop_column("tracker_target.csv", "sweep")), 2,
         ("tracker_target.csv", "sweep")),
    Case("tracker/extra-field", tracker(_csv_lines(
        "tracker_target.csv", lambda ls: ls[:5] + [ls[5] + ",1.0"] + ls[6:])), 2,
         ("tracker_target.csv", "line 6", "fields")),
    Case("tracker/text-in-number", tracker(_csv_cell("tracker_target.csv", 0, "x", "abc")), 2,
         ("tracker_target.csv", "line 2", "'x'", "number")),
    Case("tracker/nan", tracker(_csv_cell("tracker_target.csv", 7, "y", "nan")), 2,
         ("tracker_target.csv", "line 9", "'y'", "finite")),
    Case("tracker/inf-joint", tracker(_csv_cell("tracker_target.csv", 7, "q1", "-inf")), 2,
         ("tracker_target.csv", "line 9", "q1", "finite")),
    Case("tracker/joint-out-of-range", tracker(_csv_cell("tracker_target.csv", 0, "joint", "9")),
         2, ("tracker_target.csv", "line 2", "joint")),
    Case("tracker/nonunit-quaternion",
         tracker(_csv_cell("tracker_target.csv", 2, "f_q1", "0.34"), kinematics=None), 2,
         ("tracker_target.csv", "line 4", "quaternion")),
    Case("tracker/one-sweep", tracker(_tracker_rows(
        "tracker_target.csv", lambda h, c: c[h.index("sweep")] == "j1")), 4,
         ("tracker_target.csv",)),
    Case("tracker/one-sweep-single-axis", tracker(_tracker_rows(
        "tracker_target.csv", lambda h, c: c[h.index("sweep")] == "j1"),
        "tracker_target.csv", "abb_irb1400.yaml", "--method", "single-axis"), 4,
         ("tracker_target.csv",)),
    Case("tracker/short-sweep-single-axis", tracker(_tracker_rows(
        "tracker_target.csv", lambda h, c: c[h.index("sweep")] != "j1" or float(
            c[h.index("q1")]) < -38),
        "tracker_target.csv", "abb_irb1400.yaml", "--method", "single-axis"), 4,
         ("tracker_target.csv", "j1")),
    Case("tracker/flat-sweep-single-axis", tracker(_flat_sweep("tracker_target.csv", "j1"),
                                                   "tracker_target.csv", "abb_irb1400.yaml",
                                                   "--method", "single-axis"), 4,
         ("tracker_target.csv", "j1")),
    Case("tracker/two-points", tracker(_csv_lines("tracker_target.csv", lambda ls: ls[:3])), 4,
         ("tracker_target.csv", "j1", "at least")),
    Case("tracker/robot-never-moved", tracker(_csv_lines(
        "tracker_target.csv", lambda ls: ls[:1] + [ls[1]] * 40)), 4, ("tracker_target.csv",)),
    Case("tracker/flange-only-never-moved", tracker(_seq(TRACKER_FLANGE_ONLY, _csv_lines(
        "tracker_target.csv", lambda ls: ls[:1] + [ls[1]] * 40)), kinematics=None), 4,
         ("tracker_target.csv",)),
    Case("tracker/joint-only-no-kinematics",
         tracker(_seq(*[_drop_column("tracker_target.csv", f"f_{f}") for f in
                        ("x", "y", "z", "q1", "q2", "q3", "q4")]), kinematics=None), 2,
         ("tracker_target.csv", "kinematic")),
    Case("tracker/kinematics-missing", tracker(kinematics="irb.yaml"), 2,
         ("irb.yaml", "does not exist")),
    Case("tracker/kinematics-preset-unknown", tracker(kinematics="kuka_kr6"), 2,
         ("kuka_kr6", "preset")),
    Case("tracker/kinematics-wrong-convention",
         tracker(lambda d: _yaml_edit(d, "abb_irb1400.yaml", _set("convention", "craig"))), 2,
         ("abb_irb1400.yaml", "convention", "modified_dh")),
    Case("tracker/kinematics-missing-joint",
         tracker(lambda d: _yaml_edit(d, "abb_irb1400.yaml", _delete("joints.5"))),
         2, ("tracker_target.csv", "6 joint columns", "'abb_irb1400' has 5 joints")),
    Case("tracker/kinematics-missing-field",
         tracker(lambda d: _yaml_edit(d, "abb_irb1400.yaml", _delete("joints.2.d"))), 2,
         ("abb_irb1400.yaml", "joints[2].d")),
    Case("tracker/kinematics-nan", tracker(lambda d: _yaml_edit(
        d, "abb_irb1400.yaml", _set("joints.1.a", float("nan")))), 2,
         ("abb_irb1400.yaml", "joints[1].a")),
    Case("tracker/smr-nan", tracker(None, "tracker_target.csv", "abb_irb1400.yaml",
                                    "--smr", "nan", "0", "0"), 2, ("--smr", "finite")),
    Case("tracker/noise-negative", tracker(None, "tracker_target.csv", "abb_irb1400.yaml",
                                           "--noise", "-0.01", "0.003"), 2, ("--noise",)),
    Case("tracker/joint-noise-nan", tracker(None, "tracker_target.csv", "abb_irb1400.yaml",
                                            "--joint-noise", "nan"), 2, ("--joint-noise",)),
    Case("tracker/flange-only-nonunit",
         tracker(_seq(TRACKER_FLANGE_ONLY, _csv_cell("tracker_target.csv", 4, "f_q4", "-0.2")),
                 kinematics=None), 2, ("tracker_target.csv", "line 6", "quaternion")),
    Case("tracker/flange-readings-identity", tracker(_seq(TRACKER_FLANGE_ONLY, _identity_readings(
        "tracker_target.csv")), kinematics=None), 4, ("tracker_target.csv",)),
    # --- base-link --------------------------------------------------------------------------
    Case("base-link/vision-missing",
         base_link(lambda d: (d / "tracker_vision.csv").unlink()), 2,
         ("tracker_vision.csv", "does not exist")),
    Case("base-link/smr-vision-inf", base_link(None, ("abb_irb1400",), "--smr-vision", "0",
                                               "inf", "30"), 2, ("--smr-vision", "finite")),
    Case("base-link/same-file-twice", lambda d: [
        "base-link", d / "tracker_target.csv", d / "tracker_target.csv", "--kinematics",
        "abb_irb1400", "--json"], 2, ("tracker_target.csv", "same measurements")),
    Case("base-link/copied-file", base_link(lambda d: shutil.copy(
        d / "tracker_target.csv", d / "tracker_vision.csv"), ("abb_irb1400",)), 2,
         ("tracker_target.csv", "tracker_vision.csv", "same measurements")),
    Case("calibrate/tracker-same-file-twice",
         calibrate(_session(_set("tbase2vbase.tracker.vision", "tracker_target.csv"))), 2,
         ("tracker_target.csv", "same measurements")),
    Case("base-link/kinematics-three-times",
         base_link(None, ("abb_irb1400", "abb_irb1400", "abb_irb1400")), 2, ("--kinematics",)),
    Case("base-link/vision-nan", base_link(_csv_cell("tracker_vision.csv", 10, "z", "nan")), 2,
         ("tracker_vision.csv", "line 12", "'z'", "finite")),
    Case("base-link/vision-one-sweep", base_link(_tracker_rows(
        "tracker_vision.csv", lambda h, c: c[h.index("sweep")] == "j3")), 4,
         ("tracker_vision.csv",)),
    Case("base-link/target-malformed-csv",
         base_link(_write("tracker_target.csv", 'sweep,joint,x,y,z\n"j1,1,2,3,4\n')), 2,
         ("tracker_target.csv",)),
    Case("base-link/kinematics-list", base_link(_write("abb_irb1400.yaml", "- 1\n")), 2,
         ("abb_irb1400.yaml", "mapping")),
    # --- simulate ---------------------------------------------------------------------------
    Case("simulate/out-is-file", simulate(_touch_file("sim_out")), 2, ("sim_out",),
         outputs=("sim_out/session.yaml",)),
    Case("simulate/out-nonempty", simulate(_nonempty_dir("sim_out")), 2,
         ("sim_out", "--force"), outputs=("sim_out/session.yaml", "sim_out/images")),
    Case("simulate/out-under-file", _under_file(lambda d: [
        "simulate", "--out", d / "afile" / "sim", "--images", "clean", "--json"]), 2,
         ("afile",), outputs=("afile/sim",)),
    Case("simulate/out-unwritable", lambda d: ["simulate", "--out", _unwritable(d) / "sim",
                                               "--json"], 2, ("not writable",)),
    Case("demo/out-unwritable", lambda d: ["demo", "--out", _unwritable(d) / "demo", "--json"], 2,
         ("not writable",)),
    Case("simulate/shots-zero", lambda d: ["simulate", "--out", d / "sim_out", "--shots", "0",
                                           "--json"], 2, ("--shots",)),
    Case("simulate/validate-negative", lambda d: ["simulate", "--out", d / "sim_out",
                                                  "--validate", "-1", "--json"], 2,
         ("--validate",)),
    Case("simulate/paper-estimate", lambda d: ["simulate", "--out", d / "sim_out", "--preset",
                                               "paper", "--base-link", "estimate", "--json"], 2,
         ("--base-link estimate", "--preset free")),
    Case("simulate/free-two-shots", lambda d: ["simulate", "--out", d / "sim_out", "--preset",
                                               "free", "--shots", "2", "--json"], 2,
         ("--shots", "at least 3")),
    Case("simulate/seed-negative", lambda d: ["simulate", "--out", d / "sim_out", "--seed",
                                              "-1", "--json"], 2, ("--seed",)),
    # --- demo -------------------------------------------------------------------------------
    Case("demo/out-is-file", demo(_touch_file("demo_out")), 2, ("demo_out",),
         outputs=("demo_out/demo.json",)),
    Case("demo/out-nonempty", demo(_nonempty_dir("demo_out")), 2, ("demo_out", "--force"),
         outputs=("demo_out/session", "demo_out/demo.json")),
    Case("demo/out-under-file", _under_file(lambda d: [
        "demo", "--out", d / "afile" / "demo", "--json"]), 2, ("afile",),
         outputs=("afile/demo",)),
    Case("demo/seed-negative", lambda d: ["demo", "--seed", "-1", "--json"], 2, ("--seed",)),
]


def _text(build: Callable[[Path], list]) -> Callable[[Path], list]:
    """The same argv without ``--json``: the human summary must not be printed either."""
    return lambda d: [a for a in build(d) if a != "--json"]


CASES += [
    Case("calibrate/text/shots-nan", _text(calibrate(_csv_cell("shots.csv", 0, "v_z", "nan"))),
         2, ("shots.csv", "line 2", "v_z")),
    Case("calibrate/text/image-black", _text(calibrate(_image("shot_04.png", lambda im: im * 0))),
         3, ("shot_04.png",)),
    Case("tracker/text/one-sweep", _text(tracker(_tracker_rows(
        "tracker_target.csv", lambda h, c: c[h.index("sweep")] == "j4"))), 4,
         ("tracker_target.csv",)),
    Case("base-link/text/target-missing-column",
         _text(base_link(_drop_column("tracker_target.csv", "x"))), 2,
         ("tracker_target.csv", "'x'")),
    Case("simulate/text/out-nonempty", _text(simulate(_nonempty_dir("sim_out"))), 2,
         ("sim_out", "--force"), outputs=("sim_out/session.yaml",)),
    Case("demo/text/out-is-file", _text(demo(_touch_file("demo_out"))), 2, ("demo_out",),
         outputs=("demo_out/demo.json",)),
]


# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def good_session(tmp_path_factory) -> Path:
    """One good simulated paper session (clean images: cheapest to render and to measure)."""
    d = tmp_path_factory.mktemp("good") / "session"
    r = run_cli(["simulate", "--out", d, "--preset", "paper", "--seed", "3", "--images",
                 "clean", "--json"])
    assert r.code == 0 and r.exception is None, r.err
    return d


def check(case: Case, d: Path, r: Outcome) -> list[str]:
    """The problems with outcome ``r`` of ``case`` run on the session copy ``d`` (empty: fine)."""
    problems = []
    if r.exception is not None:
        problems.append(f"traceback: {type(r.exception).__name__}: {r.exception}")
        return problems
    if "Traceback" in r.err:
        problems.append("traceback on stderr")
    if r.code == 0 or (case.code is not None and r.code != case.code):
        problems.append(f"exit status {r.code}, expected {case.code or 'non-zero'}")
    lines = [line for line in r.err.splitlines() if line.strip()]
    if len(lines) != 1:
        problems.append(f"{len(lines)} lines on stderr, expected one")
    msg = lines[-1] if lines else ""
    if lines and not msg.startswith("flangecal "):
        problems.append("message does not start with 'flangecal <command>'")
    if lines and not msg.rstrip().endswith("."):
        problems.append("message is not one sentence ending in a full stop")
    for s in case.must:
        if s.lower() not in msg.lower():
            problems.append(f"message lacks {s!r}")
    if r.out.strip() and not case.id.startswith("pose/"):
        problems.append("stdout is not empty")  # no result, no half-printed summary
    elif r.out.strip():
        # pose: one document, each failed image with ok false and no matrix (no identity)
        try:
            doc = json.loads(r.out)
        except ValueError:
            problems.append("stdout is not one JSON document")
        else:
            failed = [e for e in doc.get("images", []) if not e["ok"]]
            if doc.get("format") != "flangecal.pose/1" or not failed or any(
                    e["flange2cam"] is not None or not e["error"] for e in failed):
                problems.append("pose document does not report the failed image as failed")
    for name in case.outputs:
        if (d / name).exists():
            problems.append(f"output '{name}' exists")
    leftovers = [p.name for p in d.rglob(".*") if p.name.startswith((".result", ".ov",
                                                                      ".sim", ".demo"))]
    if leftovers:
        problems.append(f"temporary files left: {leftovers}")
    return problems


# a gross error in the data (a mistyped reading): no result, exit 5, naming the shot
def _typo_t_x(d: Path) -> None:
    lines = (d / "shots.csv").read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[2].split(",")
    cells[header.index("t_x")] = str(float(cells[header.index("t_x")]) + 50.0)
    lines[2] = ",".join(cells)
    (d / "shots.csv").write_text("\n".join(lines) + "\n")


CASES += [
    Case("calibrate/reading-typo-50mm", calibrate(_typo_t_x), 5,
         ("shot_02.png", "shots line 3", "--allow-inconsistent")),
]

# image reading and output folders of calibrate and pose
CASES += [
    Case("calibrate/image-truncated-png",
         calibrate(lambda d: (d / "images" / "shot_03.png").write_bytes(b"\x89PNG\r\n\x1a\n")),
         2, ("shot_03.png", "image")),
    Case("pose/image-truncated-png", pose(lambda d: (d / "images" / "shot_01.png").write_bytes(
        b"\x89PNG\r\n\x1a\n")), None, ("shot_01.png", "image")),
    Case("calibrate/image-png-cut-short",  # libpng printed "libpng error: Read Error" first
         calibrate(lambda d: (d / "images" / "shot_03.png").write_bytes(
             (d / "images" / "shot_03.png").read_bytes()[:3000])), 2,
         ("shot_03.png", "cut short")),
    Case("pose/image-png-cut-short", pose(lambda d: (d / "images" / "shot_01.png").write_bytes(
        (d / "images" / "shot_01.png").read_bytes()[:-1])), 2, ("shot_01.png", "cut short")),
    Case("calibrate/out-under-file", _under_file(lambda d: [
        "calibrate", d / "session.yaml", "--json", "--out", d / "afile" / "result"]), 2,
         ("afile",), outputs=("afile/result",)),
    Case("calibrate/out-unwritable", lambda d: [
        "calibrate", d / "session.yaml", "--json", "--out", "/proc/flangecal_result"], 2,
         ("/proc",), outputs=()),
    Case("calibrate/out-target-is-a-directory-force",  # was exit 70, exports left in DIR
         calibrate(lambda d: (d / "result" / "report.html").mkdir(parents=True), "--force"), 2,
         ("--out", "report.html", "is a directory"),
         outputs=("result/result.json", "result/cam2vflange.csv")),
    Case("calibrate/out-target-is-a-directory",
         calibrate(lambda d: (d / "result" / "result.yaml").mkdir(parents=True)), 2,
         ("--out", "result.yaml", "is a directory"), outputs=("result/result.json",)),
    Case("pose/overlay-under-file", _under_file(lambda d: [
        "pose", d / "images" / "shot_01.png", "--camera", d / "camera.yaml", "--flange", "paper",
        "--json", "--overlay", d / "afile" / "ov"]), 2, ("afile",), outputs=("afile/ov",)),
]


# ---------------------------------------------------------------------------------------------
# The adversarial audit of issues #2 and #4: what the cases above did not cover and that broke
# (an internal error, a silent default, a unit slip giving a result, an overwritten output).
def _text_sub(name: str, old: str, new: str) -> Callable[[Path], None]:
    """Replace ``old`` (must occur) by ``new`` in the text of ``name``."""
    def fn(d: Path) -> None:
        text = (d / name).read_text()
        assert old in text, (name, old)
        (d / name).write_text(text.replace(old, new, 1))
    return fn


def _csv_scale(name: str, columns: tuple, factor: float) -> Callable[[Path], None]:
    """Multiply ``columns`` of every data row of ``name`` by ``factor`` (a unit slip)."""
    def fn(lines: list) -> list:
        header = lines[0].split(",")
        index = [header.index(c) for c in columns]
        out = [lines[0]]
        for line in lines[1:]:
            cells = line.split(",")
            for i in index:
                cells[i] = repr(float(cells[i]) * factor)
            out.append(",".join(cells))
        return out
    return _csv_lines(name, fn)


def _flange_scaled(factor: float) -> Callable[[Path], None]:
    """Every length of flange.yaml times ``factor`` (the file still says mm)."""
    def fn(doc: dict) -> None:
        for key in ("outer_diameter", "thickness"):
            doc[key] = doc[key] * factor
        for hole in doc["holes"]:
            for key in ("x", "y", "diameter"):
                hole[key] = hole[key] * factor
    return lambda d: _yaml_edit(d, "flange.yaml", fn)


def _ros_camera(model: str, dist: list) -> Callable[[Path], None]:
    """camera.yaml as ROS camera_info with the session's K and ``distortion_model: model``."""
    def fn(d: Path) -> None:
        text = (d / "camera.yaml").read_text().split("\n", 1)[1]
        doc = yaml.load(text, Loader=_PlainLoader)  # noqa: S506 - a SafeLoader
        ros = {"image_width": doc["image_width"], "image_height": doc["image_height"],
               "camera_name": "cam", "camera_matrix": {"rows": 3, "cols": 3,
                                                       "data": doc["camera_matrix"]["data"]},
               "distortion_model": model,
               "distortion_coefficients": {"rows": 1, "cols": len(dist), "data": dist}}
        (d / "camera.yaml").write_text(yaml.safe_dump(ros, sort_keys=False))
    return fn


def _known_base_link_in_metres(d: Path) -> None:
    """tbase2vbase given as the true matrix with its translation in metres."""
    M = np.array(json.loads((d / "truth.json").read_text())["tbase2vbase"])
    M[:3, 3] /= 1000.0
    _yaml_edit(d, "session.yaml", _set("tbase2vbase", {"matrix": M.tolist()}))


def _overlay_same_stem(d: Path) -> list:
    """Two images of the same file name in two folders: one overlay name for both."""
    for sub, shot in (("a", "shot_01.png"), ("b", "shot_02.png")):
        (d / sub).mkdir()
        shutil.copy(d / "images" / shot, d / sub / "shot.png")
    return ["pose", d / "a" / "shot.png", d / "b" / "shot.png", "--camera", d / "camera.yaml",
            "--flange", "paper", "--json", "--overlay", d / "ov"]


def _kinematics_in_radians(d: Path) -> None:
    """The DH table's angles (alpha, theta_offset) written in radians."""
    def fn(doc: dict) -> None:
        for row in doc["joints"]:
            row["alpha"] = float(np.radians(row["alpha"]))
            row["theta_offset"] = float(np.radians(row["theta_offset"]))
    _yaml_edit(d, "abb_irb1400.yaml", fn)


PLUMB_BOB_8 = [-0.16, 0.09, 0.0004, -0.0003, -0.02, 0.0, 0.0, 0.0]
TRACKER_F_XYZ = ("f_x", "f_y", "f_z")

CASES += [
    # camera files: malformed declarations, self-contradictions, values no camera has
    Case("pose/camera-rows-not-integer",  # was an internal error (exit 70)
         pose(lambda d: _yaml_edit(d, "camera.yaml", _set("camera_matrix.rows", "three"))), 2,
         ("camera.yaml", "camera_matrix.rows", "whole number")),
    Case("pose/camera-rows-negative",  # was an internal error (exit 70)
         pose(lambda d: _yaml_edit(d, "camera.yaml", _seq_doc(
             _set("camera_matrix.rows", -3), _set("camera_matrix.cols", -3)))), 2,
         ("camera.yaml", "camera_matrix.rows", "whole number")),
    Case("pose/camera-K-declared-1x9",  # was read as 3×3 without a word
         pose(lambda d: _yaml_edit(d, "camera.yaml", _seq_doc(
             _set("camera_matrix.rows", 1), _set("camera_matrix.cols", 9)))), 2,
         ("camera.yaml", "camera_matrix", "1×9", "3×3")),
    Case("calibrate/camera-K-null",  # was "contains NaN or infinite values"
         calibrate(lambda d: _yaml_edit(d, "camera.yaml", _set("camera_matrix", None))), 2,
         ("camera.yaml", "camera_matrix", "empty")),
    Case("pose/camera-ros-plumb-bob-8", pose(_ros_camera("plumb_bob", PLUMB_BOB_8)), 2,
         ("camera.yaml", "distortion_coefficients", "8 values", "plumb_bob")),
    Case("pose/camera-principal-point-outside",  # was a detection failure (exit 3)
         pose(lambda d: _yaml_edit(d, "camera.yaml", lambda doc: doc["camera_matrix"][
             "data"].__setitem__(2, 6432.0))), 2, ("camera.yaml", "principal point", "inside")),
    Case("pose/camera-focal-in-mm",  # was a detection failure (exit 3)
         pose(lambda d: _yaml_edit(d, "camera.yaml", lambda doc: doc["camera_matrix"][
             "data"].__setitem__(slice(0, 5), [8.0, 0, 643.2, 0, 8.0]))), 2,
         ("camera.yaml", "fx", "millimetres")),
    Case("pose/camera-K-transposed", pose(lambda d: _yaml_edit(d, "camera.yaml", lambda doc: doc[
        "camera_matrix"].__setitem__("data", np.array(doc["camera_matrix"]["data"]).reshape(
            3, 3).T.reshape(-1).tolist()))), 2, ("camera.yaml", "camera_matrix", "transposed")),
    Case("calibrate/camera-size-swapped", calibrate(lambda d: _yaml_edit(d, "camera.yaml", _seq_doc(
        _set("image_width", 960), _set("image_height", 1280)))), 2,
         ("shot_01.png", "1280×960", "960×1280", "swapped")),
    Case("pose/camera-duplicate-key",  # the second image_width was used without a word
         pose(_text_sub("camera.yaml", "image_width: 1280\n",
                        "image_width: 1280\nimage_width: 640\n")), 2,
         ("camera.yaml", "line 4", "image_width", "twice")),
    # flange files: a unit slip, a misspelt key, a hole without a name
    Case("calibrate/flange-in-metres", calibrate(_flange_scaled(1e-3)), 2,
         ("flange.yaml", "outer_diameter", "metres")),
    Case("pose/flange-in-micrometres", pose(_flange_scaled(1e3)), 2,
         ("flange.yaml", "outer_diameter", "10 to 2000 mm")),
    Case("pose/flange-key-misspelt",  # thickness silently 0
         pose(_text_sub("flange.yaml", "thickness:", "thicknes:")), 2,
         ("flange.yaml", "thicknes", "did you mean 'thickness'")),
    Case("pose/flange-hole-key-misspelt",  # the diameter silently missing
         pose(_text_sub("flange.yaml", ", diameter:", ", diamter:")), 2,
         ("flange.yaml", "'diamter'", "did you mean 'diameter'")),
    Case("pose/flange-hole-name-null",  # was the hole name 'None'
         pose(lambda d: _yaml_edit(d, "flange.yaml", _set("holes.3.name", None))), 2,
         ("flange.yaml", "holes[3]", "name")),
    # session.yaml: misspelt keys took their defaults, a repeated key its last value
    Case("calibrate/session-key-misspelt-flange",  # silently the paper preset
         calibrate(_text_sub("session.yaml", "flange: flange.yaml", "flang: flange.yaml")), 2,
         ("session.yaml", "'flang'", "did you mean 'flange'")),
    Case("calibrate/session-key-misspelt-pose-format",  # silently abb
         calibrate(_text_sub("session.yaml", "pose_format:", "pose_fromat:")), 2,
         ("session.yaml", "pose_fromat", "pose_format")),
    Case("calibrate/session-duplicate-key",
         calibrate(_text_sub("session.yaml", "shots: shots.csv\n",
                             "shots: shots.csv\nshots: other.csv\n")), 2,
         ("session.yaml", "shots", "twice", "line")),
    Case("calibrate/robots-noise-misspelt",  # silently the default noise
         calibrate(_session(lambda doc: doc["robots"]["vision"].update(
             nosie=doc["robots"]["vision"].pop("noise")))), 2,
         ("session.yaml", "nosie", "robots.vision", "noise")),
    Case("calibrate/tracker-smr-misspelt",  # silently estimated
         calibrate(_session(_set("tbase2vbase.tracker.smr_in_flang", [0, 0, 30]))), 2,
         ("session.yaml", "smr_in_flang", "tbase2vbase.tracker")),
    Case("calibrate/base-link-matrix-in-metres",  # absorbed by cam2vflange: a wrong result
         calibrate(_known_base_link_in_metres), 2,
         ("session.yaml", "tbase2vbase.matrix", "metres")),
    # shots.csv: other separators, the same image spelt twice, a folder, readings in metres
    Case("calibrate/shots-semicolons", calibrate(_csv_lines("shots.csv", lambda ls: [
        line.replace(",", ";") for line in ls])), 2,
         ("shots.csv", "line 1", "semicolons", "commas")),
    Case("calibrate/shots-image-twice-spelt-differently",  # was exit 5 naming a good shot
         calibrate(_csv_cell("shots.csv", 1, "image", "./images/shot_01.png")), 2,
         ("shots.csv", "line 3", "twice", "line 2")),
    Case("calibrate/shots-image-is-folder",
         calibrate(_csv_cell("shots.csv", 0, "image", "images")), 2,
         ("shots.csv", "line 2", "directory")),
    Case("calibrate/shots-target-in-metres",
         calibrate(_csv_scale("shots.csv", ("t_x", "t_y", "t_z"), 1e-3)), 2,
         ("shots.csv", "t_x t_y t_z", "metres")),
    Case("calibrate/kuka-in-radians", calibrate(lambda d: _rewrite_shots(
        d, "kuka", lambda v: v.__setitem__(slice(3, 6), np.radians(v[3:6])))), 2,
         ("shots.csv", "radians", "kuka")),
    Case("calibrate/matrix-in-metres", calibrate(lambda d: _rewrite_shots(
        d, "matrix", lambda v: v.__setitem__([3, 7, 11], v[[3, 7, 11]] / 1000.0))), 2,
         ("shots.csv", "t_m03 t_m13 t_m23", "metres")),
    Case("calibrate/matrix-column-major", calibrate(lambda d: _rewrite_shots(  # exit 5 before
        d, "matrix", lambda v: v.__setitem__(slice(None), np.vstack(
            [v.reshape(3, 4), [0, 0, 0, 1]]).T[:3].reshape(-1)))), 2,
         ("shots.csv", "t_m03 t_m13 t_m23", "is 0", "row by row")),
    # tracker and kinematics files
    Case("tracker/points-in-metres",
         tracker(_csv_scale("tracker_target.csv", ("x", "y", "z"), 1e-3)), 2,
         ("tracker_target.csv", "SMR", "metres")),
    Case("tracker/joints-in-radians",  # was exit 4, 'too little motion'
         tracker(_csv_scale("tracker_target.csv", ("q1", "q2", "q3", "q4", "q5", "q6"),
                            math.pi / 180.0)), 2,
         ("tracker_target.csv", "q1..q6", "radians")),
    Case("tracker/flange-only-in-metres",  # was exit 0 with a 44 mm RMS fit
         tracker(_seq(TRACKER_FLANGE_ONLY, _csv_scale("tracker_target.csv", TRACKER_F_XYZ,
                                                       1e-3)), kinematics=None), 2,
         ("tracker_target.csv", "f_x f_y f_z", "metres")),
    Case("tracker/semicolons", tracker(_csv_lines("tracker_target.csv", lambda ls: [
        line.replace(",", ";") for line in ls])), 2, ("tracker_target.csv", "semicolons")),
    Case("tracker/kinematics-key-misspelt",  # was exit 0 with a 12 mm RMS fit (no coupling)
         tracker(_text_sub("abb_irb1400.yaml", "coupling:", "couplng:")), 2,
         ("abb_irb1400.yaml", "couplng", "did you mean 'coupling'")),
    Case("tracker/kinematics-joint-key-unknown",
         tracker(lambda d: _yaml_edit(d, "abb_irb1400.yaml", _set("joints.1.offset", 3.0))), 2,
         ("abb_irb1400.yaml", "'offset'", "joints[1]")),
    # tracker registrations no real arm produces (were exit 0 with warnings and a result)
    # (the files hold both q and f_ columns: the joint readings through the model contradict
    # the flange poses, refused before the fit; the fit's own residual check is the next line
    # of defence, tests/test_tracker_registration.py)
    Case("tracker/kinematics-in-radians", tracker(_kinematics_in_radians), 5,
         ("tracker_target.csv", "kinematic model", "disagree by up to", "--allow-inconsistent")),
    Case("calibrate/kinematics-in-radians", calibrate(_kinematics_in_radians), 5,
         ("tracker_target.csv", "disagree by up to", "--allow-inconsistent")),
    Case("tracker/kinematics-in-radians-joints-only", tracker(_then(
        _kinematics_in_radians, *(_drop_column("tracker_target.csv", f"f_{c}")
                                  for c in ("x", "y", "z", "q1", "q2", "q3", "q4")))), 5,
         ("tracker_target.csv", "mm RMS", "kinematic model", "--allow-inconsistent")),
    Case("base-link/coupling-none-on-abb", base_link(lambda d: _yaml_edit(
        d, "abb_irb1400.yaml", _set("coupling", "none")), ("abb_irb1400.yaml",)), 5,
         ("tracker_target.csv", "disagree by up to", "coupling")),
    Case("tracker/noise-in-metres",  # a 10 nm tracker: an overconfident covariance
         tracker(None, "tracker_target.csv", "abb_irb1400.yaml", "--noise", "0.00001",
                 "0.000003"), 2, ("--noise", "mm/m", "metres")),
    # pose and the command line
    Case("pose/overlay-same-file-name", _overlay_same_stem, 2,  # the second overwrote the first
         ("a/shot.png", "b/shot.png", "shot_overlay.png"), outputs=("ov",)),
    Case("pose/image-is-folder", pose(None, images=("",)), None, ("images", "directory")),
    Case("pose/overlay-into-the-images-folder",  # overlays became inputs of the next run
         lambda d: ["pose", d / "images" / "shot_01.png", "--camera", d / "camera.yaml",
                    "--flange", "paper", "--json", "--overlay", d / "images"], 2,
         ("--overlay", "images", "shot_01.png", "another folder"),
         outputs=("images/shot_01_overlay.png",)),
    # YAML 1.1 numbers that are not what they look like, a typo Python's float() accepts
    Case("tracker/kinematics-zero-padded-length",  # d: 0475 was read as octal 317 mm
         tracker(_text_sub("abb_irb1400.yaml", "d: 475.0", "d: 0475")), 2,
         ("abb_irb1400.yaml", "line 7", "0475", "octal")),
    Case("pose/flange-base-60-number",  # x: 20:00 was read as 1200
         pose(_text_sub("flange.yaml", "x: 20.000000", "x: 20:00")), 2,
         ("flange.yaml", "20:00", "base-60")),
    Case("calibrate/shots-underscore-in-number",  # 7_82.5 was read as 782.5
         calibrate(_csv_cell("shots.csv", 0, "t_x", "7_82.5")), 2,
         ("shots.csv", "line 2", "t_x", "number")),
    Case("pose/flange-diameter-true",  # a 1 mm hole, detection then missed it
         pose(lambda d: _yaml_edit(d, "flange.yaml", _set("holes.2.diameter", True))), 2,
         ("flange.yaml", "holes[2]", "'diameter'", "number")),
    Case("tracker/kinematics-length-true",  # d = 1 mm, a warning and a result
         tracker(lambda d: _yaml_edit(d, "abb_irb1400.yaml", _set("joints.3.d", True))), 2,
         ("abb_irb1400.yaml", "joints[3].d", "number")),
    Case("pose/flange-thickness-negative",  # named outer_diameter and thickness together
         pose(lambda d: _yaml_edit(d, "flange.yaml", _set("thickness", -8))), 2,
         ("flange.yaml", "'thickness' is -8")),
    Case("calibrate/unknown-option", calibrate(None, "--jsn"), 2,
         ("flangecal calibrate", "--jsn", "--help")),
    Case("pose/bad-choice", pose(None, ("shot_01.png",), "camera.yaml", "flange.yaml",
                                 "--method", "fast"), 2, ("--method", "fast", "refined")),
    Case("calibrate/out-would-overwrite-a-user-file",  # was silently replaced
         calibrate(lambda d: (d / "result").mkdir() or (d / "result" / "easy_handeye.yaml")
                   .write_text("my own calibration\n")), 2,
         ("--out", "easy_handeye.yaml", "--force"), outputs=("result/result.json",)),
]


def test_allow_inconsistent_returns_the_implausible_registration(good_session, tmp_path):
    """The other side of tracker/kinematics-in-radians: the user insists and gets the fit, its
    warnings included (the residuals are reported, not hidden)."""
    d = tmp_path / "session"
    shutil.copytree(good_session, d)
    _kinematics_in_radians(d)
    r = run_cli(["tracker", d / "tracker_target.csv", "--kinematics", d / "abb_irb1400.yaml",
                 "--json", "--allow-inconsistent"])
    assert r.code == 0 and r.exception is None, r.err
    doc = json.loads(r.out)
    assert doc["rms_mm"] > 10.0 and any("noise model" in w for w in doc["warnings"])


def _jpeg_with_orientation(image: np.ndarray, orientation: int) -> bytes:
    """A JPEG of ``image`` with an EXIF APP1 segment holding only the Orientation tag."""
    import struct

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    tiff = (b"II*\x00" + struct.pack("<IH", 8, 1) + struct.pack("<HHIHH", 0x0112, 3, 1,
                                                                 orientation, 0)
            + struct.pack("<I", 0))
    app1 = b"Exif\x00\x00" + tiff
    return buf.tobytes()[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + \
        buf.tobytes()[2:]


def test_exif_orientation_is_ignored_alike_by_pose_and_calibrate(good_session, tmp_path):
    """A JPEG tagged "rotate 180°": calibrate read it turned (exit 5, blaming the robot
    readings) while pose read the pixels as stored. Both now use the stored pixels, on which
    the intrinsics were measured."""
    d = tmp_path / "session"
    shutil.copytree(good_session, d)
    png = d / "images" / "shot_01.png"
    (d / "images" / "shot_01.jpg").write_bytes(
        _jpeg_with_orientation(cv2.imread(str(png), cv2.IMREAD_UNCHANGED), 3))
    png.unlink()
    shots = d / "shots.csv"
    shots.write_text(shots.read_text().replace("shot_01.png", "shot_01.jpg"))
    r = run_cli(["calibrate", d / "session.yaml", "--json"])
    assert r.code == 0 and r.exception is None, r.err
    doc = json.loads(r.out)
    truth = np.array(json.loads((d / "truth.json").read_text())["cam2vflange"])
    error_mm = np.linalg.norm(np.array(doc["cam2vflange"])[:3, 3] - truth[:3, 3])
    assert error_mm < 5.0 * doc["std"]["cam2vflange"]["translation_mm"]  # within its own 5σ
    r = run_cli(["pose", d / "images" / "shot_01.jpg", "--camera", d / "camera.yaml",
                 "--flange", "paper", "--json"])
    assert r.code == 0, r.err


def test_out_replaces_an_earlier_result_and_force_a_user_file(good_session, tmp_path):
    """The other side of calibrate/out-would-overwrite-a-user-file: a re-run into the folder of
    an earlier result, and --force, write the result (the user's file replaced only then)."""
    d = tmp_path / "session"
    shutil.copytree(good_session, d)
    for _ in range(2):
        r = run_cli(["calibrate", d / "session.yaml", "--out", d / "result"])
        assert r.code == 0 and r.exception is None, r.err
    assert json.loads((d / "result" / "result.json").read_text())["format"] == "flangecal.result/1"
    (d / "mine").mkdir()
    (d / "mine" / "report.html").write_text("my report\n")
    r = run_cli(["calibrate", d / "session.yaml", "--out", d / "mine", "--force"])
    assert r.code == 0 and (d / "mine" / "report.html").read_text() != "my report\n"
    assert (d / "mine" / "result.json").is_file()


def _tree(root: Path) -> dict:
    """Every file below ``root`` (hidden ones too) → its content."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def earlier_result(good_session, tmp_path_factory) -> Path:
    """An --out folder holding an earlier result of the good session."""
    out = tmp_path_factory.mktemp("earlier") / "result"
    r = run_cli(["calibrate", good_session / "session.yaml", "--out", out])
    assert r.code == 0 and r.exception is None, r.err
    return out


def test_out_is_untouched_when_one_target_is_a_directory(good_session, earlier_result,
                                                         tmp_path):
    """An earlier result whose report.html became a directory, --force: refused before any
    work (exit 2, one sentence naming the path), no file of DIR new or changed."""
    out = tmp_path / "result"
    shutil.copytree(earlier_result, out)
    (out / "report.html").unlink()
    (out / "report.html").mkdir()
    before = _tree(out)
    r = run_cli(["calibrate", good_session / "session.yaml", "--out", out, "--force"])
    assert r.code == 2 and r.exception is None and r.out == "", r.err
    assert r.err == (f"flangecal calibrate: error: --out '{out}' cannot receive 'report.html': "
                     f"'{out}/report.html' is a directory, expected a file or nothing of that "
                     f"name (remove or rename it).\n")
    assert _tree(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["result"]


def test_out_is_rolled_back_when_a_rename_fails_part_way(good_session, earlier_result,
                                                         tmp_path, monkeypatch):
    """The 5th file moved into DIR fails (the disk, a permission): the four moved before are
    put back, the user's own file is untouched, exit 74 with one sentence naming the file."""
    out = tmp_path / "result"
    shutil.copytree(earlier_result, out)
    (out / "notes.txt").write_text("my own notes\n")
    before = _tree(out)
    real_replace = os.replace
    into_out = []

    def replace(src, dst):
        if Path(dst).parent == out and Path(src).parent.name.startswith(".result."):
            into_out.append(Path(dst).name)
            if len(into_out) == 5:
                raise PermissionError(13, "Permission denied", str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    r = run_cli(["calibrate", good_session / "session.yaml", "--json", "--out", out])
    assert r.exception is None and r.code == 74 and r.out == "", r.err
    assert r.err == (f"flangecal calibrate: error: cannot write '{out}/{into_out[4]}': Permission "
                     f"denied; nothing in '{out}' was changed.\n")
    assert _tree(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["result"]


def _child(argv: list, preexec: Callable[[], None]):
    """``argv`` run in a child process (``python`` replaced by this interpreter, flangecal from
    this source tree), after ``preexec`` in the child."""
    import subprocess
    import sys

    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[1] / "src"),
                                           os.environ.get("PYTHONPATH", "")]))
    argv = [sys.executable if a == "python" else str(a) for a in argv]
    return subprocess.run(argv, capture_output=True, text=True, timeout=300,
                          preexec_fn=preexec, env=env)


def _with_file_size_limit(argv: list, limit_bytes: int):
    """``python -m flangecal argv`` in a child process whose files may not grow beyond
    ``limit_bytes`` (``ulimit -f``: a write past it fails with EFBIG, File too large)."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return _child(["python", "-m", "flangecal", *argv], limit)


def _permissions_apply():
    """A preexec function after which file permissions stop the child even when it runs as
    root: CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH leave the capability bounding set, so the
    exec'd interpreter does not get them (a user's child needs nothing)."""
    if not (hasattr(os, "geteuid") and os.geteuid() == 0):
        return None
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)

    def drop():
        for cap in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
            if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
                raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP) failed")
    return drop


def test_an_image_without_read_permission_says_so(good_session, tmp_path):
    """A shot image chmod 000: "cannot be read: Permission denied." with exit status 74, not
    "could not be read as an image (PNG, TIFF, JPEG, ...)". Run as root too: the child drops
    the capabilities that let root read it anyway (checked first, so the test cannot pass
    vacuously)."""
    d = tmp_path / "session"
    shutil.copytree(good_session, d)
    image = d / "images" / "shot_02.png"
    image.chmod(0)
    preexec = _permissions_apply()
    probe = _child(["python", "-c", f"open({str(image)!r}, 'rb')"], preexec)
    if probe.returncode == 0:
        pytest.skip("this process reads files whatever their permissions")
    assert "PermissionError" in probe.stderr, probe.stderr
    run = _child(["python", "-m", "flangecal", "pose", image, "--camera", d / "camera.yaml",
                  "--flange", "paper", "--json"], preexec)
    assert run.returncode == 74, run.stderr
    assert run.stderr == f"flangecal pose: image '{image}' cannot be read: Permission denied.\n"
    assert json.loads(run.stdout)["images"][0]["ok"] is False
    run = _child(["python", "-m", "flangecal", "calibrate", d / "session.yaml", "--json"],
                 preexec)
    assert run.returncode == 74 and run.stdout == "", run.stderr
    assert run.stderr == (f"flangecal calibrate: error: image '{image}' cannot be read: "
                          f"Permission denied.\n")


def test_calibrate_out_beyond_the_file_size_limit(good_session, earlier_result, tmp_path):
    """report.html (~300 kB) beyond ``ulimit -f 40``: exit 74 (not 70), one sentence naming
    the file and the system's reason; a new DIR is not created, an earlier result is kept."""
    out = tmp_path / "result"
    run = _with_file_size_limit(["calibrate", good_session / "session.yaml", "--out", out],
                                40 * 1024)
    assert run.returncode == 74 and run.stdout == "", run.stderr
    assert run.stderr == (f"flangecal calibrate: error: cannot write '{out}/report.html': File "
                          f"too large.\n")
    assert list(tmp_path.iterdir()) == []
    shutil.copytree(earlier_result, out)
    before = _tree(out)
    run = _with_file_size_limit(["calibrate", good_session / "session.yaml", "--out", out],
                                40 * 1024)
    assert run.returncode == 74 and run.stderr == (f"flangecal calibrate: error: cannot write "
                                                   f"'{out}/report.html': File too large.\n")
    assert _tree(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["result"]


def test_simulate_out_beyond_the_file_size_limit(good_session, tmp_path):
    """The brief's ``ulimit -f 40; flangecal simulate --out DIR``: exit 74 with one sentence
    naming the image, and neither DIR nor the parents the run made for it are left (they were,
    with the images written so far); an existing DIR with --force is left as it was."""
    out = tmp_path / "new" / "sim"
    run = _with_file_size_limit(["simulate", "--out", out, "--seed", "3"], 40 * 1024)
    assert run.returncode == 74 and run.stdout == "", run.stderr
    assert run.stderr == (f"flangecal simulate: error: cannot write '{out}/images/shot_01.png': "
                          f"File too large.\n")
    assert list(tmp_path.iterdir()) == []
    out = tmp_path / "sim"
    shutil.copytree(good_session, out)
    before = _tree(out)
    run = _with_file_size_limit(["simulate", "--out", out, "--seed", "3", "--force"],
                                40 * 1024)
    assert run.returncode == 74 and "File too large." in run.stderr, run.stderr
    assert _tree(out) == before and [p.name for p in tmp_path.iterdir()] == ["sim"]


def test_demo_out_beyond_the_file_size_limit(tmp_path):
    """``demo --out`` made DIR (and its parents) before simulating and left them behind on a
    failure; now neither is left, and a DIR given empty is left empty."""
    out = tmp_path / "new" / "demo"
    run = _with_file_size_limit(["demo", "--out", out, "--json"], 40 * 1024)
    assert run.returncode == 74 and run.stdout == "", run.stderr
    assert run.stderr == (f"flangecal demo: error: cannot write "
                          f"'{out}/session/images/shot_01.png': File too large.\n")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "empty").mkdir()
    run = _with_file_size_limit(["demo", "--out", tmp_path / "empty", "--json"], 40 * 1024)
    assert run.returncode == 74 and list((tmp_path / "empty").iterdir()) == [], run.stderr


def test_pose_overlay_beyond_the_file_size_limit(good_session, tmp_path):
    """``ulimit -f 10; flangecal pose IMAGE --overlay DIR``: exit 74, one sentence naming the
    overlay, no DIR left (an empty one was), nothing printed as if it had worked."""
    out = tmp_path / "ov"
    run = _with_file_size_limit(["pose", good_session / "images" / "shot_01.png", "--camera",
                                 good_session / "camera.yaml", "--flange", "paper", "--json",
                                 "--overlay", out], 10 * 1024)
    assert run.returncode == 74 and run.stdout == "", run.stderr
    assert run.stderr == (f"flangecal pose: error: cannot write '{out}/shot_01_overlay.png': "
                          f"File too large.\n")
    assert list(tmp_path.iterdir()) == []


def test_pose_overlay_name_taken_by_a_directory_is_refused_before_any_image(
        good_session, tmp_path, monkeypatch):
    """DIR/shot_01_overlay.png a directory: exit 2 and one sentence naming it before any image
    is read (it was exit 70, IsADirectoryError, after the first image's pose)."""
    from flangecal.commands import pose as pose_command

    read = []
    monkeypatch.setattr(pose_command, "read_image", lambda path: read.append(path))
    (tmp_path / "ov" / "shot_01_overlay.png").mkdir(parents=True)
    images = good_session / "images"
    r = run_cli(["pose", images / "shot_02.png", images / "shot_01.png", "--camera",
                 good_session / "camera.yaml", "--flange", "paper", "--json", "--overlay",
                 tmp_path / "ov"])
    assert r.exception is None and r.code == 2 and r.out == "" and read == [], r.err
    ov = tmp_path / "ov"
    assert r.err == (f"flangecal pose: error: --overlay '{ov}' cannot receive "
                     f"'shot_01_overlay.png': '{ov}/shot_01_overlay.png' is a directory, "
                     f"expected a file or nothing of that name (remove or rename it).\n")
    assert [p.name for p in ov.iterdir()] == ["shot_01_overlay.png"]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, good_session: Path, tmp_path: Path, capfd) -> None:
    d = tmp_path / "session"
    shutil.copytree(good_session, d)
    capfd.readouterr()
    r = run_cli(case.build(d))
    r.err += capfd.readouterr().err  # what C code (OpenCV) wrote to the stderr descriptor
    problems = check(case, d, r)
    assert not problems, f"{case.id}: {problems}\nstderr: {r.err}\nstdout: {r.out[:500]}"


def test_allow_inconsistent_returns_the_result_with_the_reason(good_session, tmp_path):
    d = tmp_path / "session"
    shutil.copytree(good_session, d)
    _typo_t_x(d)
    r = run_cli(["calibrate", d / "session.yaml", "--json", "--allow-inconsistent"])
    assert r.code == 0
    doc = json.loads(r.out)
    assert any("--allow-inconsistent" in w and "shot_02.png" in w for w in doc["warnings"])


def test_log_warnings_carry_the_command_prefix(good_session, tmp_path):
    """A warning logged while reading (an unknown key in the flange file) reaches stderr of a
    real run with the same ``flangecal <command>: warning:`` prefix as the command's own."""
    import subprocess
    import sys

    flange = tmp_path / "flange.yaml"
    flange.write_text((good_session / "flange.yaml").read_text() + "note: machined 2024\n")
    image = sorted((good_session / "images").iterdir())[0]
    run = subprocess.run([sys.executable, "-m", "flangecal", "pose", str(image), "--camera",
                          str(good_session / "camera.yaml"), "--flange", str(flange)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    warning = [line for line in run.stderr.splitlines() if "note" in line]
    assert len(warning) == 1 and warning[0].startswith("flangecal pose: warning: "), run.stderr
