"""Orchestration and the ``flangecal calibrate`` command.

Fast tests run the whole chain on a simulated cell's truth with synthetic edge observations
(an injected pose estimator); one end-to-end test renders a small paper-layout session with the
project's simulator and runs the command line on it.
"""

import json
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import pytest
import yaml

from flangecal import cli
from flangecal.calib.calibrate import (RESULT_FORMAT, calibrate, check_tracker_free_motion,
                                       result_document)
from flangecal.calib.joint import synthetic_observation
from flangecal.calib.session import BaseLinkSpec, ReadingNoise, RobotSpec, Session, Shot
from flangecal.errors import DegenerateError
from flangecal.geometry.transforms import (exp_pose, log_pose, matrix_from_rotvec,
                                           transform_errors, transform_from)
from flangecal.sim.cell import simulate_cell
from flangecal.vision.refine import refine_flange_pose

START_COV = np.diag([math.radians(0.1) ** 2] * 3 + [0.5 ** 2] * 3)


@dataclass
class FakePose:
    flange2cam: np.ndarray
    cov6: np.ndarray
    observation: object
    edge_offset_px: float
    rms_px: float
    missing_holes: tuple = field(default_factory=tuple)


def _in_memory(preset, seed, tmp_path, base_link, spun=()):
    """``spun``: indices of shots whose image shows the flange turned by 3° about its normal
    (edges and single-image pose agree with each other, not with the robots: an image whose
    fit locked onto a wrong spin)."""
    rng = np.random.default_rng(seed)
    cell = simulate_cell(rng, preset, render=False)
    poses, shots = {}, []
    for k, s in enumerate(cell.shots):
        seen = s.tflange2cam
        if k in spun:
            seen = s.tflange2cam @ transform_from(matrix_from_rotvec([0, 0, math.radians(3.0)]),
                                                  [0.0, 0.0, 0.0])
        obs = synthetic_observation(cell.camera, cell.flange, seen, rng, 0.1, 0.25,
                                    points_per_px=0.8, image=s.name)
        # the single-image fit of the same edges (the project's refinement), from a start
        # ~0.1°/0.5 mm off: the closed form and the paper's chain see exactly these poses
        start = exp_pose(rng.multivariate_normal(np.zeros(6), START_COV)) @ seen
        fit = refine_flange_pose(obs, start)
        poses[s.name] = FakePose(fit.flange2cam, fit.cov6, fit.observation, fit.edge_offset_px,
                                 fit.rms_px)
        shots.append(Shot(s.name, tmp_path / s.name, s.role, s.tflange2tbase_reading,
                          s.vflange2vbase_reading))
    robots = {"target": RobotSpec(None, ReadingNoise(0.002, 0.015)),
              "vision": RobotSpec(None, ReadingNoise(0.002, 0.015))}
    session = Session(tmp_path / "session.yaml", cell.camera, cell.flange, "abb", robots,
                      tuple(shots), base_link)
    return cell, session, lambda shot, sess, method: poses[shot.image]


def test_tracker_free_chain(tmp_path):
    cell, session, est = _in_memory("free", 1, tmp_path, BaseLinkSpec("estimate"))
    res = calibrate(session, "ml", pose_estimator=est)
    assert res.base_link_mode == "estimate" and res.closed_form is not None
    rx, tx = transform_errors(res.cam2vflange, cell.cam2vflange)
    ry, ty = transform_errors(res.tbase2vbase, cell.tbase2vbase)
    for est_, true_, cov_ in ((res.cam2vflange, cell.cam2vflange, res.cov_cam2vflange),
                              (res.tbase2vbase, cell.tbase2vbase, res.cov_tbase2vbase)):
        e = log_pose(true_, est_)
        assert e @ np.linalg.solve(cov_, e) < 22.5  # 99.9 % of χ²(6)
    assert rx < 0.05 and tx < 0.4 and ry < 0.05 and ty < 0.6
    # the joint estimate beats the closed form (Shah) from the same single-image poses where
    # the closed form is weak, the translations (its rotation is within the joint's 2σ here)
    cf_x = transform_errors(res.closed_form["cam2vflange"], cell.cam2vflange)
    cf_y = transform_errors(res.closed_form["tbase2vbase"], cell.tbase2vbase)
    assert tx < cf_x[1] and ty < cf_y[1]
    assert len(res.validation) == 2
    for v in res.validation:
        assert v.normal_error_deg < 0.05 and v.position_error_mm < 0.5
    doc = result_document(res)
    assert doc["format"] == RESULT_FORMAT and doc["method"] == "ml"
    assert set(doc["std"]["cam2vflange"]) >= {"rotation_deg", "translation_mm"}
    assert np.array(doc["cov"]["tbase2vbase"]).shape == (6, 6)
    assert [s["role"] for s in doc["shots"]].count("validate") == 2
    assert set(doc["validation"][0]) >= {"image", "normal_error_deg", "rotation_error_deg",
                                         "position_error_mm"}
    json.dumps(doc, allow_nan=False)
    # every shot's RMS under the final model stays near the edge noise (readings as read)
    assert max(s["rms_px"] for s in doc["shots"]) < 0.6


