"""Small I/O helpers shared by every reader and writer: YAML/CSV loading with clear errors,
finite-number checks, and atomic writes (never a half-written output)."""

from __future__ import annotations

import contextlib
import csv
import difflib
import errno
import json
import logging
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import yaml

from .errors import FileSystemError, InputError, file_system_error

logger = logging.getLogger(__name__)

#: A key whose similarity (difflib ratio) to a known key reaches this is taken for a misspelling
#: of it (thicknes 0.94, nosie 0.80); unrelated words score ≤ 0.67 (target_robot/target).
KEY_TYPO_CUTOFF = 0.75


class SuspectNumber(str):
    """A YAML scalar that YAML 1.1 would read as a number other than the one it looks like
    (``0475`` octal, ``20:30`` base 60): kept as its text, with ``problem`` saying why, and
    refused where a number is read."""

    def __new__(cls, text: str, problem: str):
        obj = super().__new__(cls, text)
        obj.problem = problem
        return obj


def _first_leaf(value: Any, test) -> Any:
    """The first value inside nested lists, tuples and dicts (``value`` itself if it is none of
    these) for which ``test`` is true, or None."""
    if isinstance(value, (list, tuple)):
        items = value
    elif isinstance(value, dict):
        items = value.values()
    else:
        return value if test(value) else None
    for v in items:
        found = _first_leaf(v, test)
        if found is not None:
            return found
    return None


def _opencv_yaml_loader() -> type:
    """A SafeLoader that also reads OpenCV FileStorage files (``%YAML:1.0`` / ``!!opencv-matrix``)
    and rejects a key given twice in one mapping (the YAML spec requires unique keys; PyYAML
    would silently keep the last one, e.g. the second of two ``shots:`` lines)."""

    class Loader(yaml.SafeLoader):
        def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
            if isinstance(node, yaml.MappingNode):
                first: dict = {}
                for key_node, _ in node.value:
                    if key_node.tag == "tag:yaml.org,2002:merge":
                        continue  # "<<: *anchor" may be overridden by the node's own keys
                    key = self.construct_object(key_node, deep=True)
                    try:
                        seen = first.get(key)
                    except TypeError:  # an unhashable key: PyYAML reports it itself
                        continue
                    if seen is not None:
                        raise yaml.constructor.ConstructorError(
                            None, None, f"key '{key}' is given twice (first at line {seen}), "
                            f"expected each key once", key_node.start_mark)
                    first[key] = key_node.start_mark.line + 1
            return super().construct_mapping(node, deep=deep)

    def construct_opencv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> dict:
        mapping = loader.construct_mapping(node, deep=True)
        mapping["__opencv_matrix__"] = True
        return mapping

    def construct_number(loader: yaml.SafeLoader, node: yaml.ScalarNode):
        # YAML 1.1 (PyYAML) reads 075 as octal 61 and 20:30 as base 60 (1230): a zero-padded
        # DH length or a time-like typo would become another number without a word.
        text = str(node.value)
        digits = text.replace("_", "").lstrip("+-")
        if ":" in text:
            problem = (f"'{text}', which YAML reads as a base-60 number; expected a decimal "
                       f"number")
        elif len(digits) > 1 and digits[0] == "0" and digits.isdigit() and digits.strip("0"):
            problem = (f"'{text}', whose leading zero makes YAML read an octal number; "
                       f"expected a decimal number without it")
        else:
            ctor = (yaml.SafeLoader.construct_yaml_int if node.tag.endswith(":int")
                    else yaml.SafeLoader.construct_yaml_float)
            return ctor(loader, node)
        # refused only where a number is read (parse_float, finite_array): the same text in a
        # field flangecal does not read (a camera's serial number) is no error
        return SuspectNumber(text, f"{problem} (line {node.start_mark.line + 1})")

    Loader.add_constructor("tag:yaml.org,2002:int", construct_number)
    Loader.add_constructor("tag:yaml.org,2002:float", construct_number)
    Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", construct_opencv_matrix)
    Loader.add_constructor("tag:yaml.org,2002:opencv-nd-matrix", construct_opencv_matrix)
    return Loader


_LOADER = _opencv_yaml_loader()


def read_text(path: str | os.PathLike, what: str) -> str:
    p = Path(path)
    data = read_bytes(p, f"{what} file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{what} file '{p}' is not UTF-8 text.") from None


