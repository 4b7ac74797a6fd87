import math

import numpy as np
import pytest

from flangecal.errors import InputError
from flangecal.flange import paper_flange, read_flange


def test_paper_preset_geometry():
    f = read_flange("paper")
    assert f.outer_diameter == 50.0
    assert f.pin.role == "pin" and (f.pin.x, f.pin.y) == (20.0, 0.0)
    assert f.pin_distance == 20.0
    assert len(f.bolts) == 4
    for b in f.bolts:
        assert math.hypot(b.x, b.y) == pytest.approx(20.0)
        assert math.degrees(math.atan2(b.y, b.x)) % 90 == pytest.approx(45.0)
    names = [c[0] for c in f.circles()]
    assert names[0] == "outer" and "pin" in names


def test_yaml_round_trip(tmp_path):
    f = paper_flange(thickness=8.0)
    p = tmp_path / "flange.yaml"
    p.write_text(f.to_yaml())
    g = read_flange(p)
    assert g.thickness == 8.0
    for a, b in zip(f.holes, g.holes):
        assert a.name == b.name and a.role == b.role
        np.testing.assert_allclose([a.x, a.y, a.diameter], [b.x, b.y, b.diameter], atol=1e-6)


@pytest.mark.parametrize("text, match", [
    ("outer_diameter: 50\nholes: []\n", "holes"),
    ("outer_diameter: 50\nholes:\n  - {x: 20, y: 0, diameter: 6, role: bolt}\n"
     "  - {x: -20, y: 0, diameter: 6, role: bolt}\n  - {x: 0, y: 20, diameter: 6, role: bolt}\n",
     "exactly one"),
    ("outer_diameter: 50\nholes:\n  - {x: 20, y: 0, diameter: 6, role: pin}\n"
     "  - {x: -20, y: 0, diameter: 6, role: screw}\n", "role"),
    ("outer_diameter: 50\nholes:\n  - {x: 24, y: 0, diameter: 6, role: pin}\n"
     "  - {x: -20, y: 0, diameter: 6, role: bolt}\n  - {x: 0, y: 20, diameter: 6, role: bolt}\n",
     "inside"),
    ("outer_diameter: 50\nholes:\n  - {x: 0, y: 20, diameter: 6, role: pin}\n"
     "  - {x: -20, y: 0, diameter: 6, role: bolt}\n  - {x: 0, y: -20, diameter: 6, role: bolt}\n",
     "\\+x"),
    ("outer_diameter: fifty\nholes: []\n", "expected a number"),
    ("outer_diameter: 50\nholes:\n  - {x: 20, y: 0, diameter: 0, role: pin}\n"
     "  - {x: -20, y: 0, diameter: 6, role: bolt}\n  - {x: 0, y: 20, diameter: 6, role: bolt}\n",
     "diameter 0.0, expected a positive diameter"),
    ("units: inch\nouter_diameter: 2\n", "units"),
])
def test_bad_flange_files(tmp_path, text, match):
    p = tmp_path / "f.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        read_flange(p)


def test_unknown_preset():
    with pytest.raises(InputError, match="preset"):
        read_flange("iso9409-50")


def test_case_of_units_and_roles_is_free(tmp_path):
    p = tmp_path / "flange.yaml"
    p.write_text(paper_flange().to_yaml().replace("role: pin", "role: Pin")
                 .replace("role: bolt", "role: BOLT").replace("units: mm", "units: MM"))
    f = read_flange(p)
    assert [h.role for h in f.holes] == [h.role for h in paper_flange().holes]


def test_a_folder_named_like_a_preset_does_not_hide_it(tmp_path, monkeypatch):
    (tmp_path / "paper").mkdir()
    monkeypatch.chdir(tmp_path)
    assert read_flange("paper").name == "paper"
