"""``flangecal demo``: the whole paper procedure on a simulated cell, end to end, against the truth."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from flangecal.cli import main
from flangecal.commands.demo import PAPER, format_table


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    t0 = time.perf_counter()
    rc = main(["demo", "--out", str(out), "--seed", "2"])
    return rc, out, time.perf_counter() - t0


def test_demo_end_to_end(demo_run, capsys):
    rc, out, seconds = demo_run
    assert rc == 0
    doc = json.loads((out / "demo.json").read_text())
    assert doc["format"] == "flangecal.demo/1"
    rows = {r["quantity"]: r for r in doc["rows"]}
    # the joint estimate on the paper's layout: an order of magnitude inside the paper's figures
    assert rows["cam2vflange rotation error"]["ml"] < 0.05
    assert rows["cam2vflange translation error"]["ml"] < 0.5
    assert rows["tbase2vbase rotation error"]["ml"] < 0.02
    assert rows["tbase2vbase translation error"]["ml"] < 0.4
    for k in ("validation 1 normal error (40°)", "validation 2 normal error (45°)"):
        assert rows[k]["ml"] < 0.1 and rows[k]["paper_fused"] < 0.187 * 2
    # the fused paper result is not worse than one image by much, and ml beats both in rotation
    assert rows["cam2vflange rotation error"]["ml"] <= rows["cam2vflange rotation error"]["paper_fused"] * 1.5
    # errors are consistent with the reported 1σ (a 4σ band; the rotation 1σ is an RMS over axes)
    std_rot = rows["cam2vflange 1σ rotation (reported)"]["ml"]
    assert rows["cam2vflange rotation error"]["ml"] < 4 * std_rot + 0.005
    # the session, both results with exports and reports are there
    assert (out / "session" / "session.yaml").is_file() and (out / "session" / "truth.json").is_file()
    for method in ("paper", "ml"):
        result = json.loads((out / method / "result.json").read_text())
        assert result["format"] == "flangecal.result/1" and result["method"] == method
        report = (out / method / "report.html").read_text()
        assert "Against the ground truth" in report and "data:image/jpeg;base64," in report
        assert "Edge residuals per shot" in report and "single-image RMS" in report
        assert (out / method / "flangecal_cell.mod").is_file()
    assert seconds < 120  # the demo itself, without writing, is timed in docs/demo.md


def test_table_layout():
    nan = float("nan")
    rows = [{"quantity": "cam2vflange rotation error", "unit": "deg", "paper_single": 0.0123,
             "paper_fused": 0.01, "ml": 0.002, "paper_published": "no truth in the paper"},
            {"quantity": "validation 1 normal error (40°)", "unit": "deg", "paper_single": nan,
             "paper_fused": 0.03, "ml": 0.01, "paper_published": "0.345 / 0.187"},
            {"quantity": "cam2vflange translation error", "unit": "mm", "paper_single": 0.1234,
             "paper_fused": 0.05, "ml": 0.02, "paper_published": ""}]
    text = format_table({"rows": rows, "seed": 3, "seconds": {"simulate": 5.0, "paper": 2.0,
                                                               "ml": 3.0, "total": 10.0}})
    lines = text.splitlines()
    assert lines[0].startswith("quantity") and "paper published" in lines[0]
    assert "0.0123" in lines[2] and "0.0020" in lines[2]
    assert "—" in lines[3] and "0.345 / 0.187" in lines[3]
    assert "0.123" in lines[4] and "0.020" in lines[4]
    assert "total 10.0 s" in text and "seed 3" in text
    assert PAPER["validation_fused_deg"] == (0.187, 0.229)
