"""``flangecal pose``: the flange pose (``flange2cam``) in each image, with its uncertainty."""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import cv2
import numpy as np

from .._io import (OutputFolder, atomic_write_bytes, check_output_targets, check_writable_dir,
                   dumps_json)
from ..camera import read_camera
from ..errors import FlangecalError, InputError
from ..flange import PRESETS, read_flange
from ..vision.flange_pose import METHODS, FlangePose, estimate_flange_pose, pose_notes
from ..vision.imageio import read_image

FORMAT = "flangecal.pose/1"


def pose_entry(name: str, pose: FlangePose | None, error: str | None) -> dict:
    """One image's entry of the ``flangecal.pose/1`` document."""
    if pose is None:
        return {"image": name, "ok": False, "error": error, "flange2cam": None,
                "normal_cam": None, "center_cam_mm": None,
                "std": {"normal_deg": None, "center_mm": None, "spin_deg": None},
                "rms_px": None, "alternative": None, "method": None, "missing_holes": [],
                "edge_offset_px": None, "hole_edge_offset_px": None, "tip_edge_offset_px": None,
                "edge_offset_held": None,
                "clipped_edge_fraction": None, "clipped_kept_fraction": None}
    measured = pose.method != "paper"  # the closed form does not look for clipping
    return {"image": name, "ok": True, "error": None, "flange2cam": pose.flange2cam,
            "normal_cam": pose.normal_cam, "center_cam_mm": pose.center_cam_mm,
            "std": dict(pose.std), "rms_px": pose.rms_px, "alternative": pose.alternative,
            "method": pose.method, "missing_holes": list(pose.missing_holes),
            "edge_offset_px": pose.edge_offset_px,
            "hole_edge_offset_px": pose.hole_edge_offset_px,
            "tip_edge_offset_px": pose.tip_edge_offset_px,
            "edge_offset_held": bool(pose.edge_offset_held) if measured else None,
            "clipped_edge_fraction": pose.clipped_edge_fraction if measured else None,
            "clipped_kept_fraction": pose.clipped_kept_fraction if measured else None}


def _fmt(v, spec: str) -> str:
    return "—" if v is None or not np.isfinite(v) else format(v, spec)


def _table(entries: list[dict]) -> str:
    head = (f"{'image':<28} {'ok':<3} {'centre x y z (mm)':>28} {'normal x y z':>26} "
            f"{'σn°':>7} {'σc mm':>7} {'σspin°':>7} {'rms px':>7}  missing")
    lines = [head, "-" * len(head)]
    for e in entries:
        name = e["image"] if len(e["image"]) <= 28 else "…" + e["image"][-27:]
        if not e["ok"]:
            lines.append(f"{name:<28} no  {e['error']}")
            continue
        c = e["center_cam_mm"]
        n = e["normal_cam"]
        s = e["std"]
        lines.append(f"{name:<28} yes {c[0]:9.3f}{c[1]:9.3f}{c[2]:10.3f} "
                     f"{n[0]:8.5f}{n[1]:9.5f}{n[2]:9.5f} {_fmt(s['normal_deg'], '7.4f')} "
                     f"{_fmt(s['center_mm'], '7.4f')} {_fmt(s['spin_deg'], '7.4f')} "
                     f"{_fmt(e['rms_px'], '7.3f')}  {', '.join(e['missing_holes']) or '-'}")
    return "\n".join(lines)


def _write_overlay(out_dir: Path, image_path: str, image, camera, flange, pose) -> None:
    from ..vision.overlay import draw_overlay

    overlay = draw_overlay(image, camera, flange, pose.flange2cam, edges=pose.observation)
    ok, buf = cv2.imencode(".png", overlay)
    if not ok:
        raise InputError(f"overlay for '{image_path}' could not be encoded as PNG.")
    atomic_write_bytes(Path(out_dir) / _overlay_name(image_path), buf.tobytes())


def _overlay_name(image_path: str) -> str:
    return f"{Path(image_path).stem}_overlay.png"


def _check_overlays(out_dir: str, images: list[str]) -> None:
    """InputError when two images would write the same overlay file (``a/shot.png`` and
    ``b/shot.png``: the second would silently replace the first), when ``out_dir`` is an
    input image's own folder (the next ``images/*.png`` would read the overlays as images), or
    when a directory has an overlay's name there."""
    out = Path(out_dir).resolve()
    for path in images:
        if Path(path).resolve().parent == out:
            raise InputError(f"--overlay '{out_dir}' is the folder of the input image '{path}', "
                             f"expected another folder (overlays there would be read as images "
                             f"by the next run on that folder).")
    first: dict[str, str] = {}
    for path in images:
        name = _overlay_name(path)
        if name in first:
            raise InputError(f"--overlay: images '{first[name]}' and '{path}' would both be drawn "
                             f"into '{name}', expected images with distinct file names.")
        first[name] = path
    if out.is_dir():
        check_output_targets(out_dir, first, "--overlay")


def run(args) -> int:
    camera = read_camera(args.camera)
    flange = read_flange(args.flange)
    if args.overlay:
        check_writable_dir(args.overlay, "--overlay")
        _check_overlays(args.overlay, args.images)
    # the overlays are staged and moved in after the last image, all or nothing: a run that
    # stops (a full disk) leaves DIR as it was, and no folder it made
    with (OutputFolder(args.overlay, "--overlay") if args.overlay
          else contextlib.nullcontext()) as overlays:
        entries = []
        notes: list[str] = []
        exit_code = 0
        for path in args.images:
            try:
                image = read_image(path)
                pose = estimate_flange_pose(image, camera, flange, method=args.method,
                                            image_name=path)
            except FlangecalError as exc:
                entries.append(pose_entry(path, None, str(exc)))
                exit_code = exit_code or exc.exit_code  # the first failure's kind: 2, 3, ...
                continue
            entries.append(pose_entry(path, pose, None))
            notes.extend(pose_notes(pose))
            if overlays is not None:
                _write_overlay(overlays.path, path, image, camera, flange, pose)
        if overlays is not None and any(e["ok"] for e in entries):
            overlays.commit()
    if args.json:
        sys.stdout.write(dumps_json({"format": FORMAT, "images": entries}))
    else:
        print(_table(entries))
        print(f"method {args.method}; 1σ from the linearised covariance of the edge fit"
              if args.method == "refined" else "method paper (no covariance model)")
    failed = [e for e in entries if not e["ok"]]
    for e in failed:
        print(f"flangecal pose: {e['error']}", file=sys.stderr)
    # after the failures: the first line on stderr stays the first failure's sentence
    for note in notes:
        print(f"flangecal pose: note: {note}", file=sys.stderr)
    return exit_code


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "pose", help="flange pose (flange2cam) in each image",
        description="Detect the flange in each image and estimate flange2cam (mm, camera frame) "
                    "with the paper's closed-form method or the refined maximum-likelihood fit "
                    "of all contour edges (default), with 1σ uncertainties.")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files")
    p.add_argument("--camera", required=True, metavar="FILE",
                   help="intrinsics: OpenCV YAML or ROS camera_info")
    p.add_argument("--flange", required=True, metavar="FILE|PRESET",
                   help=f"flange YAML or preset ({', '.join(PRESETS)})")
    p.add_argument("--method", choices=METHODS, default="refined",
                   help="paper: closed-form from the conics; refined: robust ML fit (default)")
    p.add_argument("--json", action="store_true",
                   help=f"one JSON document ({FORMAT}) on stdout")
    p.add_argument("--overlay", metavar="DIR",
                   help="write <stem>_overlay.png per image into DIR")
    p.set_defaults(func=run)
