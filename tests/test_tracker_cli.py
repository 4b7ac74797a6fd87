"""`flangecal tracker` and `flangecal base-link` end to end: JSON documents on good files, one
sentence and a non-zero exit on bad ones."""

import json

import numpy as np
import pytest

from flangecal.cli import main
from flangecal.geometry import transforms as tf
from flangecal.sim.tracker import dual_robot_cell, simulate_sweeps, write_tracker_csv

CELL = dual_robot_cell()


def _write(path, rng, base2tracker, smr, **kw):
    data = simulate_sweeps(rng, "abb_irb1400", base2tracker, smr, CELL["home_q"], **kw)
    write_tracker_csv(path, data)
    return data


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("trk")
    rng = np.random.default_rng(0)
    _write(d / "target.csv", rng, CELL["tbase2tracker"], CELL["smr_target"], n_points=20)
    _write(d / "vision.csv", rng, CELL["vbase2tracker"], CELL["smr_vision"], n_points=20)
    return d


def _run(capsys, argv):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("method", ["points", "single-axis"])
def test_tracker_json(files, capsys, method):
    code, out, err = _run(capsys, ["tracker", str(files / "target.csv"), "--kinematics",
                                   "abb_irb1400", "--method", method, "--json"])
    assert code == 0
    doc = json.loads(out)
    assert doc["format"] == "flangecal.tracker/1" and doc["method"] == method
    assert {"base2tracker", "smr_in_flange", "circles", "rms_mm", "std"} <= set(doc)
    assert {"rotation_deg", "translation_mm"} <= set(doc["std"])
    assert [c["joint"] for c in doc["circles"]] == [1, 3, 4]
    assert {"sweep", "joint", "center", "normal", "radius", "arc_deg", "rms_mm"} <= \
        set(doc["circles"][0])
    rot, trans = tf.transform_errors(np.array(doc["base2tracker"]), CELL["tbase2tracker"])
    assert rot < 0.02 and trans < 0.4


def test_tracker_text_and_options(files, capsys):
    code, out, _ = _run(capsys, ["tracker", str(files / "target.csv"), "--kinematics",
                                 "abb_irb1400", "--smr", *map(str, CELL["smr_target"]),
                                 "--noise", "0.02", "0.005", "--joint-noise", "0.001"])
    assert code == 0 and "base2tracker (points" in out and "(given)" in out


def test_flange_pose_columns_need_no_model(files, capsys, tmp_path):
    rng = np.random.default_rng(1)
    data = simulate_sweeps(rng, "abb_irb1400", CELL["tbase2tracker"], CELL["smr_target"],
                           CELL["home_q"], n_points=20)
    write_tracker_csv(tmp_path / "f.csv", data, "kuka", include_q=False)
    code, out, _ = _run(capsys, ["tracker", str(tmp_path / "f.csv"), "--pose-format", "kuka",
                                 "--json"])
    assert code == 0
    rot, trans = tf.transform_errors(np.array(json.loads(out)["base2tracker"]),
                                     CELL["tbase2tracker"])
    assert rot < 0.006 and trans < 0.15


def test_base_link_json(files, capsys):
    code, out, _ = _run(capsys, ["base-link", str(files / "target.csv"),
                                 str(files / "vision.csv"), "--kinematics", "abb_irb1400",
                                 "--json"])
    assert code == 0
    doc = json.loads(out)
    truth = tf.invert_transform(CELL["vbase2tracker"]) @ CELL["tbase2tracker"]
    rot, trans = tf.transform_errors(np.array(doc["tbase2vbase"]), truth)
    assert rot < 0.008 and trans < 0.2
    assert np.array(doc["cov"]).shape == (6, 6)
    assert doc["vision"]["format"] == "flangecal.tracker/1"


def _bad_sweeps(tmp_path, name, **kw):
    rng = np.random.default_rng(2)
    data = simulate_sweeps(rng, "abb_irb1400", CELL["tbase2tracker"], CELL["smr_target"],
                           CELL["home_q"], n_points=15, **kw)
    write_tracker_csv(tmp_path / name, data)
    return tmp_path / name


def _text_file(name, text):
    def make(tmp_path):
        (tmp_path / name).write_text(text)
        return tmp_path / name
    return make


def _flat_file(tmp_path):
    good = _bad_sweeps(tmp_path, "flat.csv")
    lines = good.read_text().splitlines()
    out = [lines[0]]
    for k, line in enumerate(lines[1:]):
        f = line.split(",")
        if f[0] == "j3":  # replace the joint-3 arc by a straight line of points
            f[2:5] = [f"{1000 + 10 * k:.6f}", "500.000000", "200.000000"]
        out.append(",".join(f))
    good.write_text("\n".join(out) + "\n")
    return good


@pytest.mark.parametrize("make, match, code", [
    (lambda p: _bad_sweeps(p, "short.csv", sweeps={1: (-40.0, 80.0), 3: (0.0, 0.1),
                                                   4: (-90.0, 180.0)}), "sweep 'j3'", 4),
    (_flat_file, "sweep 'j3'", 4),
    (lambda p: _bad_sweeps(p, "few.csv", sweeps={1: (-40.0, 80.0)}), "'j1'", 4),
    (_text_file("m.csv", "sweep,joint,x,y,z,q1,q2,q3,q4,q5,q6\na,1,1,2\n"), "line 2", 2),
    (_text_file("n.csv", "sweep,joint,x,y,z,q1,q2,q3,q4,q5,q6\na,1,1,NaN,3,0,0,0,0,0,0\n"),
     "field 'y'", 2),
])
def test_bad_files_one_sentence_nonzero_exit(tmp_path, capsys, make, match, code):
    path = make(tmp_path)
    got, out, err = _run(capsys, ["tracker", str(path), "--kinematics", "abb_irb1400"])
    assert got == code and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flangecal tracker: error:")
    assert match in lines[0] and "Traceback" not in err


def test_single_axis_too_few_sweeps(tmp_path, capsys):
    path = _bad_sweeps(tmp_path, "two.csv", sweeps={1: (-40.0, 80.0), 4: (-90.0, 180.0)})
    code, _, err = _run(capsys, ["tracker", str(path), "--kinematics", "abb_irb1400",
                                 "--method", "single-axis"])
    assert code == 4 and "too few sweeps" in err and "'j4'" in err


def test_joint_readings_need_a_model(files, capsys, tmp_path):
    rng = np.random.default_rng(3)
    data = simulate_sweeps(rng, "abb_irb1400", CELL["tbase2tracker"], CELL["smr_target"],
                           CELL["home_q"], n_points=10)
    write_tracker_csv(tmp_path / "q.csv", data, include_flange=False)
    code, _, err = _run(capsys, ["tracker", str(tmp_path / "q.csv")])
    assert code == 2 and "--kinematics" in err


def test_warnings_go_to_stderr_and_json_stays_clean(tmp_path, capsys):
    path = _bad_sweeps(tmp_path, "short_arc.csv", sweeps={1: (-40.0, 80.0), 3: (0.0, 12.0),
                                                          4: (-90.0, 180.0)})
    code, out, err = _run(capsys, ["tracker", str(path), "--kinematics", "abb_irb1400",
                                   "--json"])
    assert code == 0
    doc = json.loads(out)
    assert any("sweep 'j3'" in w and "12.0°" in w for w in doc["warnings"])
    assert "flangecal tracker: warning:" in err and "sweep 'j3'" in err
