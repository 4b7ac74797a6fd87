"""Exports of a calibration result in the formats other robot tools read.

Every writer takes the two calibrated transforms of a ``flangecal.result/1`` document and writes
one text file that a robot controller, ROS or a spreadsheet can load without conversion:

=========================  ===================================================================
file                       reader / convention
=========================  ===================================================================
``ros1_static_tf.launch``  ROS 1 ``tf2_ros static_transform_publisher`` (XML launch);
                           ``x y z`` in **metres**, quaternion in ROS order ``qx qy qz qw``
``ros2_static_tf.launch.py`` ROS 2 Python launch of the same two static transforms
``ros_static_tf.yaml``     parent/child frame ids, translation (m), rotation ``x y z w``
``easy_handeye.yaml``      easy_handeye (ROS 1) eye-on-hand calibration file
``easy_handeye2.yaml``     easy_handeye2 (ROS 2) eye-in-hand calibration file
``flangecal_cell.mod``     ABB RAPID module: ``PERS tooldata`` (camera as a tool of the vision
                           robot, mm + quaternion q1..q4 scalar first) and ``PERS wobjdata``
                           (the target robot's base as a work object of the vision robot)
``flangecal_cell.dat``     KUKA KRL data list: ``FRAME {X, Y, Z, A, B, C}`` (mm, degrees,
                           ``R = Rz(A) Ry(B) Rx(C)``)
``flangecal_cell.script``  URScript poses ``p[x, y, z, rx, ry, rz]`` (metres, rotation vector
                           in radians)
``cam2vflange.csv`` etc.   the plain 4×4 matrices, mm, row-major, one row per line
=========================  ===================================================================

Convention
----------
``cam2vflange`` is the camera (OpenCV optical frame: x right, y down, z forward) expressed in the
vision robot's flange frame (tool0); in tf terms parent = flange, child = camera. ``tbase2vbase``
is the target robot's base expressed in the vision robot's base; parent = vision base, child =
target base. A tf ``static_transform_publisher`` with ``parent child`` publishes exactly
``child2parent``, so both transforms go in unchanged. docs/exports.md states every format.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._io import atomic_write_text
from .errors import InputError
from .geometry.transforms import (
    check_transform,
    euler_zyx_deg_from_matrix,
    quaternion_from_matrix,
    rotvec_from_matrix,
)

log = logging.getLogger(__name__)


#: The files :func:`write_exports` writes, in its order (the ``--out`` overwrite check reads it).
EXPORT_FILES = ("ros1_static_tf.launch", "ros2_static_tf.launch.py", "ros_static_tf.yaml",
                "easy_handeye.yaml", "easy_handeye2.yaml", "flangecal_cell.mod",
                "flangecal_cell.dat", "flangecal_cell.script", "cam2vflange.csv",
                "tbase2vbase.csv")


@dataclass(frozen=True)
class FrameNames:
    """tf frame ids used by the ROS exports (override them to match your URDF)."""

    vision_base: str = "vision_base_link"
    vision_flange: str = "vision_tool0"
    camera: str = "camera_optical_frame"
    target_base: str = "target_base_link"


def _num(x: float) -> str:
    """A float with enough digits that a round trip is exact to ~1e-12 relative, always written
    as a float literal: with a decimal point in the mantissa (YAML 1.1 readers, PyYAML and
    rosparam among them, read ``1e-10`` as a string and ``5`` as an integer, which ROS 2
    message fields refuse), and an exponent with its sign (``%g`` gives one)."""
    v = float(x)
    if v == 0.0:
        v = 0.0  # no "-0"
    text = f"{v:.12g}"
    mantissa, e, exponent = text.partition("e")
    if "." not in mantissa and mantissa.lstrip("-").isdigit():
        mantissa += ".0"
    return mantissa + e + exponent


def _result_transforms(result_doc: dict) -> dict[str, np.ndarray]:
    out = {}
    for key in ("cam2vflange", "tbase2vbase"):
        if key not in result_doc or result_doc[key] is None:
            raise InputError(f"result document: missing field '{key}' (a 4×4 matrix, mm).")
        out[key] = check_transform(result_doc[key], f"result document field '{key}'")
    return out


def provenance(result_doc: dict) -> str:
    """One ASCII line saying where the numbers come from: version, method, 1σ of each result."""
    from . import __version__

    parts = [f"flangecal {__version__}, method {result_doc.get('method', '?')}"]
    std = result_doc.get("std") or {}
    for key in ("cam2vflange", "tbase2vbase"):
        s = std.get(key) or {}
        r, t = s.get("rotation_deg"), s.get("translation_mm")
        if r is not None and t is not None:
            # ASCII only: robot controllers read their files as Latin-1 or plain ASCII
            parts.append(f"{key} 1 sigma {float(r):.4f} deg / {float(t):.3f} mm")
    return "; ".join(parts)


def ros_pose(a2b) -> tuple[np.ndarray, np.ndarray]:
    """Translation in metres and quaternion ``(x, y, z, w)`` (ROS order) of ``a2b`` (mm).

    Parameters
    ----------
    a2b : ndarray, shape (4, 4)
        Transform in mm.

    Returns
    -------
    xyz_m : ndarray, shape (3,)
        Translation in **metres**.
    quat_xyzw : ndarray, shape (4,)
        Unit quaternion in ROS order (vector part first, scalar last), ``w >= 0``.
    """
    T = check_transform(a2b)
    q_wxyz = quaternion_from_matrix(T[:3, :3])
    return T[:3, 3] / 1000.0, np.concatenate([q_wxyz[1:], q_wxyz[:1]])


def _links(tr: dict[str, np.ndarray], frames: FrameNames) -> list[tuple[str, str, str, np.ndarray]]:
    """(name, parent, child, child2parent) for the two calibrated links."""
    return [
        ("cam2vflange", frames.vision_flange, frames.camera, tr["cam2vflange"]),
        ("tbase2vbase", frames.vision_base, frames.target_base, tr["tbase2vbase"]),
    ]


# --------------------------------------------------------------------------------------------
# ROS
def ros1_launch_text(result_doc: dict, frames: FrameNames = FrameNames()) -> str:
    """ROS 1 XML launch file with one ``static_transform_publisher`` per calibrated link.

    Convention
    ----------
    ``args="x y z qx qy qz qw parent child"``: metres, ROS quaternion order, the pose of
    ``child`` in ``parent``.
    """
    tr = _result_transforms(result_doc)
    lines = ['<?xml version="1.0"?>',
             f"<!-- {provenance(result_doc)} -->",
             "<!-- flangecal calibration: static tf of the calibrated cell.",
             "     args = x y z (metres) qx qy qz qw (ROS order) parent_frame child_frame -->",
             "<launch>"]
    for name, parent, child, T in _links(tr, frames):
        xyz, q = ros_pose(T)
        args = " ".join(_num(v) for v in (*xyz, *q))
        lines.append(f'  <node pkg="tf2_ros" type="static_transform_publisher" '
                     f'name="flangecal_{name}" args="{args} {parent} {child}"/>')
    lines.append("</launch>")
    return "\n".join(lines) + "\n"


def ros2_launch_text(result_doc: dict, frames: FrameNames = FrameNames()) -> str:
    """ROS 2 Python launch file (``tf2_ros static_transform_publisher`` with named arguments).

    Convention
    ----------
    ``--x --y --z`` in metres, ``--qx --qy --qz --qw`` (ROS order), ``--frame-id`` = parent,
    ``--child-frame-id`` = child; the pose of the child in the parent.
    """
    tr = _result_transforms(result_doc)
    nodes = []
    for name, parent, child, T in _links(tr, frames):
        xyz, q = ros_pose(T)
        vals = dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), (*xyz, *q)))
        argv = ", ".join(f"'--{k}', '{_num(v)}'" for k, v in vals.items())
        nodes.append(
            "        Node(\n"
            "            package='tf2_ros',\n"
            "            executable='static_transform_publisher',\n"
            f"            name='flangecal_{name}',\n"
            f"            arguments=[{argv},\n"
            f"                       '--frame-id', '{parent}', '--child-frame-id', '{child}'],\n"
            "        ),")
    return ('"""flangecal calibration: static tf of the calibrated cell (metres, quaternion '
            'x y z w)."""\n'
            f"# {provenance(result_doc)}\n"
            "from launch import LaunchDescription\n"
            "from launch_ros.actions import Node\n\n\n"
            "def generate_launch_description():\n"
            "    return LaunchDescription([\n" + "\n".join(nodes) + "\n    ])\n")


