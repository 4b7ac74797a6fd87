"""``flangecal calibrate SESSION [--method ml|paper] [--json] [--out DIR] [--skip-failed-shots]``.

Calibrates ``cam2vflange`` and ``tbase2vbase`` from a ``session.yaml`` and validates them.
``--json`` prints only the ``flangecal.result/1`` document on stdout. ``--out DIR`` writes
``result.json``, ``result.yaml``, the exports and ``report.html`` — all computed first, written
into a temporary folder and then moved into place all or nothing, so a failure never leaves a
half-written output. ``--skip-failed-shots`` leaves out shots whose image fails detection (one
warning each; listed as ``skipped`` in the result) instead of stopping with exit status 3.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
from pathlib import Path

import numpy as np
import yaml

from .._io import (OutputFolder, atomic_write_text, check_output_targets, check_writable_dir,
                   dumps_json, to_jsonable)
from ..calib.calibrate import (METHODS, RESULT_FORMAT, CalibrationResult, calibrate,
                               result_document)
from ..errors import InputError
from ..export import EXPORT_FILES

log = logging.getLogger(__name__)


def _matrix_lines(T) -> list[str]:
    return ["  [" + ", ".join(f"{v:11.5f}" for v in row) + "]" for row in np.asarray(T)]


def summary_text(result: CalibrationResult, doc: dict) -> str:
    """Human-readable summary (stdout without ``--json``)."""
    lines = [f"flangecal calibrate: method {result.method}, base link: {result.base_link_mode}, "
             f"{sum(s.role == 'calibrate' for s in result.shots)} calibrate / "
             f"{sum(s.role == 'validate' for s in result.shots)} validate shots, "
             f"{result.seconds:.1f} s"]
    for name in ("cam2vflange", "tbase2vbase"):
        s = doc["std"][name]
        r, t = s["rotation_deg"], s["translation_mm"]
        if r is None or t is None or not (math.isfinite(r) and math.isfinite(t)):
            lines.append(f"{name}  (1σ unknown: {s.get('source', 'no covariance')} undefined "
                         f"for these shots)")
        else:
            lines.append(f"{name}  (1σ {r:.4f}°, {t:.4f} mm)")
        lines += _matrix_lines(getattr(result, name))
    lines.append("shots:")
    for s in result.shots:
        extra = f", weight {s.weight:.4f}" if s.weight is not None else ""
        if s.excluded:
            extra += ", LEFT OUT (inconsistent with the other shots)"
        lines.append(f"  {s.image:32s} {s.role:9s} RMS {s.rms_px:.3f} px under the model "
                     f"(single image {s.rms_px_single:.3f} px){extra}")
    for k in result.skipped:
        lines.append(f"  {k['image']:32s} {k['role']:9s} SKIPPED (detection failed, shots line "
                     f"{k['line']})")
    j = result.joint
    if j is not None and j.target_noise is not None and j.vision_noise is not None:
        lines.append(f"reading noise used (1σ per axis): target {j.target_noise.rotation_deg:.2g}° "
                     f"/ {j.target_noise.translation_mm:.2g} mm ({j.reading_noise_scale[0]:.2g}× "
                     f"declared), vision {j.vision_noise.rotation_deg:.2g}° / "
                     f"{j.vision_noise.translation_mm:.2g} mm ({j.reading_noise_scale[1]:.2g}× "
                     f"declared)")
    if result.validation:
        lines.append("validation (predicted vs. read target flange):")
        for v in result.validation:
            lines.append(f"  {v.image:32s} normal {v.normal_error_deg:.4f}°, rotation "
                         f"{v.rotation_error_deg:.4f}°, position {v.position_error_mm:.3f} mm")
    for w in result.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines) + "\n"


def write_outputs(result: CalibrationResult, doc: dict, out_dir: Path) -> list[Path]:
    """Write result.json, result.yaml, exports and report.html into ``out_dir``, all or nothing
    (:class:`~flangecal._io.OutputFolder`: staged in a temporary folder, then moved in)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out '{out_dir}' exists and is not a directory.")
    with OutputFolder(out_dir, "--out") as out:
        tmp = out.path
        atomic_write_text(tmp / "result.json", dumps_json(doc))
        atomic_write_text(tmp / "result.yaml",
                          yaml.safe_dump(to_jsonable(doc), sort_keys=False, allow_unicode=True))
        try:
            from ..export import write_exports
        except ImportError:  # pragma: no cover - the exports module is part of the package
            write_exports = None
        if write_exports is not None:
            write_exports(doc, tmp)
        try:
            from ..report.html import write_report
        except ImportError:  # pragma: no cover
            write_report = None
        if write_report is not None:
            residuals = {}
            write_report(doc, tmp / "report.html", session=result.session_path,
                         residuals=residuals or None)
        return out.commit()