def test_known_matrix_with_prior_paper_and_ml(tmp_path):
    rng = np.random.default_rng(7)
    cov = np.diag([math.radians(0.003) ** 2] * 3 + [0.03 ** 2] * 3)
    cell, session, est = _in_memory("paper", 2, tmp_path, None)
    Y = exp_pose(rng.multivariate_normal(np.zeros(6), cov)) @ cell.tbase2vbase
    session = Session(session.path, session.camera, session.flange, "abb", session.robots,
                      session.shots, BaseLinkSpec("matrix", matrix=Y, cov=cov))
    ml = calibrate(session, "ml", pose_estimator=est)
    paper = calibrate(session, "paper", pose_estimator=est)
    rx_ml, tx_ml = transform_errors(ml.cam2vflange, cell.cam2vflange)
    rx_p, tx_p = transform_errors(paper.cam2vflange, cell.cam2vflange)
    assert rx_ml < 0.02 and tx_ml < 0.25
    assert rx_ml < rx_p
    assert paper.fusion is not None and paper.fusion.normal_aligned
    assert np.all(np.isfinite(paper.cov_cam2vflange))
    # the tracker's share of the hand-eye uncertainty is reported and dominates here
    share = (np.trace(ml.cov_cam2vflange_from_base_link[3:, 3:])
             / np.trace(ml.cov_cam2vflange[3:, 3:]))
    assert 0.3 < share <= 1.0
    w = [s.weight for s in paper.shots if s.role == "calibrate"]
    assert max(w) <= 1.0 and min(w) > 0.0
    # the result documents say how each 1σ was obtained (here the poses carry covariances)
    assert result_document(ml)["std"]["cam2vflange"]["source"] == "linearised covariance"
    assert paper.uncertainty.startswith("linearised propagation")
    assert result_document(paper)["std"]["cam2vflange"]["source"] == "linearised covariance"
    assert result_document(paper)["std"]["tbase2vbase"]["source"].startswith("as given")


def test_tracker_free_refuses_missing_motion(tmp_path):
    V0 = transform_from(matrix_from_rotvec([0, math.pi / 2, 0]), [750.0, 0.0, 1100.0])
    with pytest.raises(DegenerateError, match="at least 3"):
        check_tracker_free_motion([V0, V0])
    still = [exp_pose([0, 0, 0, 10.0 * i, 0, 0]) @ V0 for i in range(6)]
    with pytest.raises(DegenerateError, match="does not rotate"):
        check_tracker_free_motion(still)
    one_axis = [V0 @ transform_from(matrix_from_rotvec([0, 0, 0.2 * i]), [0, 0, 0])
                for i in range(6)]
    with pytest.raises(DegenerateError, match="about one axis"):
        check_tracker_free_motion(one_axis)
    two_axes = one_axis + [V0 @ transform_from(matrix_from_rotvec([0.2, 0, 0]), [0, 0, 0])]
    check_tracker_free_motion(two_axes)
    # through calibrate: the paper cell (vision robot still) cannot be solved tracker-free
    cell, session, est = _in_memory("paper", 3, tmp_path, BaseLinkSpec("estimate"))
    with pytest.raises(DegenerateError, match="vision robot"):
        calibrate(session, "ml", pose_estimator=est)