def read_bytes(path: str | os.PathLike, what: str, expected: str = "a file") -> bytes:
    """The content of the file ``path``: InputError when it is missing or a directory (``what``
    names it, ``expected`` what should be there), FileSystemError (with the system's reason)
    when the file system refuses the read."""
    try:  # the open() itself decides: os.access and exists() say yes to root, or hide EACCES
        with open(path, "rb") as fh:
            return fh.read()
    except (FileNotFoundError, NotADirectoryError):
        raise InputError(f"{what} '{path}' does not exist.") from None
    except IsADirectoryError:
        raise InputError(f"{what} '{path}' is a directory, expected {expected}.") from None
    except OSError as exc:
        raise FileSystemError(f"{what} '{path}' cannot be read: {exc.strerror or exc}.") from None


def load_yaml(path: str | os.PathLike, what: str) -> dict:
    """Read a YAML mapping; OpenCV's ``%YAML:1.0`` header and ``!!opencv-matrix`` tags are accepted."""
    text = read_text(path, what)
    lines = text.splitlines()
    # OpenCV 4 writes "%YAML:1.0", which PyYAML rejects; OpenCV 5 writes "%YAML 1.2". The line
    # is blanked, not dropped, so that the line numbers in messages stay those of the file.
    if lines and lines[0].startswith("%YAML"):
        lines[0] = ""
    text = "\n".join(lines)
    try:
        data = yaml.load(text, Loader=_LOADER)  # noqa: S506 - SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid syntax"
        raise InputError(f"{what} file '{path}' is not valid YAML{where}: {problem}.") from None
    if data is None:
        raise InputError(f"{what} file '{path}' is empty, expected a YAML mapping.")
    if not isinstance(data, dict):
        raise InputError(f"{what} file '{path}' must contain a YAML mapping, found {type(data).__name__}.")
    return data


def check_known_keys(doc: dict, known: Iterable[str], where: str, field: str | None = None) -> None:
    """InputError for a key of mapping ``doc`` that looks like a misspelt known key; a warning
    for any other key that is not in ``known``.

    A misspelt optional key (``thicknes``, ``pose_fromat``, ``couplng``, or a ``_``-separated
    part of one such as ``offset`` for ``theta_offset``) would otherwise be ignored and its default used without
    a word, so it stops the run with the nearest known key named.  A key unlike every known one (a note, a field of another tool) is reported and
    ignored: the file may carry more than flangecal reads.  ``field`` names the mapping inside
    the file (None: the file's top level).
    """
    known = list(known)
    inside = f" in '{field}'" if field else ""
    for key in doc:
        if key in known:
            continue
        name = str(key).lower()
        close = difflib.get_close_matches(name, known, n=1, cutoff=KEY_TYPO_CUTOFF)
        # the '_'-separated part of a known key is meant as that key (offset: theta_offset)
        parts = set(name.split("_"))
        close = close or [k for k in known if len(name) >= 3 and parts < set(k.split("_"))][:1]
        if close:
            raise InputError(f"{where}: unknown field '{key}'{inside} (did you mean "
                             f"'{close[0]}'?), expected only {', '.join(known)}.")
        logger.warning("%s: field '%s'%s is not one flangecal reads (%s); ignored.", where, key,
                       inside, ", ".join(known))


