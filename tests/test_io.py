import os

import numpy as np
import pytest

from flangecal import _io
from flangecal.errors import InputError


def test_atomic_write_leaves_no_temp_and_replaces(tmp_path):
    p = tmp_path / "sub" / "out.json"
    _io.atomic_write_text(p, "one")
    _io.atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert os.listdir(p.parent) == ["out.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask


def test_csv_reader_reports_line_numbers(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("# comment\na,b\n1,2\n\n3\n")
    with pytest.raises(InputError, match="line 5"):
        _io.read_csv_rows(p, "shots")
    p.write_text("a,b\n1,2\n")
    header, rows = _io.read_csv_rows(p, "shots")
    assert header == ["a", "b"] and rows == [(2, {"a": "1", "b": "2"})]


def test_parse_float_and_json():
    with pytest.raises(InputError, match="'x'"):
        _io.parse_float("nan", "f.csv line 3", "x")
    assert _io.to_jsonable({"a": np.eye(2), "b": np.float32(1.5)}) == {"a": [[1, 0], [0, 1]], "b": 1.5}