# --------------------------------------------------------------------------------------------
# end to end: rendered session, the command line
@pytest.fixture(scope="module")
def rendered_session(tmp_path_factory):
    from flangecal.sim.session_writer import write_session

    root = tmp_path_factory.mktemp("paper_session")
    cell = simulate_cell(np.random.default_rng(5), "paper", seed=5)
    write_session(cell, root)
    return root / "session.yaml", cell


def _run(capsys, *argv):
    code = cli.main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_end_to_end(rendered_session, tmp_path, capsys):
    session, cell = rendered_session
    out_dir = tmp_path / "out"
    code, out, err = _run(capsys, "calibrate", session, "--json", "--out", out_dir)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["format"] == RESULT_FORMAT and doc["base_link"] == "tracker"
    X = np.array(doc["cam2vflange"])
    rx, tx = transform_errors(X, cell.cam2vflange)
    ry, ty = transform_errors(np.array(doc["tbase2vbase"]), cell.tbase2vbase)
    assert rx < 0.05 and tx < 0.3 and ry < 0.01 and ty < 0.2
    assert all(v["normal_error_deg"] < 0.05 for v in doc["validation"])
    for name in ("result.json", "result.yaml", "report.html"):
        assert (out_dir / name).is_file()
    assert json.loads((out_dir / "result.json").read_text())["cam2vflange"] == doc["cam2vflange"]
    assert yaml.safe_load((out_dir / "result.yaml").read_text())["format"] == RESULT_FORMAT
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]  # no temp left
    # the paper's method on the same session, human-readable output
    code, out, err = _run(capsys, "calibrate", session, "--method", "paper")
    assert code == 0, err
    assert "method paper" in out and "validation" in out
    # its poses carry no covariance: the 1σ is the scatter of the per-shot values, and the
    # document says so
    code, out, err = _run(capsys, "calibrate", session, "--method", "paper", "--json")
    doc = json.loads(out)
    assert code == 0 and doc["uncertainty"].startswith("scatter of the per-shot eq. (1) values")
    assert doc["std"]["cam2vflange"]["source"] == "scatter of the per-shot values"
    assert doc["std"]["tbase2vbase"]["source"] == ("linearised covariance of the tracker "
                                                   "registration")
    # the declared reading noise as given: the summary says what was used
    code, out, err = _run(capsys, "calibrate", session, "--reading-noise", "declared")
    assert code == 0, err
    assert "reading noise used" in out and "(1× declared)" in out


def _copy_with_blank_image(src, copy, name=None):
    """A copy of the session folder ``src`` whose image ``name`` (default: the first by name) is
    black."""
    copy.mkdir()
    for p in src.rglob("*"):
        if p.is_file():
            dst = copy / p.relative_to(src)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(p.read_bytes())
    first = copy / "images" / name if name else sorted((copy / "images").glob("*.png"))[0]
    img = cv2.imread(str(first), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(first), np.zeros_like(img))
    return copy, first


def test_cli_bad_input_is_one_line_and_writes_nothing(rendered_session, tmp_path, capsys):
    session, _ = rendered_session
    code, out, err = _run(capsys, "calibrate", tmp_path / "missing.yaml", "--out", tmp_path / "o")
    assert code == 2 and out == "" and err.count("\n") == 1 and "does not exist" in err
    assert not (tmp_path / "o").exists()
    # a copy of the session whose first image shows no flange: DetectionError, nothing written
    copy, first = _copy_with_blank_image(session.parent, tmp_path / "copy")
    code, out, err = _run(capsys, "calibrate", copy / "session.yaml", "--out", tmp_path / "o2")
    assert code == 3 and err.count("\n") == 1 and first.name in err
    assert "Traceback" not in err
    assert not (tmp_path / "o2").exists()


def test_inconsistent_shot_is_flagged(tmp_path):
    cell, session, est = _in_memory("paper", 4, tmp_path, None)
    shots = list(session.shots)
    bad = shots[2]
    # a 1 mm error in one target reading (a typo, a robot that had not settled)
    moved = exp_pose([0, 0, 0, 1.0, 0, 0]) @ bad.tflange2tbase
    shots[2] = Shot(bad.image, bad.path, bad.role, moved, bad.vflange2vbase, 4)
    session = Session(session.path, session.camera, session.flange, "abb", session.robots,
                      tuple(shots), BaseLinkSpec("matrix", matrix=cell.tbase2vbase, cov=None))
    res = calibrate(session, "ml", pose_estimator=est)
    flagged = [w for w in res.warnings if bad.image in w]
    assert flagged and "line 4" in flagged[0]
    assert not [w for w in res.warnings if shots[0].image in w]


