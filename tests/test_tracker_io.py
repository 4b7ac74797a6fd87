"""Tracker CSV reader/writer: round trips through every reading kind, grouping, and one-sentence
errors naming file, line and field."""

import numpy as np
import pytest

from flangecal.errors import InputError
from flangecal.metrology.tracker_io import TrackerData, read_tracker, write_tracker
from flangecal.robots.kinematics import read_kinematics
from flangecal.sim.tracker import dual_robot_cell, simulate_sweeps, write_tracker_csv


@pytest.fixture(scope="module")
def data():
    cell = dual_robot_cell()
    return simulate_sweeps(np.random.default_rng(0), "abb_irb1400", cell["tbase2tracker"],
                           cell["smr_target"], cell["home_q"], n_points=8)


@pytest.mark.parametrize("pose_format", ["abb", "kuka", "ur", "matrix"])
def test_round_trip(tmp_path, data, pose_format):
    path = tmp_path / "t.csv"
    write_tracker_csv(path, data, pose_format)
    back = read_tracker(path, pose_format)
    np.testing.assert_allclose(back.points, data.points, atol=1e-6)
    np.testing.assert_allclose(back.q, data.q, atol=1e-6)
    np.testing.assert_allclose(back.flange2base, data.flange2base, atol=1e-5)
    assert back.sweep == data.sweep
    assert [(s, j, len(i)) for s, j, i in back.sweeps()] == [("j1", 1, 8), ("j3", 3, 8),
                                                             ("j4", 4, 8)]
    assert back.lines[0] == 2


def test_q_only_and_flange_only(tmp_path, data):
    write_tracker(tmp_path / "q.csv", data, include_flange=False)
    write_tracker(tmp_path / "f.csv", data, include_q=False)
    q_only, f_only = read_tracker(tmp_path / "q.csv"), read_tracker(tmp_path / "f.csv")
    assert q_only.flange2base is None and f_only.q is None
    model = read_kinematics("abb_irb1400")
    np.testing.assert_allclose(model.flange2base(q_only.q), f_only.flange2base, atol=1e-5)


def test_general_poses_and_comments(tmp_path):
    path = tmp_path / "g.csv"
    path.write_text("# tracker export\nsweep,joint,x,y,z,q1,q2,q3,q4,q5,q6\n"
                    "p,,1001,2,3,0,0,0,0,0,0\np,0,1004,5,6,1,0,0,0,0,0\n")
    d = read_tracker(path)
    assert list(d.joint) == [0, 0] and d.lines.tolist() == [3, 4]


BAD = [
    ("sweep,joint,x,y,q1,q2,q3,q4,q5,q6\na,1,1,2,0,0,0,0,0,0\n", "no column 'z'"),
    ("sweep,joint,x,y,z\na,1,1,2,3\n", "no robot readings"),
    ("sweep,joint,x,y,z,q1,q2,q4\na,1,1,2,3,0,0,0\n", "without gaps"),
    ("sweep,joint,x,y,z,f_x,f_y,f_z,f_q1\na,1,1,2,3,0,0,0,1\n", "missing f_q2"),
    ("sweep,joint,x,y,z,q1,q2,q3,q4,q5,q6\na,1,1,nan,3,0,0,0,0,0,0\n", "line 2: field 'y'"),
    ("sweep,joint,x,y,z,q1,q2,q3,q4,q5,q6\na,1,1,2,3,0,0,abc,0,0,0\n", "line 2: field 'q3'"),
    ("sweep,joint,x,y,z,q1,q2,q3,q4,q5,q6\na,1,1,2,3,0,0,0,0,0\n", "line 2: 10 fields"),
    ("sweep,joint,x,y,z,q1,q2,q3,q4,q5,q6\na,1.5,1,2,3,0,0,0,0,0,0\n", "field 'joint'"),
    ("sweep,joint,x,y,z,q1,q2,q3,q4,q5,q6\na,1,1,2,3,0,0,0,0,0,0\na,3,1,2,3,0,0,0,0,0,0\n",
     "line 3: field 'joint' is 3 but sweep 'a'"),
    ("sweep,joint,x,y,z,q1,q2,q3,q4,q5,q6\n", "no measurement rows"),
    ("sweep,joint,x,y,z,f_x,f_y,f_z,f_q1,f_q2,f_q3,f_q4\na,1,1,2,3,0,0,0,0.9,0,0,0\n",
     "quaternion"),
]


@pytest.mark.parametrize("text, match", BAD)
def test_bad_files_are_one_sentence(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=match) as exc:
        read_tracker(path)
    msg = str(exc.value)
    assert "bad.csv" in msg and "\n" not in msg


def test_missing_file():
    with pytest.raises(InputError, match="does not exist"):
        read_tracker("/nonexistent/tracker.csv")


def test_trackerdata_needs_readings():
    with pytest.raises(InputError, match="readings"):
        TrackerData(np.zeros((2, 3)), ("a", "a"), np.zeros(2))