def read_csv_rows(path: str | os.PathLike, what: str) -> tuple[list[str], list[tuple[int, dict]]]:
    """Read a CSV with a header; ``#`` comment lines, blank lines and lines of empty fields only
    (``,,,``) are skipped; spaces after a comma are not part of the next field.

    Returns the header and ``(line_number, row_dict)`` pairs (1-based line numbers, for messages).
    """
    text = read_text(path, what)
    numbered = [(i + 1, line) for i, line in enumerate(text.splitlines())
                if line.strip() and not line.lstrip().startswith("#")]
    if not numbered:
        raise InputError(f"{what} file '{path}' is empty, expected a header line and rows.")
    separators = ((";", "semicolons"), ("\t", "tabs"), ("|", "vertical bars"))

    def wrong_separator(lineno: int, name: str) -> InputError:
        return InputError(f"{what} file '{path}' line {lineno}: the header's fields are separated "
                          f"by {name}, expected commas (with '.' as the decimal point).")

    # Excel writes a first line "sep=;" naming its list separator
    first = numbered[0][1].strip()
    if len(first) == 5 and first.lower().startswith("sep="):
        if first[4] != ",":
            raise wrong_separator(numbered[0][0], dict(separators).get(first[4], repr(first[4])))
        numbered = numbered[1:]
        if not numbered:
            raise InputError(f"{what} file '{path}' is empty, expected a header line and rows.")
    # skipinitialspace: "a", "b" (a space after each comma) quotes its fields like "a","b"
    reader = csv.reader([line for _, line in numbered], skipinitialspace=True)
    rows = list(reader)
    # a spreadsheet's trailing rows of empty cells (",,,,") are blank lines
    kept = [k for k, r in enumerate(rows) if k == 0 or any(v.strip() for v in r)]
    numbered = [numbered[k] for k in kept]
    rows = [rows[k] for k in kept]
    # column names are matched case-insensitively (a KUKA user writes t_A, t_B, t_C); the
    # messages quote them as written
    written = [h.strip() for h in rows[0]]
    header = [h.lower() for h in written]
    if len(header) == 1:
        # A spreadsheet export with another list separator reads as one column per line.
        for sep, name in separators:
            if sep in rows[0][0]:
                raise wrong_separator(numbered[0][0], name)
    # Spreadsheets also add empty columns after the last one ("a,b,,"): left out when empty.
    n_named = len(header)
    while n_named > 1 and not header[n_named - 1]:
        n_named -= 1
    for k, name in enumerate(header[:n_named]):
        if not name:
            raise InputError(f"{what} file '{path}' line {numbered[0][0]}: column {k + 1} of the "
                             f"header has no name, expected a name for every column.")
        if name in header[:k]:
            first = written[header.index(name)]
            same = f"'{written[k]}'" + (f" (as '{first}')" if first != written[k] else "")
            raise InputError(f"{what} file '{path}' line {numbered[0][0]}: duplicate column "
                             f"{same} in the header, expected each column once (names are "
                             f"read without regard to case).")
    header = header[:n_named]
    out = []
    for (lineno, _), values in zip(numbered[1:], rows[1:]):
        if len(values) > n_named and not any(v.strip() for v in values[n_named:]):
            values = values[:n_named]
        if len(values) != len(header):
            raise InputError(
                f"{what} file '{path}' line {lineno}: {len(values)} fields, expected {len(header)} "
                f"as in the header.")
        out.append((lineno, {h: v.strip() for h, v in zip(header, values)}))
    return header, out


def parse_float(value: Any, where: str, field: str) -> float:
    """A finite float, or an InputError naming ``where`` and ``field``.

    Python's ``float`` also reads ``1_0`` as 10 and YAML's ``true`` as 1; in a data file an
    underscore is a typo and a boolean no number.
    """
    if isinstance(value, SuspectNumber):
        raise InputError(f"{where}: field '{field}' is {value.problem}.")
    try:
        if (isinstance(value, str) and "_" in value) or isinstance(value, (bool, np.bool_)):
            raise ValueError(value)
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{where}: field '{field}' is '{value}', expected a number.") from None
    if not math.isfinite(x):
        raise InputError(f"{where}: field '{field}' is {value}, expected a finite number.")
    return x


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_)) or (isinstance(value, np.ndarray)
                                                  and value.dtype == bool)


def finite_array(value: Any, where: str, field: str, shape: tuple | None = None) -> np.ndarray:
    """A float64 array of the given shape (None entries = any size) with only finite values
    (a YAML ``true``/``false`` among them is no number, though numpy reads it as 1/0)."""
    suspect = _first_leaf(value, lambda v: isinstance(v, SuspectNumber))
    if suspect is not None:
        raise InputError(f"{where}: field '{field}' holds {suspect.problem}.")
    try:
        if _first_leaf(value, _is_bool) is not None:
            raise ValueError(value)
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: field '{field}' must be numeric.") from None
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
        if not ok:
            want = "×".join("N" if s is None else str(s) for s in shape)
            raise InputError(f"{where}: field '{field}' has shape {arr.shape}, expected {want}.")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: field '{field}' contains NaN or infinite values.")
    return arr


