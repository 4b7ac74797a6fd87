"""Session reader: session.yaml + shots.csv exactly as formats.md describes, and its errors."""

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from flangecal.calib.session import ReadingNoise, read_session
from flangecal.camera import CameraModel
from flangecal.errors import InputError
from flangecal.geometry.transforms import (POSE_FORMATS, exp_pose, pose_from_transform,
                                           random_transform, transform_from_pose)

CAMERA = CameraModel(np.array([[1600.0, 0, 640], [0, 1600, 480], [0, 0, 1]]),
                     np.array([-0.1, 0.05, 0, 0, 0]), 1280, 960)


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return [random_transform(rng, 800.0) for _ in range(n)], [random_transform(rng, 800.0)
                                                               for _ in range(n)]


def _write_session(tmp_path, pose_format="abb", roles=("calibrate", "", "validate"),
                   base_link=None, extra=None, rows=None, header=None, images=True):
    (tmp_path / "camera.yaml").write_text(CAMERA.to_opencv_yaml())
    (tmp_path / "images").mkdir(exist_ok=True)
    T, V = _poses(len(roles))
    fields = POSE_FORMATS[pose_format]
    if header is None:
        header = ["image", "role"] + [f"t_{f}" for f in fields] + [f"v_{f}" for f in fields]
    if rows is None:
        rows = []
        for i, role in enumerate(roles):
            name = f"images/shot_{i + 1:02d}.png"
            vals = list(pose_from_transform(T[i], pose_format)) + \
                list(pose_from_transform(V[i], pose_format))
            rows.append([name, role] + [repr(float(v)) for v in vals])
    if images:
        for r in rows:
            (tmp_path / r[0]).write_bytes(b"not really a png; the reader only checks existence")
    text = ",".join(header) + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n"
    (tmp_path / "shots.csv").write_text(text)
    doc = {"format": "flangecal.session/1", "camera": "camera.yaml", "flange": "paper",
           "pose_format": pose_format, "shots": "shots.csv",
           "tbase2vbase": base_link if base_link is not None else {"estimate": True}}
    if extra:
        doc.update(extra)
    (tmp_path / "session.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return tmp_path / "session.yaml", T, V


@pytest.mark.parametrize("pose_format", list(POSE_FORMATS))
def test_reads_every_pose_format(tmp_path, pose_format):
    path, T, V = _write_session(tmp_path, pose_format)
    s = read_session(path)
    assert s.pose_format == pose_format
    assert [x.role for x in s.shots] == ["calibrate", "calibrate", "validate"]  # default role
    for shot, t, v in zip(s.shots, T, V):
        np.testing.assert_allclose(shot.tflange2tbase, t, atol=1e-9)
        np.testing.assert_allclose(shot.vflange2vbase, v, atol=1e-9)
        assert shot.path.is_file() and shot.path.parent.name == "images"
    assert s.base_link.mode == "estimate"
    assert s.flange.name == "paper"
    np.testing.assert_allclose(s.camera.K, CAMERA.K)


def test_ur_is_in_metres(tmp_path):
    # UR poses are metres + rotation vector: a 0.8123 m reading is 812.3 mm
    path, T, _ = _write_session(tmp_path, "ur")
    s = read_session(path)
    x_m = float(pose_from_transform(T[0], "ur")[0])
    assert s.shots[0].tflange2tbase[0, 3] == pytest.approx(1000.0 * x_m)


def test_matrix_base_link_with_std_and_noise_options(tmp_path):
    Y = exp_pose([0.01, 0.02, 3.0, 1900.0, 5.0, -3.0])
    path, _, _ = _write_session(
        tmp_path, base_link={"matrix": Y.tolist(), "std": {"rotation_deg": 0.01,
                                                         "translation_mm": 0.05}},
        extra={"robots": {"target": {"kinematics": "abb_irb1400",
                                     "noise": {"rotation_deg": 0.004, "translation_mm": 0.03}},
                          "vision": {}}})
    s = read_session(path)
    assert s.base_link.mode == "matrix"
    np.testing.assert_allclose(s.base_link.matrix, Y, atol=1e-12)
    np.testing.assert_allclose(np.diag(s.base_link.cov),
                               [math.radians(0.01) ** 2] * 3 + [0.05 ** 2] * 3)
    assert s.robots["target"].noise == ReadingNoise(0.004, 0.03)
    assert s.robots["vision"].noise == ReadingNoise()
    assert s.robots["target"].kinematics == "abb_irb1400"
    np.testing.assert_allclose(s.robots["target"].noise.sigma6()[:3], math.radians(0.004))


def test_tracker_files_resolved_relative_to_session(tmp_path):
    (tmp_path / "trk").mkdir()
    for n in ("t.csv", "v.csv"):
        (tmp_path / "trk" / n).write_text("sweep,joint,x,y,z\n")
    path, _, _ = _write_session(tmp_path, base_link={"tracker": {
        "target": "trk/t.csv", "vision": "trk/v.csv", "smr_in_flange": {"target": [1, 2, 3]}}})
    s = read_session(path)
    assert s.base_link.tracker.target == tmp_path / "trk" / "t.csv"
    np.testing.assert_allclose(s.base_link.tracker.smr_in_flange["target"], [1, 2, 3])
    assert s.base_link.tracker.smr_in_flange["vision"] is None


def _error(tmp_path, **kw) -> str:
    path, _, _ = _write_session(tmp_path, **kw)
    with pytest.raises(InputError) as exc:
        read_session(path)
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_error_two_base_link_options(tmp_path):
    msg = _error(tmp_path, base_link={"estimate": True, "matrix": np.eye(4).tolist()})
    assert "tbase2vbase" in msg and "exactly one" in msg and "session.yaml" in msg


def test_error_base_link_std_and_cov_together(tmp_path):
    msg = _error(tmp_path, base_link={"matrix": np.eye(4).tolist(),
                                      "std": {"rotation_deg": 0.01, "translation_mm": 0.05},
                                      "cov": np.eye(6).tolist()})
    assert "both 'std' and 'cov'" in msg and "session.yaml" in msg


def test_error_unknown_kinematics_preset(tmp_path):
    msg = _error(tmp_path, extra={"robots": {"target": {"kinematics": "kuka_kr6"}}})
    assert "field 'robots.target.kinematics' is 'kuka_kr6'" in msg and "abb_irb1400" in msg
    assert "session.yaml" in msg


def test_error_no_base_link_option(tmp_path):
    msg = _error(tmp_path, base_link={})
    assert "exactly one" in msg and "none" in msg


def test_error_estimate_not_true(tmp_path):
    assert "expected true" in _error(tmp_path, base_link={"estimate": "yes"})


def test_error_missing_tracker_file(tmp_path):
    msg = _error(tmp_path, base_link={"tracker": {"target": "a.csv", "vision": "b.csv"}})
    assert "tracker.target" in msg and "does not exist" in msg


def test_error_bad_matrix(tmp_path):
    M = np.eye(4)
    M[0, 0] = 2.0
    assert "rotation" in _error(tmp_path, base_link={"matrix": M.tolist()})
    assert "4×4" in _error(tmp_path, base_link={"matrix": [[1, 0, 0], [0, 1, 0]]})


def test_error_unknown_role(tmp_path):
    msg = _error(tmp_path, roles=("calibrate", "test"))
    assert "line 3" in msg and "role is 'test'" in msg and "shots.csv" in msg


def test_error_missing_column(tmp_path):
    fields = POSE_FORMATS["abb"]
    header = ["image", "role"] + [f"t_{f}" for f in fields] + [f"v_{f}" for f in fields[:-1]]
    rows = [["images/a.png", "calibrate"] + ["0"] * 3 + ["1", "0", "0", "0"] + ["0"] * 6]
    msg = _error(tmp_path, header=header, rows=rows)
    assert "missing column 'v_q4'" in msg


def test_error_nan_field(tmp_path):
    fields = POSE_FORMATS["abb"]
    header = ["image"] + [f"t_{f}" for f in fields] + [f"v_{f}" for f in fields]
    rows = [["images/a.png", "nan", "0", "0", "1", "0", "0", "0", "0", "0", "0", "1", "0", "0",
             "0"]]
    msg = _error(tmp_path, header=header, rows=rows)
    assert "line 2" in msg and "t_x" in msg and "finite" in msg


def test_error_non_unit_quaternion(tmp_path):
    fields = POSE_FORMATS["abb"]
    header = ["image"] + [f"t_{f}" for f in fields] + [f"v_{f}" for f in fields]
    rows = [["images/a.png", "0", "0", "0", "1", "0", "0", "0", "0", "0", "0", "0.9", "0", "0",
             "0"]]
    msg = _error(tmp_path, header=header, rows=rows)
    assert "line 2" in msg and "quaternion" in msg and "vision" in msg


def test_error_missing_image(tmp_path):
    path, _, _ = _write_session(tmp_path, images=False)
    with pytest.raises(InputError, match="image file .* does not exist"):
        read_session(path)


def test_error_no_calibrate_shot(tmp_path):
    assert "role 'calibrate'" in _error(tmp_path, roles=("validate",))


def test_error_unknown_pose_format_and_format(tmp_path):
    path, _, _ = _write_session(tmp_path)
    doc = yaml.safe_load(path.read_text())
    doc["pose_format"] = "fanuc"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError, match="pose_format.*fanuc"):
        read_session(path)
    doc["pose_format"] = "abb"
    doc["format"] = "flangecal.session/9"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError, match="flangecal.session/1"):
        read_session(path)


