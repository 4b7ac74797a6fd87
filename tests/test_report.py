"""The HTML report: self-contained, shows the numbers, the warnings and decodable figures."""

from __future__ import annotations

import base64
import re
from html.parser import HTMLParser

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flangecal.errors import InputError
from flangecal.report.html import write_report


def _T(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


@pytest.fixture()
def doc():
    cam = _T([0.01, -0.02, 1.5708], [60.123, 1.05, 104.2])
    base = _T([0.0, 0.01, 3.14], [1900.5, 12.25, -4.0])
    cov_cam = np.diag([1e-9, 2e-9, 1.5e-9, 0.004, 0.009, 0.0025])
    cov_base = np.diag([4e-10, 4e-10, 9e-10, 0.01, 0.01, 0.02])
    shots = [{"image": f"images/shot_{i:02d}.png", "role": "calibrate",
              "flange2cam": _T([2.5, 0.1, 0.0], [10.0 * i, 0, 360.0]).tolist(), "rms_px": 0.12 + 0.01 * i,
              "residuals_px": np.random.default_rng(i).normal(scale=0.12, size=400).tolist()}
             for i in range(1, 6)]
    shots.append({"image": "images/check_06.png", "role": "validate",
                  "flange2cam": _T([2.3, 0, 0], [0, 0, 370.0]).tolist(), "rms_px": 0.15})
    return {"format": "flangecal.result/1", "method": "ml", "cam2vflange": cam.tolist(),
            "base_link": "tracker", "joint": {"n_points": 1234, "variance_factor": 1.1},
            "tbase2vbase": base.tolist(),
            "std": {"cam2vflange": {"rotation_deg": 0.0042, "translation_mm": 0.125},
                    "tbase2vbase": {"rotation_deg": 0.0021, "translation_mm": 0.2}},
            "cov": {"cam2vflange": cov_cam.tolist(), "tbase2vbase": cov_base.tolist()},
            "shots": shots,
            "validation": [{"image": "images/check_06.png", "normal_error_deg": 0.021,
                            "rotation_error_deg": 0.03, "position_error_mm": 0.11}]}


class _Collector(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs, self.hrefs, self.stack, self.errors = [], [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "src" in a:
            self.srcs.append(a["src"])
        if "href" in a:
            self.hrefs.append(a["href"])
        if tag not in ("meta", "img", "br", "link"):
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(tag)
        else:
            self.stack.pop()


def test_report_is_self_contained_and_complete(tmp_path, doc):
    truth = {"cam2vflange": (np.asarray(doc["cam2vflange"]) @ _T([0, 0, np.radians(0.01)], [0.05, 0, 0])),
             "tbase2vbase": np.asarray(doc["tbase2vbase"])}
    overlay = np.full((96, 128, 3), 128, np.uint8)
    path = write_report(doc, tmp_path / "out" / "report.html", session="cell/session.yaml",
                        truth=truth, overlays={"images/shot_01.png": overlay},
                        paper_validation_deg=(0.187,))
    text = path.read_text(encoding="utf-8")
    p = _Collector()
    p.feed(text)
    assert not p.errors and not p.stack  # balanced tags
    assert not p.hrefs and p.srcs and all(s.startswith("data:image/") for s in p.srcs)
    assert not re.search(r"https?://", text)  # nothing fetched from the network
    for s in p.srcs:  # every embedded figure decodes to a PNG or JPEG
        raw = base64.b64decode(s.split(",", 1)[1])
        assert raw[:8] == b"\x89PNG\r\n\x1a\n" or raw[:2] == b"\xff\xd8"
    # ellipses ×2, rotation σ, RMS bars, residuals, validation, one overlay
    assert len(p.srcs) == 7
    assert "t = (60.123, 1.050, 104.200) mm" in text
    assert "t = (1900.500, 12.250, -4.000) mm" in text
    assert "rotation 0.0042°" in text and "cell/session.yaml" in text
    # truth table: translation error 0.05 mm rotated into the parent frame keeps its length
    assert "0.050</td>" in text and "0.0100</td>" in text
    assert "images/check_06.png" in text and "0.0210" in text
    assert "No validation shots" not in text
    assert "base link: laser tracker" in text and "1234 edge points" in text
    assert list((tmp_path / "out").iterdir()) == [path]  # no temporary file left behind


def test_report_warns_visibly(tmp_path, doc):
    doc["shots"][2]["rms_px"] = 2.5
    doc["shots"][0]["weight"] = 0.9686
    doc["validation"] = []
    doc["warnings"] = ["tracker registration χ² is high"]
    text = write_report(doc, tmp_path / "r.html").read_text()
    box = re.search(r"<div class='warn'>(.*?)</div>", text, re.S).group(1)
    assert "shot_03" in box and "2.50 px" in box
    assert "No validation shots" in box and "χ² is high" in box
    assert "fusion weight" in text and "0.9686" in text


def test_report_refuses_a_bad_document(tmp_path, doc):
    doc["cam2vflange"] = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    with pytest.raises(InputError, match="cam2vflange"):
        write_report(doc, tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()
