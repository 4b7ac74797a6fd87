"""``flangecal pose`` through ``flangecal.cli.main``: JSON document, table, overlays, bad inputs."""

import json

import cv2
import numpy as np
import pytest

from flangecal.cli import main
from flangecal.flange import paper_flange
from flangecal.geometry.transforms import angle_between_deg
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.sim.render import RenderOptions, render_flange


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("pose")
    camera = default_camera()
    flange = paper_flange()
    rng = np.random.default_rng(21)
    truth = sample_flange2cam(rng, camera, flange, tilt_deg=(20, 40))
    good = d / "good.png"
    cv2.imwrite(str(good), render_flange(camera, flange, truth, RenderOptions.realistic(), rng))
    blank = d / "blank.png"
    cv2.imwrite(str(blank), np.full((camera.height, camera.width), 90, np.uint8))
    small = d / "small.png"
    cv2.imwrite(str(small), np.full((480, 640), 90, np.uint8))
    broken = d / "broken.png"
    broken.write_bytes(b"not a png")
    cam = d / "camera.yaml"
    cam.write_text(camera.to_opencv_yaml())
    return {"dir": d, "truth": truth, "good": str(good), "blank": str(blank),
            "small": str(small), "broken": str(broken), "camera": str(cam)}


def test_json_document_and_overlay(scene, capsys, tmp_path):
    out_dir = tmp_path / "ov"
    code = main(["pose", scene["good"], "--camera", scene["camera"], "--flange", "paper",
                 "--json", "--overlay", str(out_dir)])
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "flangecal.pose/1" and len(doc["images"]) == 1
    e = doc["images"][0]
    assert e["ok"] and e["error"] is None and e["method"] == "refined"
    assert set(e) >= {"image", "ok", "error", "flange2cam", "normal_cam", "center_cam_mm", "std",
                      "rms_px", "alternative", "method", "missing_holes", "edge_offset_px",
                      "hole_edge_offset_px", "tip_edge_offset_px", "edge_offset_held",
                      "clipped_edge_fraction", "clipped_kept_fraction"}
    assert e["hole_edge_offset_px"] is None  # sim.render's dark bores: the common offset only
    assert e["edge_offset_held"] is False
    assert e["clipped_edge_fraction"] == 0.0 and e["clipped_kept_fraction"] == 0.0
    T = np.array(e["flange2cam"])
    truth = scene["truth"]
    assert angle_between_deg(T[:3, 2], truth[:3, 2]) < 0.1
    assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.3
    assert np.allclose(e["normal_cam"], T[:3, 2]) and np.allclose(e["center_cam_mm"], T[:3, 3])
    assert set(e["std"]) == {"normal_deg", "center_mm", "spin_deg"}
    assert all(v > 0 for v in e["std"].values())
    overlay = cv2.imread(str(out_dir / "good_overlay.png"))
    assert overlay is not None and overlay.shape == (960, 1280, 3)


def test_paper_method_and_table(scene, capsys):
    code = main(["pose", scene["good"], "--camera", scene["camera"], "--flange", "paper",
                 "--method", "paper"])
    out = capsys.readouterr().out
    assert code == 0
    assert "good.png" in out and "yes" in out and "paper" in out
    assert main(["pose", scene["good"], "--camera", scene["camera"], "--flange", "paper",
                 "--method", "paper", "--json"]) == 0
    e = json.loads(capsys.readouterr().out)["images"][0]
    # the closed form does not look for a clipped face, nor fit or hold an edge offset
    assert e["clipped_edge_fraction"] is None and e["clipped_kept_fraction"] is None
    assert e["edge_offset_held"] is None


def test_bad_images_give_ok_false(scene, capsys):
    code = main(["pose", scene["good"], scene["blank"], scene["small"], scene["broken"],
                 str(scene["dir"] / "missing.png"), "--camera", scene["camera"], "--flange",
                 "paper", "--json"])
    captured = capsys.readouterr()
    assert code != 0
    entries = json.loads(captured.out)["images"]
    assert [e["ok"] for e in entries] == [True, False, False, False, False]
    errors = [e["error"] for e in entries[1:]]
    assert "blank.png" in errors[0]
    assert "640×480" in errors[1]
    assert "could not be read" in errors[2]
    assert "does not exist" in errors[3]
    assert all(e["flange2cam"] is None for e in entries[1:])
    assert "Traceback" not in captured.err