def ros_yaml_text(result_doc: dict, frames: FrameNames = FrameNames()) -> str:
    """A plain YAML list of static transforms (parent, child, translation m, rotation xyzw)."""
    tr = _result_transforms(result_doc)
    lines = [f"# {provenance(result_doc)}",
             "# flangecal calibration as static transforms: the pose of child_frame_id in",
             "# frame_id; translation in metres, rotation quaternion in ROS order (x, y, z, w).",
             "transforms:"]
    for name, parent, child, T in _links(tr, frames):
        xyz, q = ros_pose(T)
        lines += [f"  - name: {name}",
                  f"    frame_id: {parent}",
                  f"    child_frame_id: {child}",
                  "    translation: {" + ", ".join(f"{k}: {_num(v)}" for k, v in zip("xyz", xyz))
                  + "}",
                  "    rotation: {" + ", ".join(f"{k}: {_num(v)}" for k, v in zip("xyzw", q)) + "}"]
    return "\n".join(lines) + "\n"


def easy_handeye_text(result_doc: dict, frames: FrameNames = FrameNames()) -> str:
    """easy_handeye (ROS 1) eye-on-hand calibration YAML: the camera pose in the effector frame.

    Convention
    ----------
    ``transformation`` is ``robot_effector_frame → tracking_base_frame`` as easy_handeye
    publishes it (parent = effector, child = camera), metres and ``qx qy qz qw``.
    """
    tr = _result_transforms(result_doc)
    xyz, q = ros_pose(tr["cam2vflange"])
    vals = dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), (*xyz, *q)))
    # the layout of easy_handeye's HandeyeCalibration.to_dict: 'parameters' (the keyword
    # arguments of HandeyeCalibrationParameters, which its loader passes on as they are) and
    # 'transformation'; the file name (~/.ros/easy_handeye/<namespace>.yaml) is the namespace's
    return ("# flangecal hand-eye result in easy_handeye's format (metres, quaternion x y z w)\n"
            f"# {provenance(result_doc)}\n"
            "parameters:\n"
            "  namespace: /flangecal_eye_on_hand/\n"
            "  move_group_namespace: /\n"
            "  move_group: manipulator\n"
            "  eye_on_hand: true\n"
            f"  robot_base_frame: {frames.vision_base}\n"
            f"  robot_effector_frame: {frames.vision_flange}\n"
            f"  tracking_base_frame: {frames.camera}\n"
            "  tracking_marker_frame: target_flange\n"
            "transformation:\n" + "".join(f"  {k}: {_num(v)}\n" for k, v in vals.items()))