def test_error_missing_and_malformed_session(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_session(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera: [unclosed\n")
    with pytest.raises(InputError, match="not valid YAML"):
        read_session(bad)


def test_error_noise_must_be_positive(tmp_path):
    msg = _error(tmp_path, extra={"robots": {"vision": {"noise": {"rotation_deg": -1}}}})
    assert "robots.vision.noise.rotation_deg" in msg


def test_shots_transform_consistency(tmp_path):
    # the reader's transforms are the pose-format readers' (one source of truth)
    path, T, _ = _write_session(tmp_path, "kuka")
    s = read_session(path)
    vals = pose_from_transform(T[1], "kuka")
    np.testing.assert_allclose(s.shots[1].tflange2tbase, transform_from_pose(vals, "kuka"),
                               atol=1e-12)


def test_unit_checks_leave_real_sessions_alone(tmp_path):
    """A shared-world-frame base link (the identity) and a still vision robot whose kuka angles
    are all near zero are real cells, not unit slips: both are read."""
    path, _, _ = _write_session(tmp_path, base_link={"matrix": np.eye(4).tolist()})
    assert read_session(path).base_link.mode == "matrix"
    T, _ = _poses(3, seed=4)
    still = [0.5, -0.2, 0.1]  # degrees: the vision flange almost aligned with its base
    header = ["image", "role"] + [f"{p}_{f}" for p in "tv" for f in POSE_FORMATS["kuka"]]
    rows = [[f"images/k_{i}.png", "calibrate"] + [repr(float(v)) for v in pose_from_transform(
        t, "kuka")] + ["900.0", "0.0", "1100.0"] + still for i, t in enumerate(T)]
    path, _, _ = _write_session(tmp_path, "kuka", rows=rows, header=header)
    s = read_session(path)
    np.testing.assert_allclose(s.shots[0].tflange2tbase, T[0], atol=1e-9)


def test_unit_slips_over_the_whole_file(tmp_path):
    """Metres in a millimetre format and radians in kuka are found over all rows at once."""
    T, V = _poses(3, seed=5)
    header = ["image", "role"] + [f"{p}_{f}" for p in "tv" for f in POSE_FORMATS["kuka"]]
    rows = []
    for i, (t, v) in enumerate(zip(T, V)):
        tv, vv = pose_from_transform(t, "kuka"), pose_from_transform(v, "kuka")
        tv[3:], vv[3:] = np.radians(tv[3:]), np.radians(vv[3:])
        rows.append([f"images/r_{i}.png", "calibrate"] + [repr(float(x)) for x in [*tv, *vv]])
    path, _, _ = _write_session(tmp_path, "kuka", rows=rows, header=header)
    with pytest.raises(InputError, match="radians by mistake"):
        read_session(path)
    for r in rows:  # back to degrees, the target's positions to metres
        r[5:8] = [repr(math.degrees(float(x))) for x in r[5:8]]
        r[11:14] = [repr(math.degrees(float(x))) for x in r[11:14]]
        r[2:5] = [repr(float(x) / 1000.0) for x in r[2:5]]
    path, _, _ = _write_session(tmp_path, "kuka", rows=rows, header=header)
    with pytest.raises(InputError,
                       match=r"every position t_x t_y t_z is within .*\(metres by mistake"):
        read_session(path)


def test_windows_image_paths_are_read(tmp_path):
    """A shots.csv written on Windows (images\\shot_01.png) names the same files."""
    path, T, _ = _write_session(tmp_path)
    shots = tmp_path / "shots.csv"
    shots.write_text(shots.read_text().replace("images/", "images\\"))
    s = read_session(path)
    assert [x.path for x in s.shots] == [tmp_path / "images" / f"shot_{i:02d}.png"
                                         for i in (1, 2, 3)]
    np.testing.assert_allclose(s.shots[0].tflange2tbase, T[0], atol=1e-9)


def test_a_preset_name_is_not_looked_up_in_the_working_directory(tmp_path, monkeypatch):
    # 'flange: paper' beside a folder (or file) called 'paper' in the working directory, e.g.
    # the output of 'flangecal simulate --out paper': the preset, not that path
    (tmp_path / "cell").mkdir()
    path, _, _ = _write_session(tmp_path / "cell")
    work = tmp_path / "work"
    (work / "paper").mkdir(parents=True)
    monkeypatch.chdir(work)
    assert read_session(path).flange.name == "paper"
    (work / "paper").rmdir()
    (work / "paper").write_text("not a flange\n")
    assert read_session(path).flange.name == "paper"
    # nor does a folder of that name beside the session hide the presets
    (path.parent / "paper").mkdir()
    (path.parent / "abb_irb1400").mkdir()
    s = read_session(_write_session(path.parent, extra={
        "robots": {"vision": {"kinematics": "abb_irb1400"}}})[0])
    assert s.flange.name == "paper" and s.robots["vision"].kinematics == "abb_irb1400"


def test_case_of_names_and_a_rounded_matrix_are_accepted(tmp_path):
    # KUKA users write t_A, t_B, t_C; a spreadsheet may capitalise a role; a matrix printed
    # with 4 decimals is orthonormal to ~1e-4 (a quaternion with 3 to ~1e-3: both accepted)
    fields = POSE_FORMATS["matrix"]
    header = ["Image", "ROLE"] + [f"T_{f.upper()}" for f in fields] + [f"v_{f}" for f in fields]
    T, V = _poses(3)
    rows = [[f"images/shot_{i + 1:02d}.png", role]
            + [f"{v:.4f}" for v in pose_from_transform(T[i], "matrix")]
            + [f"{v:.4f}" for v in pose_from_transform(V[i], "matrix")]
            for i, role in enumerate(["Calibrate", "calibrate", "VALIDATE"])]
    path, _, _ = _write_session(tmp_path, "matrix", header=header, rows=rows,
                                extra={"pose_format": "Matrix"})
    s = read_session(path)
    assert [x.role for x in s.shots] == ["calibrate", "calibrate", "validate"]
    for shot, t in zip(s.shots, T):
        R = shot.tflange2tbase[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)  # projected
        np.testing.assert_allclose(shot.tflange2tbase, t, atol=2e-3)


def test_a_rounded_base_link_matrix_is_projected_onto_a_rotation(tmp_path):
    Y = exp_pose([0.01, 0.02, 3.0, 1900.0, 5.0, -3.0])
    Y_scaled = Y.copy()
    Y_scaled[:3, :3] *= 1.0004  # 4 printed decimals' worth of error (orthonormality 8e-4)
    path, _, _ = _write_session(tmp_path, base_link={"matrix": Y_scaled.tolist()})
    M = read_session(path).base_link.matrix
    np.testing.assert_allclose(M[:3, :3].T @ M[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(M, Y, atol=1e-9)


def test_a_kinematics_file_beside_a_session_named_without_a_folder(tmp_path, monkeypatch):
    # "abb_irb1400" is also a preset: the file beside the session wins, however the session's
    # path is spelt
    path, _, _ = _write_session(tmp_path, extra={"robots": {"vision": {
        "kinematics": "abb_irb1400"}}})
    (tmp_path / "abb_irb1400").write_text("not: [a kinematic model\n")
    monkeypatch.chdir(tmp_path)
    for spelling in ("session.yaml", str(path)):
        s = read_session(spelling)
        kin = Path(s.robots["vision"].kinematics)
        assert kin.is_absolute() and kin == (tmp_path / "abb_irb1400").resolve()


def test_messages_quote_the_spelling_of_the_file(tmp_path):
    T, V = _poses(1)
    row = (["images/shot_01.png", "Calbrate"]
           + [repr(float(v)) for v in pose_from_transform(T[0], "abb")]
           + [repr(float(v)) for v in pose_from_transform(V[0], "abb")])
    path, _, _ = _write_session(tmp_path, rows=[row])
    with pytest.raises(InputError, match="role is 'Calbrate'"):
        read_session(path)
    from flangecal.calib.session import read_shots
    path, _, _ = _write_session(tmp_path)
    assert len(read_shots(tmp_path / "shots.csv", "ABB")) == 3
    with pytest.raises(InputError, match="pose_format 'abc' is unknown"):
        read_shots(tmp_path / "shots.csv", "abc")