def test_tracker_free_wrong_image_pose_is_left_out(tmp_path):
    """One of 12 shots with a single-image pose 3° off in spin: the leave-one-out test finds it,
    the fit runs without it and is as accurate as on clean data, and the warning names it."""
    spun = 5
    cell, session, est = _in_memory("free", 1, tmp_path, BaseLinkSpec("estimate"), spun=(spun,))
    bad = session.shots[spun]
    res = calibrate(session, "ml", pose_estimator=est)
    assert res.excluded_shots == (bad.image,)
    assert [s.image for s in res.shots if s.excluded] == [bad.image]
    msg = [w for w in res.warnings if bad.image in w and "left out" in w]
    spin = float(msg[0].split("spin about the normal ")[1].split("°")[0])
    assert abs(spin - 3.0) < 0.05
    rx, tx = transform_errors(res.cam2vflange, cell.cam2vflange)
    ry, ty = transform_errors(res.tbase2vbase, cell.tbase2vbase)
    assert rx < 0.05 and tx < 0.4 and ry < 0.05 and ty < 0.6  # the clean-data bounds above
    for est_, true_, cov_ in ((res.cam2vflange, cell.cam2vflange, res.cov_cam2vflange),
                              (res.tbase2vbase, cell.tbase2vbase, res.cov_tbase2vbase)):
        e = log_pose(true_, est_)
        assert e @ np.linalg.solve(cov_, e) < 22.5  # 99.9 % of χ²(6)
    doc = result_document(res)
    assert doc["screening"]["excluded"] == [bad.image]
    assert doc["shots"][spun]["excluded"] is True
    # the shot's own sigma against the others: far beyond the threshold; the others below it
    z = np.array(doc["screening"]["leave_one_out_sigma"])
    cal = [k for k, s in enumerate(session.shots) if s.role == "calibrate"]
    assert z[cal.index(spun)] > 10 * doc["screening"]["outlier_threshold_sigma"]
    assert np.sum(z > doc["screening"]["outlier_threshold_sigma"]) == 1


def test_too_many_inconsistent_shots_are_refused(tmp_path):
    """Four of 12 shots wrong (more than a quarter): no result unless --allow-inconsistent."""
    from flangecal.errors import InconsistentDataError

    cell, session, est = _in_memory("free", 1, tmp_path, BaseLinkSpec("estimate"),
                                    spun=(1, 4, 7, 10))
    with pytest.raises(InconsistentDataError, match="cannot be reconciled"):
        calibrate(session, "ml", pose_estimator=est)
    res = calibrate(session, "ml", pose_estimator=est, allow_inconsistent=True)
    assert len(res.excluded_shots) == 3
    assert any("cannot be reconciled" in w and "--allow-inconsistent" in w for w in res.warnings)


def _with_readings(session, cell, declared, exact=False):
    """The session with the robots' declared noise replaced (and exact readings if asked)."""
    shots = tuple(Shot(s.image, s.path, s.role,
                       c.tflange2tbase if exact else s.tflange2tbase,
                       c.vflange2vbase if exact else s.vflange2vbase, s.line)
                  for s, c in zip(session.shots, cell.shots))
    robots = {k: RobotSpec(None, declared) for k in ("target", "vision")}
    return Session(session.path, session.camera, session.flange, "abb", robots, shots,
                   session.base_link)


@pytest.fixture(scope="module")
def free_cell(tmp_path_factory):
    """The tracker-free cell of seed 1 (synthetic edges) and its calibration as declared."""
    cell, session, est = _in_memory("free", 1, tmp_path_factory.mktemp("free"),
                                    BaseLinkSpec("estimate"))
    return cell, session, est, calibrate(session, "ml", pose_estimator=est)