def easy_handeye2_text(result_doc: dict, frames: FrameNames = FrameNames()) -> str:
    """easy_handeye2 (ROS 2) eye-in-hand calibration YAML (same transform as easy_handeye)."""
    tr = _result_transforms(result_doc)
    xyz, q = ros_pose(tr["cam2vflange"])
    return ("# flangecal hand-eye result in easy_handeye2's format (metres, quaternion x y z w)\n"
            f"# {provenance(result_doc)}\n"
            "parameters:\n"
            "  name: flangecal\n"
            "  calibration_type: eye_in_hand\n"
            f"  robot_base_frame: {frames.vision_base}\n"
            f"  robot_effector_frame: {frames.vision_flange}\n"
            f"  tracking_base_frame: {frames.camera}\n"
            "  tracking_marker_frame: target_flange\n"
            "transform:\n"
            "  translation:\n" + "".join(f"    {k}: {_num(v)}\n" for k, v in zip("xyz", xyz))
            + "  rotation:\n" + "".join(f"    {k}: {_num(v)}\n" for k, v in zip("xyzw", q)))


# --------------------------------------------------------------------------------------------
# robot controllers
def _rapid_pose(T: np.ndarray) -> str:
    q = quaternion_from_matrix(T[:3, :3])
    return ("[[" + ",".join(_num(v) for v in T[:3, 3]) + "],["
            + ",".join(_num(v) for v in q) + "]]")