def test_bad_camera_or_flange_file(scene, capsys, tmp_path):
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("camera_matrix: [1, 2\n")
    assert main(["pose", scene["good"], "--camera", str(bad_yaml), "--flange", "paper"]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["pose", scene["good"], "--camera", str(tmp_path / "none.yaml"),
                 "--flange", "paper"]) == 2
    capsys.readouterr()
    assert main(["pose", scene["good"], "--camera", scene["camera"], "--flange", "nope"]) == 2
    err = capsys.readouterr().err
    assert "nope" in err and "Traceback" not in err


def test_corrupt_png_gives_one_sentence(scene, capfd, tmp_path):
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    code = main(["pose", str(bad), "--camera", scene["camera"], "--flange", "paper", "--json"])
    captured = capfd.readouterr()
    assert code == 2  # an input error (README: 2 input, 3 detection)
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("flangecal pose:") and "corrupt.png" in lines[0]


def test_image_without_flange_exits_with_the_detection_status(scene, capfd):
    code = main(["pose", scene["blank"], "--camera", scene["camera"], "--flange", "paper",
                 "--json"])
    doc = json.loads(capfd.readouterr().out)
    assert code == 3 and doc["images"][0]["ok"] is False and doc["images"][0]["flange2cam"] is None


def _replace_simulate(monkeypatch, func) -> None:
    """Make ``flangecal simulate`` run ``func(args)`` (its parser as it is)."""
    from flangecal import cli

    parser_builder = cli.build_parser

    def build():
        parser = parser_builder()
        for action in parser._subparsers._group_actions:
            action.choices["simulate"].set_defaults(func=func)
        return parser

    monkeypatch.setattr(cli, "build_parser", build)


def test_an_internal_error_is_one_sentence_and_exit_70(monkeypatch, capfd):
    """A bug (an exception that is not a FlangecalError) is reported in one sentence with exit
    status 70; --verbose re-raises it for the traceback."""
    from flangecal import cli
    from flangecal.commands import simulate

    def broken(args):
        raise ZeroDivisionError("division by zero")

    _replace_simulate(monkeypatch, broken)
    assert simulate.register  # the command exists; only its function is replaced
    assert cli.main(["simulate", "--out", "unused"]) == cli.INTERNAL_ERROR_EXIT == 70
    err = capfd.readouterr().err
    assert "internal error (ZeroDivisionError: division by zero)" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    with pytest.raises(ZeroDivisionError):
        cli.main(["-v", "simulate", "--out", "unused"])
    # the option after the command works as well
    with pytest.raises(ZeroDivisionError):
        cli.main(["simulate", "--out", "unused", "--verbose"])


def test_an_os_error_escaping_the_writers_is_exit_74_not_a_bug(monkeypatch, capfd):
    """An OSError of a system call (errno set) that no reader or writer turned into a sentence
    is the file system's refusal: one sentence naming the path, exit status 74. An OSError
    without an errno is no system call's: still an internal error (70)."""
    import errno

    from flangecal import cli

    raised = []

    def failing(args):
        raise raised[0]

    _replace_simulate(monkeypatch, failing)
    raised[:] = [OSError(errno.ENOSPC, "No space left on device", "/data/cell/shot_01.png")]
    assert cli.main(["simulate", "--out", "unused"]) == 74
    err = capfd.readouterr().err
    assert err == ("flangecal simulate: error: cannot access '/data/cell/shot_01.png': No space "
                   "left on device.\n")
    raised[:] = [OSError(errno.EXDEV, "Invalid cross-device link", "/a/x", None, "/b/x")]
    assert cli.main(["simulate", "--out", "unused"]) == 74
    assert "cannot move '/a/x' to '/b/x': Invalid cross-device link." in capfd.readouterr().err
    raised[:] = [OSError("no errno: not the file system's")]
    assert cli.main(["simulate", "--out", "unused"]) == 70
    assert "internal error (OSError" in capfd.readouterr().err
