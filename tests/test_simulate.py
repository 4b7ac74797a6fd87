"""``flangecal simulate`` and the session writer: the folder reads back through the project's
own readers (session, camera, flange, kinematics, tracker) and agrees with truth.json."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from flangecal.calib.session import read_session
from flangecal.cli import main
from flangecal.errors import InputError
from flangecal.geometry.transforms import POSE_FORMATS, log_pose, transform_from_pose
from flangecal.metrology.tracker_io import read_tracker
from flangecal.robots.kinematics import read_kinematics
from flangecal.sim.cell import ReadingNoise, simulate_cell
from flangecal.sim.render import RenderOptions
from flangecal.sim.session_writer import read_truth, shots_csv_rows, write_session


@pytest.fixture(scope="module")
def paper_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "paper"
    assert main(["simulate", "--out", str(out), "--seed", "4"]) == 0
    return out


def test_paper_session_reads_back(paper_session, capsys):
    out = paper_session
    session = read_session(out / "session.yaml")
    truth = read_truth(out / "truth.json")
    assert truth["format"] == "flangecal.truth/1" and truth["preset"] == "paper" and truth["seed"] == 4
    assert [s.role for s in session.shots] == ["calibrate"] * 5 + ["validate"] * 2
    np.testing.assert_allclose(session.camera.K, truth["camera"]["K"])
    assert session.flange.thickness == 8.0 and session.base_link.mode == "tracker"
    sig_r = math.radians(truth["noise"]["pose_rot_deg"])
    sig_t = truth["noise"]["pose_trans_mm"]
    for shot, ts in zip(session.shots, truth["shots"]):
        assert shot.image == ts["image"]
        # readings = truth + reading noise: within 6σ per component
        for reading, true in ((shot.tflange2tbase, ts["tflange2tbase"]),
                              (shot.vflange2vbase, ts["vflange2vbase"])):
            d = log_pose(reading, np.asarray(true))
            assert np.abs(d[:3]).max() < 6 * sig_r and np.abs(d[3:]).max() < 6 * sig_t
        img = cv2.imread(str(shot.path), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.dtype == np.uint8
        assert img.shape[:2] == (session.camera.height, session.camera.width)
        # the flange face (bright) is where the truth says: a point on the face between the
        # centre and the bolt circle is much brighter than the image median
        f2c = np.asarray(ts["tflange2cam"])
        u, v = np.round(session.camera.project((f2c @ [0.0, -10.0, 0.0, 1.0])[None, :3])[0]).astype(int)
        assert img[v, u] > np.median(img) + 40
    kin = read_kinematics(str(out / "abb_irb1400.yaml"))
    ref = read_kinematics("abb_irb1400")
    q = np.array([10.0, 20.0, -5.0, 30.0, 40.0, 50.0])
    np.testing.assert_allclose(kin.flange2base(q), ref.flange2base(q), atol=1e-9)
    # tracker points are the SMR seen through the true base2tracker
    data = read_tracker(out / "tracker_target.csv", "abb")
    smr = np.asarray(truth["smr_in_flange"]["target"])
    pred = (truth["tbase2tracker"] @ np.array([kin.flange2base(qi) @ np.append(smr, 1) for qi in data.q]).T).T
    assert np.median(np.linalg.norm(pred[:, :3] - data.points, axis=1)) < 0.06


def test_non_empty_output_is_refused(paper_session, capsys):
    assert main(["simulate", "--out", str(paper_session)]) == InputError.exit_code
    err = capsys.readouterr().err
    assert "not empty" in err and "--force" in err and "Traceback" not in err


@pytest.mark.parametrize("pose_format", sorted(POSE_FORMATS))
def test_every_pose_format_round_trips(pose_format):
    cell = simulate_cell(np.random.default_rng(8), "paper", render=False)
    header, rows = shots_csv_rows(cell, pose_format)
    fields = POSE_FORMATS[pose_format]
    assert header == ["image", "role"] + [f"t_{f}" for f in fields] + [f"v_{f}" for f in fields]
    for s, row in zip(cell.shots, rows):
        vals = dict(zip(header, row))
        t = transform_from_pose({f: float(vals[f"t_{f}"]) for f in fields}, pose_format)
        v = transform_from_pose({f: float(vals[f"v_{f}"]) for f in fields}, pose_format)
        np.testing.assert_allclose(t, s.tflange2tbase_reading, atol=1e-8)
        np.testing.assert_allclose(v, s.vflange2vbase_reading, atol=1e-8)


def test_free_session_estimates_the_base_link(tmp_path):
    cell = simulate_cell(np.random.default_rng(9), "free", n_calibrate=3, n_validate=0,
                         noise=ReadingNoise(), seed=9)
    paths = write_session(cell, tmp_path / "free", pose_format="ur")
    session = read_session(paths["session"])
    assert session.base_link.mode == "estimate" and session.pose_format == "ur"
    assert "tracker" not in paths["session"].read_text()  # the sweeps are written but unused
    truth = json.loads(paths["truth"].read_text())
    assert truth["pose_format"] == "ur" and len(truth["shots"]) == 3
    with pytest.raises(InputError, match="render=False"):
        write_session(simulate_cell(np.random.default_rng(9), "free", render=False), tmp_path / "x")


def test_bad_shot_count_is_refused(tmp_path, capsys):
    assert main(["simulate", "--out", str(tmp_path / "x"), "--shots", "0"]) == InputError.exit_code
    assert "--shots is 0" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_known_matrix_base_link(tmp_path):
    cell = simulate_cell(np.random.default_rng(10), "paper", RenderOptions.clean(), n_calibrate=2,
                         n_validate=0, seed=10)
    paths = write_session(cell, tmp_path / "m", base_link="matrix")
    session = read_session(paths["session"])
    truth = read_truth(paths["truth"])
    assert session.base_link.mode == "matrix" and truth["base_link"] == "matrix"
    np.testing.assert_allclose(session.base_link.matrix, truth["tbase2vbase_given"], atol=1e-9)
    # the survey error is drawn with the stated 1σ (0.005°, 0.05 mm per axis): within 6σ
    d = log_pose(session.base_link.matrix, truth["tbase2vbase"])
    assert 0 < np.abs(d[:3]).max() < math.radians(6 * 0.005) and 0 < np.abs(d[3:]).max() < 6 * 0.05
    np.testing.assert_allclose(np.sqrt(np.diag(session.base_link.cov)),
                               [math.radians(0.005)] * 3 + [0.05] * 3)
    assert paths["tracker_target"].is_file()  # always written, even when not used
    with pytest.raises(InputError, match="base_link"):
        write_session(cell, tmp_path / "n", base_link="guess")
