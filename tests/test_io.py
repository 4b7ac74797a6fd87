import os
import re
from pathlib import Path

import numpy as np
import pytest

from flangecal import _io
from flangecal.errors import FileSystemError, InputError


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


def test_yaml_repeated_key_is_an_error_but_a_merge_override_is_not(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("%YAML:1.0\n---\na: 1\nb: 2\na: 3\n")
    # the line numbers are the file's own, the %YAML header line included
    with pytest.raises(InputError, match=r"line 5: key 'a' is given twice \(first at line 3\)"):
        _io.load_yaml(p, "session")
    p.write_text("base: &b {x: 1, y: 2}\nother:\n  <<: *b\n  x: 5\n")
    assert _io.load_yaml(p, "session")["other"] == {"x": 5, "y": 2}


def test_check_known_keys_names_the_key_and_the_nearest_known_one():
    _io.check_known_keys({"camera": 1, "shots": 2}, ("camera", "shots", "flange"), "f.yaml")
    with pytest.raises(InputError, match=r"unknown field 'flang' \(did you mean 'flange'\?\)"):
        _io.check_known_keys({"flang": 1}, ("camera", "flange"), "f.yaml")
    with pytest.raises(InputError, match=r"unknown field 'diamter' in 'holes\[0\]' \(did you "
                                         r"mean 'diameter'\?\), expected only x, y, diameter"):
        _io.check_known_keys({"diamter": 1}, ("x", "y", "diameter"), "f.yaml", "holes[0]")


def test_check_known_keys_ignores_an_unrelated_key_with_a_warning(caplog):
    # a key unlike every known one (a note, another tool's field) is not a typo of one
    with caplog.at_level("WARNING", logger="flangecal._io"):
        _io.check_known_keys({"x": 1, "description": "left robot"}, ("x", "y"), "f.yaml",
                             "holes[0]")
    assert "field 'description' in 'holes[0]' is not one flangecal reads" in caplog.text
    # one-letter known keys (x, y; a, d of a DH row) are not parts of unrelated words
    with caplog.at_level("WARNING", logger="flangecal._io"):
        _io.check_known_keys({"type": "through", "max_speed": 3}, ("x", "y", "a", "d"), "f.yaml")
    assert "field 'type'" in caplog.text and "field 'max_speed'" in caplog.text
    with pytest.raises(InputError, match=r"'offset' .*did you mean 'theta_offset'"):
        _io.check_known_keys({"offset": 1}, ("alpha", "a", "d", "theta_offset"), "f.yaml")


def test_csv_other_separators_are_named_and_bom_crlf_are_read(tmp_path):
    p = tmp_path / "a.csv"
    for sep, name in ((";", "semicolons"), ("\t", "tabs")):
        p.write_text(f"a{sep}b\n1{sep}2\n")
        with pytest.raises(InputError, match=f"line 1: the header's fields are separated by "
                                             f"{name}, expected commas"):
            _io.read_csv_rows(p, "shots")
    p.write_bytes(b"\xef\xbb\xbfa,b\r\n1,2\r\n")
    assert _io.read_csv_rows(p, "shots") == (["a", "b"], [(2, {"a": "1", "b": "2"})])
    p.write_text("a\n1;5\n")  # one column holding a semicolon in its data is no header problem
    assert _io.read_csv_rows(p, "shots") == (["a"], [(2, {"a": "1;5"})])


def test_csv_spreadsheet_habits(tmp_path):
    """Excel's "sep=," line and empty trailing columns are read; a duplicate or unnamed column is
    named; "sep=;" is reported as the separator it is."""
    p = tmp_path / "a.csv"
    p.write_text("sep=,\na,b,,\n1,2,,\n3,4\n")
    assert _io.read_csv_rows(p, "shots") == (["a", "b"], [(3, {"a": "1", "b": "2"}),
                                                          (4, {"a": "3", "b": "4"})])
    p.write_text("a,b,,\n1,2,,7\n")  # a value under an unnamed column is no empty column
    with pytest.raises(InputError, match="line 2: 4 fields, expected 2"):
        _io.read_csv_rows(p, "shots")
    p.write_text("sep=;\na;b\n1;2\n")
    with pytest.raises(InputError, match="line 1: the header's fields are separated by "
                                         "semicolons"):
        _io.read_csv_rows(p, "shots")
    p.write_text("a,b,a\n1,2,3\n")
    with pytest.raises(InputError, match="line 1: duplicate column 'a' in the header"):
        _io.read_csv_rows(p, "shots")
    p.write_text("a,,b\n1,2,3\n")
    with pytest.raises(InputError, match="line 1: column 2 of the header has no name"):
        _io.read_csv_rows(p, "shots")


def test_booleans_and_underscores_are_no_numbers():
    """YAML's true is 1 to float() and numpy, Python reads 1_0 as 10: neither is a number in a
    data file."""
    for value in (True, "1_0"):
        with pytest.raises(InputError, match="field 'd'.*expected a number"):
            _io.parse_float(value, "k.yaml", "d")
    with pytest.raises(InputError, match="field 'data' must be numeric"):
        _io.finite_array([1.0, [0.0, True]], "c.yaml", "data")
    assert _io.parse_float("1e3", "k.yaml", "d") == 1000.0
    assert _io.finite_array([[1, 0], [0, 1]], "c.yaml", "data").dtype == np.float64


def test_a_suspect_number_is_refused_only_where_a_number_is_read(tmp_path):
    # YAML 1.1 reads 0123456 as octal and 1:30 as base 60; in a field flangecal never reads (a
    # camera's serial number, a note) the text is kept and the file reads
    p = tmp_path / "a.yaml"
    p.write_text("camera_name: 0123456\nexposure: 1:30\nd: 0475\nrow: [1, 020]\n")
    doc = _io.load_yaml(p, "camera")
    assert doc["camera_name"] == "0123456" and doc["exposure"] == "1:30"
    with pytest.raises(InputError, match=r"f.yaml: field 'd' is '0475', whose leading zero "
                                         r"makes YAML read an octal number.*\(line 3\)"):
        _io.parse_float(doc["d"], "f.yaml", "d")
    with pytest.raises(InputError, match=r"field 'row' holds '020', whose leading zero.*line 4"):
        _io.finite_array(doc["row"], "f.yaml", "row")
    with pytest.raises(InputError, match="base-60"):
        _io.parse_float(doc["exposure"], "f.yaml", "exposure")


def test_a_refused_write_is_a_file_system_error_naming_the_path(tmp_path):
    """The file system's refusal (here /proc, which takes no new file even from root, and a
    directory where the file is to go) is one sentence with exit status 74, not an OSError."""
    target = Path("/proc/flangecal_test.txt")
    with pytest.raises(FileSystemError, match=r"cannot write '/proc/flangecal_test.txt': ") as e:
        _io.atomic_write_text(target, "x")
    assert e.value.exit_code == 74
    (tmp_path / "out.json").mkdir()
    with pytest.raises(FileSystemError, match=r"out.json': Is a directory\.$"):
        _io.atomic_write_text(tmp_path / "out.json", "x")
    assert os.listdir(tmp_path / "out.json") == [] and len(os.listdir(tmp_path)) == 1


@pytest.mark.skipif(not os.path.exists("/proc/self/mem"), reason="needs Linux /proc")
def test_a_refused_read_is_a_file_system_error_with_the_reason(tmp_path):
    """A file that exists but whose read the system refuses (/proc/self/mem reads as EIO at
    offset 0, even for root): the reason, exit status 74; a missing file stays an input error."""
    with pytest.raises(FileSystemError, match=r"session file '/proc/self/mem' cannot be read: "
                                              r"Input/output error\."):
        _io.read_text("/proc/self/mem", "session")
    with pytest.raises(InputError, match="does not exist"):
        _io.read_text(tmp_path / "afile" / "x.yaml", "session")
    with pytest.raises(InputError, match="is a directory"):
        _io.read_text(tmp_path, "session")


def _tree(root: Path) -> dict:
    """Every file below ``root`` (hidden ones too) → its content."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_output_folder_new_is_one_rename_and_an_abandoned_one_leaves_nothing(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    with _io.OutputFolder(out, "--out") as f:
        _io.atomic_write_text(f.path / "x.txt", "x")
        _io.atomic_write_text(f.path / "sub" / "y.txt", "y")
        assert f.path.parent == out.parent and not out.exists()
        assert f.commit() == [out / "sub" / "y.txt", out / "x.txt"]
    assert _tree(tmp_path) == {"a/b/out/sub/y.txt": b"y", "a/b/out/x.txt": b"x"}
    assert out.stat().st_mode & 0o777 == 0o777 & ~_io._umask()  # not mkdtemp's 0700
    # no commit (an error while writing): the folder and its missing parents are not made
    with pytest.raises(InputError):
        with _io.OutputFolder(tmp_path / "c" / "d" / "out", "--out") as f:
            _io.atomic_write_text(f.path / "x.txt", "x")
            raise InputError("stop")
    assert sorted(os.listdir(tmp_path)) == ["a"]


def test_output_folder_names_the_output_not_its_temporary_folder(tmp_path):
    """A write the file system refuses inside the temporary folder is reported under the name
    the file would have had in the output folder."""
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(FileSystemError) as e:
        with _io.OutputFolder(out, "--out") as f:
            (f.path / "report.html").mkdir()
            _io.atomic_write_text(f.path / "report.html", "x")
    assert str(e.value) == f"cannot write '{out / 'report.html'}': Is a directory."
    assert os.listdir(out) == []


def test_output_folder_rolls_back_a_rename_failing_part_way(tmp_path, monkeypatch):
    """Into an existing folder: the 3rd of 4 renames fails (the disk, a permission): the two
    files already moved in are put back as they were (one replaced, one new removed), the new
    subfolder goes, the user's own file is untouched, no temporary folder is left."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("old a")
    (out / "c.txt").write_text("old c")
    (out / "mine.txt").write_text("my own")
    before = _tree(out)
    real_replace = os.replace
    calls = []

    def replace(src, dst):
        if Path(dst).parent in (out, out / "sub") and ".out." in str(src):
            calls.append(dst)
            if len(calls) == 3:
                raise OSError(28, "No space left on device", str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(FileSystemError) as e:
        with _io.OutputFolder(out, "--out") as f:
            for name in ("a.txt", "b.txt", "c.txt", "sub/d.txt"):
                _io.atomic_write_text(f.path / name, f"new {name}")
            f.commit()
    assert str(e.value) == (f"cannot write '{out / 'c.txt'}': No space left on device; nothing "
                            f"in '{out}' was changed.")
    # the 4th rename puts the earlier a.txt back (b.txt, new, is removed)
    assert calls == [out / "a.txt", out / "b.txt", out / "c.txt", out / "a.txt"]
    assert _tree(out) == before and sorted(os.listdir(out)) == ["a.txt", "c.txt", "mine.txt"]
    # the same set without the failure: replaced, added, the user's file kept
    monkeypatch.setattr(os, "replace", real_replace)
    with _io.OutputFolder(out, "--out") as f:
        for name in ("a.txt", "b.txt", "c.txt", "sub/d.txt"):
            _io.atomic_write_text(f.path / name, f"new {name}")
        f.commit()
    assert _tree(out) == {"a.txt": b"new a.txt", "b.txt": b"new b.txt", "c.txt": b"new c.txt",
                          "mine.txt": b"my own", "sub/d.txt": b"new sub/d.txt"}


def test_output_folder_checks_every_target_before_moving_any(tmp_path):
    """A directory where a file goes (or a file where a folder goes) is found before the first
    rename: an InputError naming it, nothing changed."""
    out = tmp_path / "out"
    (out / "z.txt").mkdir(parents=True)
    (out / "a.txt").write_text("old a")
    for blocked, names, message in (
            ("z.txt", ("a.txt", "z.txt"),
             "'z.txt': '{out}/z.txt' is a directory, expected a file"),
            ("sub", ("a.txt", "sub/y.txt"),
             "'sub/y.txt': '{out}/sub' is a file, expected a folder")):
        if blocked == "sub":
            (out / "sub").write_text("a file")
        before = _tree(out)
        with pytest.raises(InputError, match=re.escape(message.format(out=out))):
            with _io.OutputFolder(out, "--out") as f:
                for name in names:
                    _io.atomic_write_text(f.path / name, "new")
                f.commit()
        assert _tree(out) == before and not [p for p in out.iterdir() if p.name[0] == "."]


def test_output_folder_writes_where_the_os_resolves_the_path(tmp_path):
    """``link/..`` is the link target's parent for the OS (and for the checks before the run):
    the outputs go there, not beside the link by a textual '..' fold."""
    from flangecal._io import OutputFolder, atomic_write_text

    (tmp_path / "elsewhere" / "dir").mkdir(parents=True)
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "sym").symlink_to(tmp_path / "elsewhere" / "dir")
    (tmp_path / "work" / "result.json").write_text("mine\n")
    with OutputFolder(tmp_path / "work" / "sym" / "..", "--out") as out:
        atomic_write_text(out.path / "result.json", "{}\n")
        out.commit()
    assert (tmp_path / "elsewhere" / "result.json").read_text() == "{}\n"
    assert (tmp_path / "work" / "result.json").read_text() == "mine\n"


def test_output_folder_moves_across_file_systems(tmp_path, monkeypatch):
    """A subfolder of the output on another file system (a symlinked images/): a rename there
    fails with EXDEV, so the file is copied beside its target and renamed over it."""
    import errno

    from flangecal import _io

    out_dir = tmp_path / "out"
    out_dir.mkdir()
    real_replace = os.replace
    crossed = []

    def replace(src, dst):
        # the staged file itself moving in (not the atomic write into the staging folder)
        if os.path.basename(src) == "b.txt" and os.path.dirname(dst) == str(out_dir):
            crossed.append(dst)
            raise OSError(errno.EXDEV, "Invalid cross-device link", str(src))
        return real_replace(src, dst)

    monkeypatch.setattr(_io.os, "replace", replace)
    with _io.OutputFolder(out_dir, "--out") as out:
        _io.atomic_write_text(out.path / "a.txt", "a\n")
        _io.atomic_write_text(out.path / "b.txt", "b\n")
        out.commit()
    assert crossed and (out_dir / "b.txt").read_text() == "b\n"
    assert sorted(p.name for p in out_dir.iterdir()) == ["a.txt", "b.txt"]


def test_csv_quoted_fields_after_spaces_and_rows_of_empty_cells(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text('"image", "role", "t_x"\n"a b.png", "calibrate", 1.5\n,,\n , ,\n')
    header, rows = _io.read_csv_rows(p, "shots")
    assert header == ["image", "role", "t_x"]
    assert rows == [(2, {"image": "a b.png", "role": "calibrate", "t_x": "1.5"})]
