"""Exports: parse every written file back (independent parsers, scipy rotations) to the matrices."""

from __future__ import annotations

import ast
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from flangecal.errors import InputError
from flangecal.export import FrameNames, write_exports

TOL = 1e-6


def _T(R: np.ndarray, t_mm) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t_mm
    return T


@pytest.fixture()
def result_doc():
    rng = np.random.default_rng(7)
    cam2vflange = _T(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), [60.2, 1.1, 104.3])
    # a large rotation (near 180°) exercises quaternion and Euler branches
    tbase2vbase = _T(Rotation.from_euler("ZYX", [179.3, -12.0, 3.5], degrees=True).as_matrix(),
                     [1702.5, -31.25, 4.0])
    return {"format": "flangecal.result/1", "cam2vflange": cam2vflange.tolist(),
            "tbase2vbase": tbase2vbase.tolist(), "method": "ml",
            "std": {"cam2vflange": {"rotation_deg": 0.0061, "translation_mm": 0.059},
                    "tbase2vbase": {"rotation_deg": 0.0013, "translation_mm": 0.029}}}


def _from_m_xyzw(xyz_m, q_xyzw) -> np.ndarray:
    q = np.asarray(q_xyzw, float)
    assert abs(np.linalg.norm(q) - 1) < 1e-9
    return _T(Rotation.from_quat(q).as_matrix(), np.asarray(xyz_m, float) * 1000.0)


def _check(T, ref):
    np.testing.assert_allclose(T, np.asarray(ref), atol=TOL, rtol=0)


def test_every_export_round_trips(tmp_path, result_doc):
    frames = FrameNames()
    paths = write_exports(result_doc, tmp_path / "exports", frames)
    names = {p.name: p for p in paths}
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths)
    cam, base = result_doc["cam2vflange"], result_doc["tbase2vbase"]
    child_ref = {frames.camera: (frames.vision_flange, cam), frames.target_base: (frames.vision_base, base)}

    # ROS 1 launch: args = x y z qx qy qz qw parent child
    root = ET.parse(names["ros1_static_tf.launch"]).getroot()
    nodes = root.findall("node")
    assert len(nodes) == 2
    for node in nodes:
        assert node.get("pkg") == "tf2_ros" and node.get("type") == "static_transform_publisher"
        a = node.get("args").split()
        parent, ref = child_ref[a[8]]
        assert a[7] == parent
        _check(_from_m_xyzw([float(v) for v in a[:3]], [float(v) for v in a[3:7]]), ref)

    # ROS 2 launch: parse the Python source, read the Node(arguments=[...]) lists
    tree = ast.parse(names["ros2_static_tf.launch.py"].read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "Node"]
    assert len(calls) == 2
    for call in calls:
        kw = {k.arg: ast.literal_eval(k.value) for k in call.keywords}
        argv = kw["arguments"]
        opts = dict(zip(argv[::2], argv[1::2]))
        parent, ref = child_ref[opts["--child-frame-id"]]
        assert opts["--frame-id"] == parent
        xyz = [float(opts[f"--{k}"]) for k in "xyz"]
        q = [float(opts[f"--{k}"]) for k in ("qx", "qy", "qz", "qw")]
        _check(_from_m_xyzw(xyz, q), ref)

    # plain ROS YAML
    doc = yaml.safe_load(names["ros_static_tf.yaml"].read_text())
    for tf in doc["transforms"]:
        parent, ref = child_ref[tf["child_frame_id"]]
        assert tf["frame_id"] == parent
        _check(_from_m_xyzw([tf["translation"][k] for k in "xyz"],
                            [tf["rotation"][k] for k in "xyzw"]), ref)

    # easy_handeye (ROS 1) and easy_handeye2
    eh = yaml.safe_load(names["easy_handeye.yaml"].read_text())
    # easy_handeye loads the file by HandeyeCalibrationParameters(**doc["parameters"])
    assert set(eh) == {"parameters", "transformation"}
    assert set(eh["parameters"]) <= {"namespace", "move_group_namespace", "move_group",
                                     "eye_on_hand", "robot_base_frame", "robot_effector_frame",
                                     "tracking_base_frame", "tracking_marker_frame",
                                     "freehand_robot_movement"}
    assert eh["parameters"]["eye_on_hand"] is True
    assert eh["parameters"]["robot_effector_frame"] == frames.vision_flange
    assert eh["parameters"]["tracking_base_frame"] == frames.camera
    t = eh["transformation"]
    _check(_from_m_xyzw([t["x"], t["y"], t["z"]], [t["qx"], t["qy"], t["qz"], t["qw"]]), cam)
    eh2 = yaml.safe_load(names["easy_handeye2.yaml"].read_text())
    assert eh2["parameters"]["calibration_type"] == "eye_in_hand"
    tt = eh2["transform"]
    _check(_from_m_xyzw([tt["translation"][k] for k in "xyz"],
                        [tt["rotation"][k] for k in "xyzw"]), cam)

    # ABB RAPID: [[x,y,z],[q1,q2,q3,q4]] (mm, scalar-first quaternion)
    rapid = names["flangecal_cell.mod"].read_text()
    num = r"(-?[0-9.eE+-]+)"
    pose_re = r"\[\[" + ",".join([num] * 3) + r"\],\[" + ",".join([num] * 4) + r"\]\]"
    m_tool = re.search(r"PERS tooldata tCamera:=\[TRUE," + pose_re, rapid)
    m_wobj = re.search(r'PERS wobjdata wobjTargetBase:=\[FALSE,TRUE,"",' + pose_re, rapid)
    assert m_tool and m_wobj and rapid.startswith("MODULE") and "ENDMODULE" in rapid
    for m, ref in ((m_tool, cam), (m_wobj, base)):
        v = [float(g) for g in m.groups()]
        q_wxyz = v[3:]
        assert q_wxyz[0] >= 0
        _check(_T(Rotation.from_quat(q_wxyz[1:] + q_wxyz[:1]).as_matrix(), v[:3]), ref)

    # KUKA FRAME {X, Y, Z, A, B, C}: R = Rz(A) Ry(B) Rx(C), degrees
    krl = names["flangecal_cell.dat"].read_text()
    for var, ref in (("FC_CAMERA_TOOL", cam), ("FC_TARGET_BASE", base)):
        m = re.search(var + r"=\{X " + num + ",Y " + num + ",Z " + num + ",A " + num + ",B "
                      + num + ",C " + num + r"\}", krl)
        assert m, var
        v = [float(g) for g in m.groups()]
        Rz, Ry, Rx = (Rotation.from_euler(ax, ang, degrees=True).as_matrix()
                      for ax, ang in zip("zyx", v[3:]))
        _check(_T(Rz @ Ry @ Rx, v[:3]), ref)

    # URScript p[x, y, z, rx, ry, rz] in metres / radians
    ur = names["flangecal_cell.script"].read_text()
    for var, ref in (("fc_camera_tcp", cam), ("fc_target_base", base)):
        m = re.search(var + r" = p\[([^\]]+)\]", ur)
        v = [float(s) for s in m.group(1).split(",")]
        _check(_T(Rotation.from_rotvec(v[3:]).as_matrix(), np.array(v[:3]) * 1000.0), ref)

    # every commented format says where the numbers come from, with their 1σ
    for name in names:
        if not name.endswith(".csv"):
            text = names[name].read_text()
            assert "method ml" in text and "cam2vflange 1 sigma 0.0061 deg / 0.059 mm" in text, name
            if name.endswith((".mod", ".dat", ".script")):
                text.encode("ascii")  # controllers read Latin-1/ASCII files

    # plain CSV matrices
    _check(np.loadtxt(names["cam2vflange.csv"], delimiter=","), cam)
    _check(np.loadtxt(names["tbase2vbase.csv"], delimiter=","), base)