def check_writable_dir(path: str | os.PathLike, what: str) -> Path:
    """``path`` as a folder that exists or can be created, checked before any work is done.

    InputError naming ``what`` (e.g. ``"--out"``) when ``path`` is a file, or the nearest
    existing folder above it is a file or not writable (probed with a temporary folder, removed
    again; nothing else is created).
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{what} '{out}' exists and is not a directory.")
    anchor = out.absolute()
    while not anchor.exists():
        anchor = anchor.parent
    if not anchor.is_dir():
        raise InputError(f"{what} '{out}' cannot be created: '{anchor}' is a file, expected a "
                         f"directory.")
    try:  # a real probe: os.access says yes to root on read-only mounts and /proc
        os.rmdir(tempfile.mkdtemp(prefix=".flangecal-probe-", dir=str(anchor)))
    except OSError as exc:
        raise InputError(f"{what} '{out}' cannot be created: directory '{anchor}' is not "
                         f"writable ({exc.strerror}).") from None
    return out


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write a file atomically: a temporary file beside it, then a rename.

    FileSystemError naming ``path`` when the file system refuses (disk full, file too large,
    read-only, permission denied, a directory of that name, ...).
    """
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise file_system_error(exc, "create the folder", p.parent) from None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=str(p.parent))
    except OSError as exc:
        raise file_system_error(exc, "write", p) from None
    try:
        # mkstemp creates the file 0600; give it the mode an ordinary open() would (umask).
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise file_system_error(exc, "write", p) from None
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def check_output_targets(out_dir: str | os.PathLike, names: Iterable[str | os.PathLike],
                         what: str) -> None:
    """InputError when a file of ``names`` (paths relative to ``out_dir``) cannot be put there:
    a directory of its name is in the way, or a file where one of its folders goes. Checked
    before any work and again just before anything is moved in (:class:`OutputFolder`)."""
    out = Path(out_dir)
    for name in names:
        rel = Path(name)
        for k in range(1, len(rel.parts)):
            folder = out.joinpath(*rel.parts[:k])
            if os.path.lexists(folder) and not folder.is_dir():
                raise InputError(f"{what} '{out_dir}' cannot receive '{rel}': '{folder}' is a "
                                 f"file, expected a folder (remove or rename it).")
        target = out / rel
        if target.is_dir() and not target.is_symlink():  # a link itself is simply replaced
            raise InputError(f"{what} '{out_dir}' cannot receive '{rel}': '{target}' is a "
                             f"directory, expected a file or nothing of that name (remove or "
                             f"rename it).")


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def make_dirs(path: Path, made: list[Path]) -> None:
    """Create the folder ``path`` and its missing parents, appending each one made to ``made``
    (outermost first; OSError as raised)."""
    missing = []
    while not os.path.lexists(path) and path != path.parent:
        missing.append(path)
        path = path.parent
    for folder in reversed(missing):
        try:
            os.mkdir(folder)
        except FileExistsError:  # made meanwhile by someone else: not ours to remove
            continue
        made.append(folder)


def remove_dirs(made: list[Path]) -> None:
    """Remove the folders of :func:`make_dirs` again, innermost first, those left empty only."""
    for folder in reversed(made):
        try:
            os.rmdir(folder)
        except OSError:
            pass


def _temp_dir(where: Path, name: str) -> Path:
    try:
        return Path(tempfile.mkdtemp(prefix=f".{name}.", dir=str(where)))
    except OSError as exc:
        raise file_system_error(exc, "create a temporary folder in", where) from None


