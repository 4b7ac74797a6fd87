"""Kinematic models: FK against published RobotStudio poses, both DH conventions against an
independent composition of elementary transforms, twists/Jacobians against finite differences."""

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from flangecal.errors import InputError
from flangecal.geometry import transforms as tf
from flangecal.robots.kinematics import (DHJoint, KinematicModel, PRESETS,
                                         read_kinematics)

# A copy of ../shared/data/irb1410_robotstudio_poses.csv (its header names the public source).
DATA = Path(__file__).resolve().parent / "data" / "irb1410_robotstudio_poses.csv"


def _csv():
    return np.loadtxt(DATA, delimiter=",", comments="#", skiprows=6)


def _rot(axis, deg):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    return T


def _trans(axis, d):
    T = np.eye(4)
    T["xyz".index(axis), 3] = d
    return T


def test_irb1400_preset_reproduces_robotstudio_rows():
    rows = _csv()
    model = read_kinematics("abb_irb1400")
    flange2base = model.flange2base(rows[:, :6])
    for i, row in enumerate(rows):
        reading = tf.transform_from(tf.matrix_from_quaternion(row[9:13]), row[6:9])
        rot_deg, trans_mm = tf.transform_errors(flange2base[i], reading)
        if i == 4:
            # Row 5 is off by ~5 mm in the published data (a rounded joint value, see the CSV).
            assert 4.0 < trans_mm < 6.0
            continue
        # Joint readings are printed to 0.01°, which alone explains a few mdeg of rotation.
        assert trans_mm <= 0.08, (i + 1, trans_mm)
        assert rot_deg <= 0.005, (i + 1, rot_deg)


def test_vectorised_equals_single():
    model = read_kinematics("abb_irb1400")
    q = _csv()[:, :6]
    batch = model.flange2base(q)
    assert batch.shape == (len(q), 4, 4)
    for i in range(len(q)):
        np.testing.assert_allclose(model.flange2base(q[i]), batch[i], atol=1e-12)


def _random_model(rng, convention, coupling="none"):
    joints = tuple(DHJoint(rng.choice([-90.0, 0.0, 90.0]) + rng.normal(scale=3),
                           rng.uniform(-300, 300), rng.uniform(-300, 300), rng.uniform(-180, 180))
                   for _ in range(6))
    tool0 = tf.transform_from(tf.random_rotation(rng), rng.normal(scale=50, size=3))
    return KinematicModel("random", joints, convention, coupling, tool0)


@pytest.mark.parametrize("convention", ["modified_dh", "standard_dh"])
def test_fk_matches_elementary_composition(convention):
    rng = np.random.default_rng(3)
    model = _random_model(rng, convention, "abb_parallelogram")
    q = rng.uniform(-120, 120, size=6)
    theta = q + [j.theta_offset for j in model.joints]
    theta[2] = q[2] - q[1] + model.joints[2].theta_offset
    T = np.eye(4)
    for th, j in zip(theta, model.joints):
        if convention == "modified_dh":
            T = T @ _rot("x", j.alpha) @ _trans("x", j.a) @ _rot("z", th) @ _trans("z", j.d)
        else:
            T = T @ _rot("z", th) @ _trans("z", j.d) @ _trans("x", j.a) @ _rot("x", j.alpha)
    np.testing.assert_allclose(model.flange2base(q), T @ model.tool0, atol=1e-9)


@pytest.mark.parametrize("convention", ["modified_dh", "standard_dh"])
def test_point_jacobian_matches_finite_differences(convention):
    rng = np.random.default_rng(11)
    model = _random_model(rng, convention, "abb_parallelogram")
    q = rng.uniform(-90, 90, size=(3, 6))
    point = np.array([30.0, -20.0, 80.0])
    J = model.point_jacobian(q, point)
    h = 1e-5
    for n in range(len(q)):
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = h
            num = (tf.transform_points(model.flange2base(q[n] + dq), point)
                   - tf.transform_points(model.flange2base(q[n] - dq), point))[0] / (2 * h)
            np.testing.assert_allclose(J[n, :, k], num, atol=1e-6)


def test_parallelogram_reading_two_translates_the_forearm():
    model = read_kinematics("abb_irb1400")
    q = np.array([10.0, 20.0, 5.0, 30.0, 40.0, 50.0])
    tw = model.reading_twists(q)
    np.testing.assert_allclose(tw[1, :3], 0.0, atol=1e-12)
    np.testing.assert_allclose(tw[0], [0, 0, 1, 0, 0, 0], atol=1e-12)
    R = model.flange2base(q)[:3, :3]
    q2 = q.copy()
    q2[1] += 7.0
    np.testing.assert_allclose(model.flange2base(q2)[:3, :3], R, atol=1e-12)


def test_yaml_round_trip_and_tool0(tmp_path):
    rng = np.random.default_rng(5)
    model = _random_model(rng, "standard_dh")
    path = tmp_path / "arm.yaml"
    path.write_text(yaml.safe_dump(model.to_dict()))
    back = read_kinematics(path)
    q = rng.uniform(-90, 90, size=(4, 6))
    np.testing.assert_allclose(back.flange2base(q), model.flange2base(q), atol=1e-9)
    no_tool = KinematicModel("x", model.joints, "standard_dh", "none", None)
    np.testing.assert_allclose(model.flange2base(q), no_tool.flange2base(q) @ model.tool0,
                               atol=1e-9)
    assert set(PRESETS) >= {"abb_irb1400"}


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.update(convention="dh_craig"), "convention"),
    (lambda d: d.update(coupling="belt"), "coupling"),
    (lambda d: d["joints"][2].pop("a"), r"joints\[2\]\.a"),
    (lambda d: d["joints"][1].update(d="abc"), r"joints\[1\]\.d"),
    (lambda d: d.update(tool0=[[1, 0], [0, 1]]), "tool0"),
    (lambda d: d.update(joints=[]), "joints"),
])
def test_bad_kinematic_files_name_the_field(tmp_path, mutate, match):
    d = read_kinematics("abb_irb1400").to_dict()
    mutate(d)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(InputError, match=match) as exc:
        read_kinematics(path)
    assert "bad.yaml" in str(exc.value)


def test_unknown_preset_is_one_sentence():
    with pytest.raises(InputError, match="neither a preset"):
        read_kinematics("abb_irb9999")
    with pytest.raises(InputError, match="expected"):
        read_kinematics("abb_irb1400").flange2base(np.zeros(5))