#: The files ``--out DIR`` receives (write_outputs), for the overwrite check before any work.
OUTPUT_FILES = ("result.json", "result.yaml", *EXPORT_FILES, "report.html")


def _holds_flangecal_result(out_dir: Path) -> bool:
    """Whether ``out_dir/result.json`` is a ``flangecal.result/1`` document (an earlier run)."""
    try:
        return json.loads((out_dir / "result.json").read_text()).get("format") == RESULT_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def check_out_dir(out: str | os.PathLike, force: bool) -> Path:
    """``--out DIR``, checked before any work: writable, and not about to overwrite a file that
    no earlier flangecal run wrote (``--out .`` beside a user's own ``easy_handeye.yaml``),
    unless ``force``. Re-running into the folder of an earlier result replaces it quietly."""
    out_dir = check_writable_dir(out, "--out")
    if out_dir.is_dir():  # a directory of an output's name stops the run even with --force
        check_output_targets(out_dir, OUTPUT_FILES, "--out")
    if out_dir.is_dir() and not force and not _holds_flangecal_result(out_dir):
        clash = [name for name in OUTPUT_FILES if (out_dir / name).exists()]
        if clash:
            raise InputError(f"--out '{out_dir}' already holds '{clash[0]}', which no earlier "
                             f"flangecal result there wrote; choose another directory or pass "
                             f"--force to replace it.")
    return out_dir


def run(args) -> int:
    if args.out:  # before any work: a bad --out must not cost a whole calibration
        check_out_dir(args.out, args.force)
    result = calibrate(args.session, method=args.method,
                       allow_inconsistent=args.allow_inconsistent,
                       reading_noise=args.reading_noise,
                       skip_failed_shots=args.skip_failed_shots)
    doc = result_document(result)
    if args.out:
        write_outputs(result, doc, Path(args.out))
    if args.json:
        sys.stdout.write(dumps_json(doc))
    else:
        sys.stdout.write(summary_text(result, doc))
        if args.out:
            sys.stdout.write(f"written to {args.out}\n")
    if args.json:  # the text summary already lists them
        for w in result.warnings:
            log.warning("%s", w)  # the handler adds "flangecal calibrate: warning: "
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate", help="hand-eye cam2vflange and base link tbase2vbase from a session",
        description="Calibrate the camera on the vision robot's flange (cam2vflange) and the base "
                    "link (tbase2vbase) from a session.yaml, with uncertainties, and validate "
                    "them on the session's validate shots.")
    p.add_argument("session", help="session.yaml (formats.md)")
    p.add_argument("--method", choices=METHODS, default="ml",
                   help="ml: joint maximum-likelihood fit over all edge points (default); "
                        "paper: eq. (1) per shot and the paper's five-pose fusion")
    p.add_argument("--json", action="store_true",
                   help="print only the flangecal.result/1 document on stdout")
    p.add_argument("--allow-inconsistent", action="store_true",
                   help="return a result even when a shot contradicts the chain far beyond its "
                        "noise, or a tracker registration leaves residuals over 10 mm RMS "
                        "(default: refuse, exit status 5)")
    p.add_argument("--reading-noise", choices=("estimate", "declared"), default="estimate",
                   help="ml: scale the session's robots.*.noise by what the shots show "
                        "(default, with 9 or more calibrate shots), or use it as declared")
    p.add_argument("--skip-failed-shots", action="store_true",
                   help="leave out shots whose image fails detection (a warning each, listed as "
                        "'skipped' in the result) instead of stopping with exit status 3")
    p.add_argument("--out", metavar="DIR",
                   help="write result.json, result.yaml, exports and report.html into DIR")
    p.add_argument("--force", action="store_true",
                   help="with --out: replace files of the same names in DIR even when no earlier "
                        "flangecal result is there")
    p.set_defaults(func=run)