@pytest.mark.parametrize("factor", [0.25, 4.0])
def test_misdeclared_reading_noise_is_estimated(free_cell, factor):
    """Readings with 0.002° / 0.015 mm noise declared 4× too small or too large: the fit uses
    what the shots show (the combined factor within 2× of the truth) and is as accurate as with
    the right declaration."""
    cell, session, est, right = free_cell
    wrong = calibrate(_with_readings(session, cell, ReadingNoise(0.002 * factor,
                                                                 0.015 * factor)),
                      "ml", pose_estimator=est)
    declared_only = calibrate(_with_readings(session, cell, ReadingNoise(0.002 * factor,
                                                                         0.015 * factor)),
                              "ml", pose_estimator=est, reading_noise="declared")
    # the two robots' factors are not separable from 12 shots; their combination is
    a_t, a_v = wrong.joint.reading_noise_scale
    effective = factor * math.sqrt(0.5 * (a_t ** 2 + a_v ** 2))
    assert 0.5 < effective < 2.0, (a_t, a_v)
    for res in (right, wrong):
        rx, tx = transform_errors(res.cam2vflange, cell.cam2vflange)
        assert rx < 0.05 and tx < 0.4
        e = log_pose(cell.cam2vflange, res.cam2vflange)
        assert e @ np.linalg.solve(res.cov_cam2vflange, e) < 22.5
    if factor > 1:
        # a declaration 4× too large taken at its word throws the images' information away:
        # a 3× larger stated σ and a larger error (too small a declaration is caught by the
        # per-image pose error term either way)
        s_wrong = np.sqrt(np.trace(declared_only.cov_cam2vflange[3:, 3:]))
        s_est = np.sqrt(np.trace(wrong.cov_cam2vflange[3:, 3:]))
        assert s_wrong / s_est > 1.5
        assert transform_errors(wrong.cam2vflange, cell.cam2vflange)[1] < \
            transform_errors(declared_only.cam2vflange, cell.cam2vflange)[1]


def test_exact_readings_are_recognised(free_cell):
    """Readings without noise but the default declaration: the shots show that the readings are
    far better than declared, and the images' precise lateral positions then fix the
    transforms several times better than the declaration allows."""
    cell, session, est, _ = free_cell
    exact = _with_readings(session, cell, ReadingNoise(0.002, 0.015), exact=True)
    res = calibrate(exact, "ml", pose_estimator=est)
    ref = calibrate(exact, "ml", pose_estimator=est, reading_noise="declared")
    assert max(res.joint.reading_noise_scale) < 0.3
    rx, tx = transform_errors(res.cam2vflange, cell.cam2vflange)
    rx_ref, tx_ref = transform_errors(ref.cam2vflange, cell.cam2vflange)
    ry, ty = transform_errors(res.tbase2vbase, cell.tbase2vbase)
    ry_ref, ty_ref = transform_errors(ref.tbase2vbase, cell.tbase2vbase)
    assert tx < 0.5 * tx_ref and ty < ty_ref
    for c_est, c_ref in ((res.cov_cam2vflange, ref.cov_cam2vflange),
                         (res.cov_tbase2vbase, ref.cov_tbase2vbase)):
        assert np.trace(c_ref[3:, 3:]) > 4.0 * np.trace(c_est[3:, 3:])  # σ at least 2× smaller
    for est_, true_, cov_ in ((res.cam2vflange, cell.cam2vflange, res.cov_cam2vflange),
                              (res.tbase2vbase, cell.tbase2vbase, res.cov_tbase2vbase)):
        e = log_pose(true_, est_)
        assert e @ np.linalg.solve(cov_, e) < 22.5
    doc = result_document(res)
    assert doc["joint"]["reading_noise_scale"]["target"] == res.joint.reading_noise_scale[0]