def test_custom_frame_names_are_used(tmp_path, result_doc):
    frames = FrameNames(vision_base="r2/base", vision_flange="r2/tool0", camera="cam",
                        target_base="r1/base")
    paths = write_exports(result_doc, tmp_path, frames)
    text = next(p for p in paths if p.name == "ros1_static_tf.launch").read_text()
    assert "r2/tool0 cam" in text and "r2/base r1/base" in text


def test_bad_result_document_is_refused(tmp_path, result_doc):
    with pytest.raises(InputError, match="tbase2vbase"):
        write_exports({"cam2vflange": result_doc["cam2vflange"]}, tmp_path)
    bad = dict(result_doc, cam2vflange=(np.eye(4) * 2).tolist())
    with pytest.raises(InputError, match="cam2vflange"):
        write_exports(bad, tmp_path)
    assert not any(tmp_path.iterdir())  # nothing half-written


def test_yaml_numbers_are_floats_for_round_values(tmp_path, result_doc):
    """YAML 1.1 readers (PyYAML, rosparam) read ``1e-10`` as a string and ``5`` as an int
    (which ROS 2 message fields refuse): every number of the YAML exports is a float literal,
    also for round and tiny values."""
    doc = dict(result_doc, cam2vflange=_T(np.eye(3), [1e-7, 0.0, 5000.0]).tolist())
    for p in write_exports(doc, tmp_path):
        if p.suffix != ".yaml":
            continue
        def walk(node):
            if isinstance(node, dict):
                for v in node.values():
                    yield from walk(v)
            elif isinstance(node, list):
                for v in node:
                    yield from walk(v)
            else:
                yield node
        data = yaml.safe_load(p.read_text())
        numbers = [v for v in walk(data) if not isinstance(v, (str, bool))]
        assert numbers and all(isinstance(v, float) for v in numbers), (p.name, numbers)
        strings = [v for v in walk(data) if isinstance(v, str)]
        for v in strings:  # no number read back as text
            with pytest.raises(ValueError):
                float(v)