def rapid_module_text(result_doc: dict, tool_mass_kg: float = 1.0,
                      tool_cog_mm: tuple[float, float, float] = (0.0, 0.0, 50.0)) -> str:
    """ABB RAPID module with the camera as ``tooldata`` and the target base as ``wobjdata``.

    Parameters
    ----------
    result_doc : dict
        ``flangecal.result/1`` document.
    tool_mass_kg, tool_cog_mm : float, tuple of 3 floats
        Load data of the camera tool (``tload``); the calibration does not measure it, so set
        the real values (a RAPID tool needs a mass > 0).

    Convention
    ----------
    ``tframe`` = ``cam2vflange``: ``trans`` in mm, ``rot`` quaternion ``[q1, q2, q3, q4]``
    scalar first, the camera's optical frame in the flange (tool0) frame. ``uframe`` of
    ``wobjTargetBase`` = ``tbase2vbase``: the target robot's base in the vision robot's base
    (= world frame when the vision robot's base frame is the world frame); ``oframe`` identity.
    """
    if not tool_mass_kg > 0:
        raise InputError(f"RAPID export: tool_mass_kg is {tool_mass_kg}, expected > 0 kg.")
    tr = _result_transforms(result_doc)
    cog = ",".join(_num(v) for v in tool_cog_mm)
    return ("MODULE FlangecalCell\n"
            "  ! flangecal calibration. tCamera: camera optical frame in tool0 (mm, quaternion\n"
            "  ! q1..q4 scalar first). Set the tool load (mass kg, centre of gravity mm).\n"
            "  ! wobjTargetBase: target robot base in the vision robot's base/world frame.\n"
            f"  ! {provenance(result_doc)}\n"
            f"  PERS tooldata tCamera:=[TRUE,{_rapid_pose(tr['cam2vflange'])},"
            f"[{_num(tool_mass_kg)},[{cog}],[1,0,0,0],0,0,0]];\n"
            f"  PERS wobjdata wobjTargetBase:=[FALSE,TRUE,\"\",{_rapid_pose(tr['tbase2vbase'])},"
            "[[0,0,0],[1,0,0,0]]];\n"
            "ENDMODULE\n")


def _kuka_frame(T: np.ndarray) -> str:
    a, b, c = euler_zyx_deg_from_matrix(T[:3, :3])
    vals = dict(zip("XYZABC", (*T[:3, 3], a, b, c)))
    return "{" + ",".join(f"{k} {_num(v)}" for k, v in vals.items()) + "}"