class OutputFolder:
    """A folder of outputs written all or nothing::

        with OutputFolder(out_dir, "--out") as out:
            atomic_write_text(out.path / "result.json", ...)
            out.commit()

    The files are written below :attr:`path`, a temporary folder ``.NAME.*`` inside ``out_dir``
    when it exists (every rename then stays on its file system), else beside it. :meth:`commit`
    moves them in: a new ``out_dir`` is that folder renamed, in one step; into an existing one,
    once every target was checked (:func:`check_output_targets`) and every file about to be
    replaced was linked (or copied) aside, file by file, and a rename that fails puts back what
    was replaced and removes what was added. Leaving the block without a commit removes the
    temporary folder and the folders made for it: ``out_dir`` stays as it was. A write into
    :attr:`path` that the file system refuses is reported under its name in ``out_dir``.
    """

    def __init__(self, out_dir: str | os.PathLike, what: str):
        self.out_dir = Path(out_dir)
        self.what = what  # names out_dir in messages ("--out")
        self.path: Path | None = None
        # as the OS (and the checks before the run) resolve it: link/.. too
        self._out = Path(self.out_dir).resolve()
        self._made: list[Path] = []  # folders made for the output (missing parents of out_dir)
        self._committed = False

    def __enter__(self) -> "OutputFolder":
        out = self._out
        home = out if out.is_dir() else out.parent
        try:
            make_dirs(home, self._made)
        except OSError as exc:
            remove_dirs(self._made)
            raise file_system_error(exc, "create the folder", exc.filename or home) from None
        try:
            self.path = _temp_dir(home, out.name)
            # mkdtemp makes it 0700; renamed into a new out_dir it must get an ordinary mode
            os.chmod(self.path, 0o777 & ~_umask())
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        stage, self.path = self.path, None
        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)
        if not self._committed:
            remove_dirs(self._made)
        if isinstance(exc, FileSystemError) and stage is not None and str(stage) in str(exc):
            # the temporary folder is gone and means nothing to the user: name the output
            raise FileSystemError(str(exc).replace(str(stage), str(self.out_dir))) from None

    def commit(self) -> list[Path]:
        """Move the files written below :attr:`path` into ``out_dir``; their paths there."""
        stage = self.path
        files = sorted(p.relative_to(stage) for p in stage.rglob("*")
                       if p.is_symlink() or not p.is_dir())
        out = self._out
        if not os.path.lexists(out):
            try:
                os.replace(stage, out)
            except OSError as exc:
                raise file_system_error(exc, "create the folder", self.out_dir) from None
            self.path = None
        else:
            check_output_targets(self.out_dir, files, self.what)
            _move_in(stage, out, files, self.out_dir)
        self._committed = True
        return [self.out_dir / f for f in files]


def _replace(src: Path, dst: Path) -> None:
    """``os.replace``, also where ``dst``'s folder is on another file system (a symlinked
    subfolder): then a copy beside ``dst`` first, renamed over it, so ``dst`` is still never
    half-written."""
    try:
        os.replace(src, dst)
    except OSError as exc:
        if exc.errno != errno.EXDEV:
            raise
        fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", dir=str(dst.parent))
        os.close(fd)
        try:
            shutil.copy2(src, tmp)
            os.replace(tmp, dst)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        os.unlink(src)


def _move_in(stage: Path, out: Path, files: list[Path], shown: Path) -> None:
    """Rename ``stage/f`` to ``out/f`` for every ``f`` in ``files``, all or nothing (see
    :class:`OutputFolder`); ``shown`` is ``out`` as the user gave it, for messages."""
    keep = _temp_dir(out, out.name)
    kept: dict[Path, Path] = {}
    for k, rel in enumerate(files):
        target = out / rel
        if not os.path.lexists(target):
            continue
        aside = keep / str(k)
        try:
            try:
                os.link(target, aside, follow_symlinks=False)
            except OSError:  # no hard links on this file system (FAT, some network mounts)
                shutil.copy2(target, aside, follow_symlinks=False)
        except OSError as exc:
            shutil.rmtree(keep, ignore_errors=True)
            raise FileSystemError(f"cannot keep a copy of '{shown / rel}' while it is replaced: "
                                  f"{exc.strerror or exc}; nothing in '{shown}' was changed.") \
                from None
        kept[rel] = aside
    made: list[Path] = []
    moved: list[Path] = []
    try:
        for rel in files:
            make_dirs((out / rel).parent, made)
            _replace(stage / rel, out / rel)
            moved.append(rel)
    except BaseException as exc:  # an interrupt as well: never a half-replaced set
        failed, restored = rel, True
        for done_rel in reversed(moved):
            try:
                if done_rel in kept:
                    os.replace(kept.pop(done_rel), out / done_rel)
                else:
                    os.unlink(out / done_rel)
            except OSError:
                restored = False
        remove_dirs(made)
        if restored:
            shutil.rmtree(keep, ignore_errors=True)
        if not isinstance(exc, OSError):
            raise
        outcome = (f"nothing in '{shown}' was changed" if restored else
                   f"not every replaced file could be put back, the earlier ones are in "
                   f"'{keep}'")
        raise FileSystemError(f"cannot write '{shown / failed}': {exc.strerror or exc}; "
                              f"{outcome}.") from None
    shutil.rmtree(keep, ignore_errors=True)


def to_jsonable(obj: Any) -> Any:
    """Convert numpy arrays/scalars (recursively) to plain lists and floats for JSON/YAML."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps_json(obj: Any) -> str:
    return json.dumps(to_jsonable(obj), indent=2) + "\n"


def write_csv(path: str | os.PathLike, header: list[str], rows: Iterable[Iterable[Any]]) -> None:
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in r])
    atomic_write_text(path, buf.getvalue())