def test_cli_skip_failed_shots(rendered_session, tmp_path, capsys, caplog):
    """``--skip-failed-shots``: the blank image is left out with a warning, listed in the result
    as ``skipped`` (image, CSV line, role, reason); the other shots calibrate as usual."""
    session, cell = rendered_session
    copy, first = _copy_with_blank_image(session.parent, tmp_path / "copy", "shot_01.png")
    code, out, err = _run(capsys, "calibrate", copy / "session.yaml", "--json",
                          "--skip-failed-shots", "--out", tmp_path / "o")
    assert code == 0, err
    doc = json.loads(out)
    image = f"images/{first.name}"
    assert len(doc["skipped"]) == 1
    skipped = doc["skipped"][0]
    assert skipped["image"] == image and skipped["role"] == "calibrate"
    assert skipped["line"] == 2  # the first data row of shots.csv
    assert skipped["reason"] and image not in skipped["reason"]
    assert image not in [s["image"] for s in doc["shots"]]
    assert len(doc["shots"]) == len(cell.shots) - 1
    assert any(image in w and "left out" in w for w in doc["warnings"])
    assert image in caplog.text  # with --json the warnings go to the log (stderr)
    rx, tx = transform_errors(np.array(doc["cam2vflange"]), cell.cam2vflange)
    assert rx < 0.05 and tx < 0.3
    assert json.loads((tmp_path / "o" / "result.json").read_text())["skipped"] == doc["skipped"]
    # the text summary names it too
    code, out, err = _run(capsys, "calibrate", copy / "session.yaml", "--skip-failed-shots")
    assert code == 0 and "SKIPPED" in out and first.name in out


def _failing(estimator, images):
    """The pose estimator with a DetectionError for the given images (as a blank image gives)."""
    from flangecal.errors import DetectionError

    def estimate(shot, session, method):
        if shot.image in images:
            raise DetectionError(f"image '{shot.image}' (shots line {shot.line}): no flange "
                                 f"found.")
        return estimator(shot, session, method)
    return estimate


def test_skip_failed_shots_in_the_library(tmp_path):
    """Tracker-free session: one calibrate and one validate image fail. By default the run stops
    with the DetectionError; with ``skip_failed_shots`` both are left out and the remaining shots
    give the calibration; when too few calibrate shots remain, the motion check refuses."""
    from flangecal.errors import DetectionError

    cell, session, est = _in_memory("free", 1, tmp_path, BaseLinkSpec("estimate"))
    cal = [s for s in session.shots if s.role == "calibrate"]
    val = [s for s in session.shots if s.role == "validate"]
    bad = {cal[3].image, val[0].image}
    with pytest.raises(DetectionError, match=cal[3].image):
        calibrate(session, "ml", pose_estimator=_failing(est, bad))
    res = calibrate(session, "ml", pose_estimator=_failing(est, bad), skip_failed_shots=True)
    assert {k["image"] for k in res.skipped} == bad
    assert {k["role"] for k in res.skipped} == {"calibrate", "validate"}
    assert all(k["reason"] == "no flange found." for k in res.skipped)
    assert len(res.shots) == len(session.shots) - 2
    assert len(res.validation) == len(val) - 1
    assert sum(any(b in w and "left out" in w for w in res.warnings) for b in bad) == 2
    rx, tx = transform_errors(res.cam2vflange, cell.cam2vflange)
    assert rx < 0.05 and tx < 0.4
    assert result_document(res)["skipped"] == [dict(k) for k in res.skipped]
    # nothing skipped: an empty list in the document
    assert result_document(calibrate(session, "ml", pose_estimator=est))["skipped"] == []
    # two calibrate shots left: tracker-free needs three
    many = {s.image for s in cal[2:]}
    with pytest.raises(DegenerateError, match="at least 3"):
        calibrate(session, "ml", pose_estimator=_failing(est, many), skip_failed_shots=True)
    # none left at all
    with pytest.raises(DegenerateError, match="no calibrate shot is left"):
        calibrate(session, "ml", pose_estimator=_failing(est, {s.image for s in cal}),
                  skip_failed_shots=True)


def test_a_pose_fit_failing_for_one_image_is_a_detection_error_of_that_image(rendered_session,
                                                                             monkeypatch):
    """The pose stage's DegenerateError for one image (too few edge points, e.g. blur) is that
    image's failure: the default estimator raises it as a DetectionError naming the image (exit
    3, and ``--skip-failed-shots`` can leave the shot out), not as a degenerate data set."""
    import flangecal.vision.flange_pose as flange_pose
    from flangecal.calib.calibrate import default_pose_estimator
    from flangecal.calib.session import read_session
    from flangecal.errors import DetectionError

    session = read_session(rendered_session[0])
    shot = session.shots[0]

    def too_few_points(image, camera, flange, method="refined", image_name=None, **kw):
        raise DegenerateError(f"image '{image_name}': 9 edge points, expected at least 14 for "
                              f"a pose fit.")

    monkeypatch.setattr(flange_pose, "estimate_flange_pose", too_few_points)
    with pytest.raises(DetectionError, match="9 edge points") as info:
        default_pose_estimator(shot, session, "ml")
    assert not isinstance(info.value, DegenerateError) and shot.image in str(info.value)