def kuka_dat_text(result_doc: dict) -> str:
    """KUKA KRL data list with the two transforms as ``FRAME`` variables.

    Convention
    ----------
    ``{X, Y, Z, A, B, C}``: mm and degrees, ``R = Rz(A) Ry(B) Rx(C)``. ``FC_CAMERA_TOOL`` is
    ``cam2vflange`` (use it as a ``TOOL_DATA`` entry of the vision robot); ``FC_TARGET_BASE`` is
    ``tbase2vbase`` (a ``BASE_DATA`` entry of the vision robot when its robroot is its world).
    """
    tr = _result_transforms(result_doc)
    return ("&ACCESS RVP\n"
            "DEFDAT FLANGECAL_CELL PUBLIC\n"
            ";flangecal calibration: mm, degrees, R = Rz(A) Ry(B) Rx(C)\n"
            f";{provenance(result_doc)}\n"
            f"DECL GLOBAL FRAME FC_CAMERA_TOOL={_kuka_frame(tr['cam2vflange'])}\n"
            f"DECL GLOBAL FRAME FC_TARGET_BASE={_kuka_frame(tr['tbase2vbase'])}\n"
            "ENDDAT\n")


def _ur_pose(T: np.ndarray) -> str:
    rv = rotvec_from_matrix(T[:3, :3])
    return "p[" + ", ".join(_num(v) for v in (*(T[:3, 3] / 1000.0), *rv)) + "]"


def urscript_text(result_doc: dict) -> str:
    """URScript definitions ``p[x, y, z, rx, ry, rz]`` (metres, rotation vector in radians).

    Convention
    ----------
    ``fc_camera_tcp`` = ``cam2vflange`` (usable with ``set_tcp``); ``fc_target_base`` =
    ``tbase2vbase`` (the target base as a feature in the vision robot's base).
    """
    tr = _result_transforms(result_doc)
    return ("# flangecal calibration: URScript poses p[x, y, z, rx, ry, rz] "
            "(m, rotation vector rad)\n"
            f"# {provenance(result_doc)}\n"
            f"global fc_camera_tcp = {_ur_pose(tr['cam2vflange'])}\n"
            f"global fc_target_base = {_ur_pose(tr['tbase2vbase'])}\n")


def matrix_csv_text(a2b) -> str:
    """The 4×4 matrix as CSV, four lines of four numbers (mm)."""
    T = check_transform(a2b)
    return "".join(",".join(_num(v) for v in row) + "\n" for row in T)


# --------------------------------------------------------------------------------------------
def write_exports(result_doc: dict, out_dir: str | os.PathLike,
                  frames: FrameNames = FrameNames()) -> list[Path]:
    """Write every export of a calibration result into ``out_dir`` (atomically, file by file).

    Parameters
    ----------
    result_doc : dict
        A ``flangecal.result/1`` document (``cam2vflange`` and ``tbase2vbase`` as 4×4 lists, mm).
    out_dir : path
        Directory (created if needed).
    frames : FrameNames
        tf frame ids for the ROS exports.

    Returns
    -------
    paths : list of Path
        The files written, in a fixed order.
    """
    tr = _result_transforms(result_doc)
    out = Path(out_dir)
    texts = {
        "ros1_static_tf.launch": ros1_launch_text(result_doc, frames),
        "ros2_static_tf.launch.py": ros2_launch_text(result_doc, frames),
        "ros_static_tf.yaml": ros_yaml_text(result_doc, frames),
        "easy_handeye.yaml": easy_handeye_text(result_doc, frames),
        "easy_handeye2.yaml": easy_handeye2_text(result_doc, frames),
        "flangecal_cell.mod": rapid_module_text(result_doc),
        "flangecal_cell.dat": kuka_dat_text(result_doc),
        "flangecal_cell.script": urscript_text(result_doc),
        "cam2vflange.csv": matrix_csv_text(tr["cam2vflange"]),
        "tbase2vbase.csv": matrix_csv_text(tr["tbase2vbase"]),
    }
    assert tuple(texts) == EXPORT_FILES  # one list of names for the writer and the checks
    paths = []
    for name, text in texts.items():
        p = out / name
        atomic_write_text(p, text)
        paths.append(p)
    log.debug("wrote %d exports to %s", len(paths), out)
    return paths