def test_paper_method_refuses_a_mistyped_reading(tmp_path):
    """The paper method has no covariances to judge a shot by, but its chain reprojecting one
    calibrate shot's edges by tens of pixels is no noise: a 100 mm typo in one target reading is
    refused (exit 5's error, naming the image), and --allow-inconsistent returns the result
    with the reason among its warnings; the clean session passes."""
    import dataclasses

    from flangecal.errors import InconsistentDataError

    cell, session, est = _in_memory("paper", 3, tmp_path, None)
    session = dataclasses.replace(session, base_link=BaseLinkSpec(  # the tracker's, as known
        "matrix", matrix=cell.tbase2vbase, cov=np.diag([1e-10] * 3 + [1e-4] * 3)))
    clean = calibrate(session, "paper", pose_estimator=est)
    assert not [w for w in clean.warnings if "disagrees" in w]
    cal = [k for k, s in enumerate(session.shots) if s.role == "calibrate"]
    k = cal[len(cal) // 2]
    typo = session.shots[k].tflange2tbase.copy()
    typo[0, 3] += 100.0
    shots = list(session.shots)
    shots[k] = dataclasses.replace(shots[k], tflange2tbase=typo)
    bad = dataclasses.replace(session, shots=tuple(shots))
    with pytest.raises(InconsistentDataError,
                       match=f"farthest from the others' is '{session.shots[k].image}'"):
        calibrate(bad, "paper", pose_estimator=est)
    res = calibrate(bad, "paper", pose_estimator=est, allow_inconsistent=True)
    assert any(session.shots[k].image in w and "--allow-inconsistent" in w for w in res.warnings)


def test_paper_method_with_one_calibrate_shot_says_its_uncertainty_is_unknown(tmp_path):
    """Poses without covariance (the paper's) and one calibrate shot: eq. (1) of that shot,
    its 1σ null in the document and the text, and a warning saying why (not a made-up σ)."""
    import dataclasses

    cell, session, est = _in_memory("paper", 3, tmp_path, None)
    session = dataclasses.replace(session, base_link=BaseLinkSpec(
        "matrix", matrix=cell.tbase2vbase, cov=np.diag([1e-10] * 3 + [1e-4] * 3)))
    first = next(k for k, s in enumerate(session.shots) if s.role == "calibrate")
    shots = tuple(s for k, s in enumerate(session.shots) if k == first or s.role != "calibrate")
    session = dataclasses.replace(session, shots=shots)

    def no_cov(shot, sess, method):
        return dataclasses.replace(est(shot, sess, method), cov6=None)

    res = calibrate(session, "paper", pose_estimator=no_cov)
    doc = result_document(res)
    r = doc["std"]["cam2vflange"]["rotation_deg"]
    assert r is None or not math.isfinite(r)  # null in the JSON document
    assert any("uncertainty is unknown" in w and "1 calibrate shot" in w for w in res.warnings)
    from flangecal.commands.calibrate import summary_text
    assert "1σ unknown" in summary_text(res, doc)


def test_paper_gross_bound_scales_with_focal_length_and_reading_noise(tmp_path):
    """20 px at a 1600 px focal length, proportional to it; with coarse declared readings ten
    times the displacement they give a shot (a 4096 px camera with 0.6 mm / 0.024° readings
    reprojects consistent shots up to 21 px: no gross error)."""
    import dataclasses

    from flangecal.calib.calibrate import _paper_gross_bound_px

    cell, session, _ = _in_memory("paper", 3, tmp_path, None)
    cal = [s for s in session.shots if s.role == "calibrate"]
    poses = [s.tflange2cam for s in cell.shots if s.role == "calibrate"]
    focal = float(np.sqrt(session.camera.K[0, 0] * session.camera.K[1, 1]))
    assert _paper_gross_bound_px(session, cal, poses) == pytest.approx(20.0 * focal / 1600.0)
    K = session.camera.K.copy()
    K[:2] *= 3.2
    sharp = dataclasses.replace(session, camera=dataclasses.replace(session.camera, K=K))
    assert _paper_gross_bound_px(sharp, cal, poses) == pytest.approx(64.0 * focal / 1600.0)
    coarse = RobotSpec(None, ReadingNoise(0.024, 0.6))
    noisy = dataclasses.replace(sharp, robots={"target": coarse, "vision": coarse})
    assert _paper_gross_bound_px(noisy, cal, poses) > 100.0


@dataclass
class ClippedFakePose(FakePose):
    clipped_edge_fraction: float = 0.0
    clipped_kept_fraction: float = 0.0


def test_a_clipped_shot_is_named_in_the_warnings(tmp_path):
    _, session, est = _in_memory("free", 1, tmp_path, BaseLinkSpec("estimate"))
    first = session.shots[0].image

    def clipped(shot, sess, method):
        p = est(shot, sess, method)
        if shot.image != first:
            return p
        return ClippedFakePose(p.flange2cam, p.cov6, p.observation, p.edge_offset_px, p.rms_px,
                               clipped_edge_fraction=0.31, clipped_kept_fraction=0.31)

    res = calibrate(session, "ml", pose_estimator=clipped)
    notes = [w for w in res.warnings if "clipped (saturated)" in w]
    assert len(notes) == 1 and f"image '{first}'" in notes[0] and "31 %" in notes[0]
    assert "kept" in notes[0]


def test_held_edge_offsets_become_priors_of_the_joint_fit():
    """A shot whose single image held its edge offset at the rim's blur (lit bores) keeps that
    value in the joint fit, with the prediction's σ for its flange; the others stay free."""
    from types import SimpleNamespace

    from flangecal.calib.calibrate import _edge_offset_priors
    from flangecal.flange import paper_flange
    from flangecal.vision.flange_pose import predicted_offset_std_px

    poses = [SimpleNamespace(edge_offset_px=0.21, edge_offset_held=True),
             SimpleNamespace(edge_offset_px=0.33, edge_offset_held=False),
             SimpleNamespace(edge_offset_px=0.3)]  # an estimator without the attribute
    for thickness in (0.0, 8.0):
        flange = paper_flange(thickness=thickness)
        priors = _edge_offset_priors(poses, flange)
        assert priors.shape == (3, 2)
        assert priors[0] == pytest.approx([0.21, predicted_offset_std_px(flange)])
        assert np.all(np.isnan(priors[1:]))
    assert predicted_offset_std_px(paper_flange(thickness=8.0)) > \
        predicted_offset_std_px(paper_flange(thickness=0.0))


def test_calibrate_passes_the_held_offsets_to_the_joint_fit(tmp_path, monkeypatch):
    """The ml path hands the joint fit a prior for exactly the shots whose image held its edge
    offset, at the held value."""
    from types import SimpleNamespace

    import flangecal.calib.calibrate as calibrate_module
    from flangecal.vision.flange_pose import predicted_offset_std_px

    cell, session, est = _in_memory("free", 1, tmp_path, BaseLinkSpec("estimate"))
    held_shot = session.shots[2].image

    def estimator(shot, sess, method):
        pose = est(shot, sess, method)
        return SimpleNamespace(**vars(pose), edge_offset_held=shot.image == held_shot)

    seen = {}
    real = calibrate_module.joint_estimate

    def recording(observations, *args, **kwargs):
        seen["images"] = [o.image for o in observations]
        seen["priors"] = np.asarray(kwargs["edge_offset_priors"])
        seen["starts"] = np.asarray(kwargs["edge_offsets0"])
        return real(observations, *args, **kwargs)

    monkeypatch.setattr(calibrate_module, "joint_estimate", recording)
    calibrate(session, "ml", pose_estimator=estimator)
    row = seen["images"].index(held_shot)
    priors = seen["priors"]
    assert priors[row] == pytest.approx([seen["starts"][row],
                                         predicted_offset_std_px(session.flange)])
    assert np.all(np.isnan(np.delete(priors, row, axis=0)))
