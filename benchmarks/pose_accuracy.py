"""Accuracy of the single-image flange pose: paper method, refined ML fit, plain OpenCV baseline.

Protocol
--------
For each scene kind — thin plate (``RenderOptions.realistic()``) and 8 mm side wall in front of
a wrist body (``RenderOptions.thick()``), each at 1280×960 and 1024×768 with
``sim.poses.default_camera`` — ``--n`` random poses are drawn (``sample_flange2cam``: 280–520 mm,
tilt 5–55°), rendered, and the pose is estimated by

- ``paper``: ``estimate_flange_pose(method="paper")`` (the paper's closed form from sub-pixel
  conics);
- ``refined``: ``estimate_flange_pose(method="refined")``;
- ``opencv``: a plain baseline — Otsu threshold, contours, ``cv2.fitEllipse`` of the rim and
  the five holes, ``cv2.solvePnP`` on the six ellipse centres against the model centres (the
  pin told by the same geometry rule as the paper flange: the hole whose two neighbours on the
  pitch circle are nearest; of the two possible hole orders the one with the smaller
  reprojection error among those that face the camera).

A pose counts as detected when the method returns one, and its pin as correct when its x axis is
within 30° of the truth's.  Errors over the detected, correct-pin images: normal (angle between
face normals, deg), centre (Euclidean, mm), spin (rotation about the normal, deg); median and
95th percentile.

Run ``python benchmarks/pose_accuracy.py [--n N] [--seed S] [--kinds 1,3] [--no-docs]``; the table
is printed and (for the full default run) written into ``docs/pose.md`` between the
``pose_accuracy`` markers; a subset of kinds reproduces the full run's rows.  For
robustness checks, ``--wall-level``, ``--wall-shading`` and ``--wrist-level`` replace those
radiances of the thick scene kinds (the face is 0.72), and ``--response srgb``, ``--defocus R``
(with ``--gaussian-scale``) and ``--halo F`` give every kind a camera unlike the pipeline's edge
model (the sRGB curve instead of a power law, a flat-topped or long-tailed PSF); the table is
then only printed. ``--flange FILE`` measures another flange layout (its YAML as in
formats.md; e.g. your robot's ISO 9409-1 flange) and ``--distance LO,HI`` another range of
distances; the table is then only printed as well.

``--renderer raycast`` renders every image with the ray-traced ``sim.raycast`` instead — the
same scene kinds and pose distribution, a point light (a ring light at the lens with probability
``--ring-light``, default 1/3, else a lamp beside the camera) and random materials, holes and
sensor per image (``RaycastOptions.randomized``): a renderer the pipeline was not developed on,
whose hole interiors are lit and shaded (60 poses per kind by default; the default run goes into
``docs/pose.md`` between the ``pose_accuracy_raycast`` markers).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from flangecal.errors import FlangecalError
from flangecal.flange import paper_flange, read_flange
from flangecal.geometry.transforms import angle_between_deg, invert_transform
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.sim.raycast import RaycastOptions, raycast_flange
from flangecal.sim.render import RenderOptions, render_flange
from flangecal.vision.detect import to_gray
from flangecal.vision.flange_pose import estimate_flange_pose

START, END = "<!-- pose_accuracy:start -->", "<!-- pose_accuracy:end -->"
RAY_START, RAY_END = "<!-- pose_accuracy_raycast:start -->", "<!-- pose_accuracy_raycast:end -->"
DOC = Path(__file__).resolve().parents[1] / "docs" / "pose.md"
METHODS = ("paper", "refined", "opencv")


def scene_kinds():
    return [("thin 1280×960", 1280, 960, 0.0, RenderOptions.realistic()),
            ("thick 1280×960", 1280, 960, 8.0, RenderOptions.thick()),
            ("thin 1024×768", 1024, 768, 0.0, RenderOptions.realistic()),
            ("thick 1024×768", 1024, 768, 8.0, RenderOptions.thick())]


# --------------------------------------------------------------------------------------------
def opencv_baseline(image, camera, flange):
    """flange2cam (4, 4) from Otsu + fitEllipse + solvePnP on ellipse centres, or None."""
    gray = to_gray(image)
    u8 = np.clip(gray, 0, 255).astype(np.uint8)
    _, binary = cv2.threshold(cv2.GaussianBlur(u8, (5, 5), 1.0), 0, 255,
                              cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return None
    hierarchy = hierarchy[0]
    n_holes = len(flange.holes)
    best = None
    for i, c in enumerate(contours):
        if hierarchy[i][3] != -1 or len(c) < 20:
            continue
        children, j = [], hierarchy[i][2]
        while j != -1:
            if len(contours[j]) >= 6:
                children.append(contours[j])
            j = hierarchy[j][0]
        if len(children) < n_holes:
            continue
        children = sorted(children, key=cv2.contourArea, reverse=True)[:n_holes]
        area = cv2.contourArea(c)
        if best is None or area > best[0]:
            best = (area, c, children)
    if best is None:
        return None
    _, rim, holes = best
    outer = cv2.fitEllipse(rim)
    centres = np.array([cv2.fitEllipse(h)[0] for h in holes], dtype=np.float64)
    oc = np.array(outer[0], dtype=np.float64)
    # angles around the rim centre after mapping the rim ellipse to a circle (affine view)
    (a2, b2), th = np.array(outer[1]) / 2, math.radians(outer[2])
    rot = np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])
    local = (centres - oc) @ rot.T / np.array([a2, b2])
    ang = np.arctan2(local[:, 1], local[:, 0])
    order = np.argsort(ang)
    gaps = np.diff(np.concatenate([ang[order], ang[order][:1] + 2 * np.pi]))
    # hole k (in angular order) has neighbour gaps gaps[k-1] and gaps[k]
    pin_pos = int(np.argmin(gaps + np.roll(gaps, 1)))
    model = {h.name: (h.x, h.y) for h in flange.holes}
    names = [flange.pin.name] + [b.name for b in flange.bolts]
    model_angles = {n: math.atan2(model[n][1], model[n][0]) % (2 * np.pi) for n in names}
    ring = sorted(names, key=lambda n: model_angles[n])  # pin first (angle 0), then by angle
    K, dist = camera.K, camera.dist
    best_pose = None
    for direction in (1, -1):
        img_pts = [oc]
        obj_pts = [(0.0, 0.0, 0.0)]
        for k, name in enumerate(ring):
            idx = order[(pin_pos + direction * k) % n_holes]
            img_pts.append(centres[idx])
            obj_pts.append((*model[name], 0.0))
        obj = np.array(obj_pts, dtype=np.float64)
        img = np.array(img_pts, dtype=np.float64)
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            continue
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, rvec, tvec, True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        R = cv2.Rodrigues(rvec)[0]
        if float(R[:, 2] @ tvec.ravel()) > 0:
            continue  # the mirrored hole order fits a flange seen from behind
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        err = float(np.sqrt(np.mean(np.sum((proj[:, 0] - img) ** 2, axis=1))))
        if best_pose is None or err < best_pose[0]:
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec.ravel()
            best_pose = (err, T)
    return None if best_pose is None else best_pose[1]


def pose_errors(est, truth) -> tuple[float, float, float, bool]:
    """(normal deg, centre mm, spin deg, correct pin) of ``est`` against ``truth``."""
    normal = angle_between_deg(est[:3, 2], truth[:3, 2])
    centre = float(np.linalg.norm(est[:3, 3] - truth[:3, 3]))
    rel = invert_transform(truth) @ est  # est's axes in the true flange frame
    spin = math.degrees(math.atan2(rel[1, 0], rel[0, 0]))
    pin_ok = angle_between_deg(est[:3, 0], truth[:3, 0]) < 30.0
    return normal, centre, abs(spin), pin_ok


def run_kind(label, width, height, thickness, options, n, rng, methods=METHODS, flange=None,
             distance_mm=(280.0, 520.0), render=None):
    """Errors of each method over ``n`` random poses of one scene kind.  ``render(camera,
    flange, truth, rng) -> image`` replaces ``render_flange(…, options, rng)`` (e.g. the
    ray-traced renderer)."""
    camera = default_camera(width, height)
    flange = (paper_flange(thickness=thickness) if flange is None
              else dataclasses.replace(flange, thickness=thickness))
    rows = {m: [] for m in methods}
    detected = {m: 0 for m in methods}
    pin_ok = {m: 0 for m in methods}
    for _ in range(n):
        truth = sample_flange2cam(rng, camera, flange, distance_mm=distance_mm)
        image = (render_flange(camera, flange, truth, options, rng) if render is None
                 else render(camera, flange, truth, rng))
        for m in methods:
            try:
                if m == "opencv":
                    est = opencv_baseline(image, camera, flange)
                else:
                    est = estimate_flange_pose(image, camera, flange, method=m).flange2cam
            except FlangecalError:
                est = None
            if est is None:
                continue
            detected[m] += 1
            ne, ce, se, ok = pose_errors(est, truth)
            if ok:
                pin_ok[m] += 1
                rows[m].append((ne, ce, se))
    out = []
    for m in methods:
        e = np.array(rows[m]).reshape(-1, 3)
        def stat(col, q):
            return float(np.percentile(e[:, col], q)) if len(e) else float("nan")
        out.append({"kind": label, "method": m, "n": n, "detected": detected[m] / n,
                    "pin": pin_ok[m] / max(detected[m], 1),
                    "normal_med": stat(0, 50), "normal_p95": stat(0, 95),
                    "centre_med": stat(1, 50), "centre_p95": stat(1, 95),
                    "spin_med": stat(2, 50), "spin_p95": stat(2, 95),
                    "normal_max": stat(0, 100)})
    return out


def markdown(results, n, seed, seconds) -> str:
    lines = [f"Seed {seed}, {n} poses per scene kind, {seconds:.0f} s. Errors over detected "
             f"images with the right pin; median / 95th percentile, and the worst normal error. "
             f"(A pose on the wrong circle-pose branch has its x axis far off and counts as a "
             f"wrong pin.)", "",
             "| scene | method | detected | right pin | normal ° | worst normal ° | centre mm | "
             "spin ° |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['kind']} | {r['method']} | {100 * r['detected']:.0f} % | "
                     f"{100 * r['pin']:.0f} % | {r['normal_med']:.4f} / {r['normal_p95']:.4f} | "
                     f"{r['normal_max']:.3f} | "
                     f"{r['centre_med']:.4f} / {r['centre_p95']:.4f} | "
                     f"{r['spin_med']:.4f} / {r['spin_p95']:.4f} |")
    return "\n".join(lines)


def write_doc(text: str, start: str = START, end: str = END, path: Path = DOC) -> None:
    doc = path.read_text() if path.exists() else ""
    if start in doc and end in doc:
        head, rest = doc.split(start, 1)
        _, tail = rest.split(end, 1)
        doc = f"{head}{start}\n{text}\n{end}{tail}"
    else:
        doc = f"{doc.rstrip()}\n\n{start}\n{text}\n{end}\n"
    path.write_text(doc)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, help="poses per scene kind (default 100; 60 with "
                                          "--renderer raycast)")
    ap.add_argument("--renderer", choices=("sim", "raycast"), default="sim",
                    help="sim: sim.render with each kind's preset (default); raycast: the "
                         "ray-traced sim.raycast with RaycastOptions.randomized per image")
    ap.add_argument("--ring-light", type=float, default=1 / 3, metavar="P",
                    help="raycast: probability of a ring light at the lens (default 1/3)")
    ap.add_argument("--specular", type=float, metavar="S",
                    help="raycast: the face's and wall's Blinn–Phong weight instead of the "
                         "random draw (0–0.25): a glossy metal face, e.g. 0.5–0.8")
    ap.add_argument("--shininess", type=float, metavar="N",
                    help="raycast: the Blinn–Phong exponent instead of the random draw (5–40)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--kinds", default="all", help="comma-separated scene-kind indices (0-3)")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset")
    ap.add_argument("--no-docs", action="store_true", help="do not update docs/pose.md")
    ap.add_argument("--wall-level", type=float, help="side-wall radiance of the thick kinds")
    ap.add_argument("--wall-shading", type=float, help="side-wall shading of the thick kinds")
    ap.add_argument("--wrist-level", type=float, help="wrist-body radiance of the thick kinds")
    ap.add_argument("--response", choices=("gamma", "srgb"),
                    help="camera response of every kind (srgb: the IEC 61966-2-1 curve)")
    ap.add_argument("--defocus", type=float, metavar="R",
                    help="defocus disc radius (px) convolved with every kind's PSF; the Gaussian "
                         "part is then scaled by --gaussian-scale")
    ap.add_argument("--gaussian-scale", type=float, default=1.0,
                    help="factor on every kind's Gaussian PSF σ (default 1)")
    ap.add_argument("--halo", type=float, metavar="F",
                    help="share of the light in a wide halo (σ --halo-sigma px) for every kind")
    ap.add_argument("--halo-sigma", type=float, default=5.0)
    ap.add_argument("--flange", help="flange YAML or preset instead of the paper's flange (its "
                                     "thickness is each kind's: 0 or 8 mm)")
    ap.add_argument("--distance", default="280,520", help="camera-to-flange distance range, mm "
                                                          "(default 280,520)")
    args = ap.parse_args(argv)
    raycast = args.renderer == "raycast"
    if args.n is None:
        args.n = 60 if raycast else 100
    if raycast and (args.wall_level is not None or args.wall_shading is not None
                    or args.wrist_level is not None or args.response is not None
                    or args.defocus is not None or args.halo is not None
                    or args.gaussian_scale != 1.0):
        ap.error("the scene and camera overrides apply to --renderer sim only")
    if not raycast and (args.specular is not None or args.shininess is not None):
        ap.error("--specular and --shininess apply to --renderer raycast only")
    gloss = {name: value for name, value in (("specular", args.specular),
                                             ("shininess", args.shininess))
             if value is not None}
    render = None
    if raycast:
        def render(camera, flange_, truth, rng):
            opts = RaycastOptions.randomized(rng, truth, flange_.thickness > 0,
                                             ring_light=args.ring_light)
            # the draw itself is kept (the same scenes), only the lobe replaced
            return raycast_flange(camera, flange_, truth, dataclasses.replace(opts, **gloss),
                                  rng)
    flange = read_flange(args.flange) if args.flange else None
    distance_mm = tuple(float(v) for v in args.distance.split(","))
    kinds = list(enumerate(scene_kinds()))
    overrides = {name: value for name, value in (("wall_level", args.wall_level),
                                                 ("wall_shading", args.wall_shading),
                                                 ("wrist_level", args.wrist_level))
                 if value is not None}
    if overrides:
        kinds = [(i, (label + " " + " ".join(f"{k}={v:g}" for k, v in overrides.items()), w,
                      h, thick, dataclasses.replace(opts, **overrides)) if thick > 0
                  else (label, w, h, thick, opts)) for i, (label, w, h, thick, opts) in kinds]
    # a camera unlike the pipeline's edge model (non-Gaussian PSF, sRGB curve), on every kind
    camera_model = {}
    if args.response is not None:
        camera_model["response"] = args.response
    if args.defocus is not None:
        camera_model["defocus_radius_px"] = args.defocus
    if args.halo is not None:
        camera_model.update(halo_fraction=args.halo, halo_sigma_px=args.halo_sigma)
    if camera_model or args.gaussian_scale != 1.0:
        tag = " ".join(f"{k}={v}" for k, v in camera_model.items())
        if args.gaussian_scale != 1.0:
            tag += f" gaussian×{args.gaussian_scale:g}"
        kinds = [(i, (f"{label} {tag.strip()}", w, h, thick, dataclasses.replace(
            opts, blur_sigma_px=opts.blur_sigma_px * args.gaussian_scale, **camera_model)))
            for i, (label, w, h, thick, opts) in kinds]
        overrides = {**overrides, **camera_model, "gaussian": args.gaussian_scale}
    if args.kinds != "all":
        kinds = [kinds[int(k)] for k in args.kinds.split(",")]
    t0 = time.perf_counter()
    results = []
    # each kind keeps its own random stream, so that a subset reproduces the full run's rows
    for i, (label, w, h, thick, opts) in kinds:
        rng = np.random.default_rng([args.seed, i])
        if raycast:
            label = label.replace("thin", "thin (ray-traced)").replace(
                "thick", "thick (ray-traced)")
        results += run_kind(label if flange is None else f"{label} {flange.name}", w, h, thick,
                            opts, args.n, rng, args.methods.split(","), flange, distance_mm,
                            render=render)
    text = markdown(results, args.n, args.seed, time.perf_counter() - t0)
    if raycast:
        text = (f"`sim.raycast`, `RaycastOptions.randomized` per image (ring light with "
                f"probability {args.ring_light:.2g}"
                + "".join(f", {k} {v:g}" for k, v in gloss.items()) + "). " + text)
    print(text)
    # only the full default run goes into the docs
    default_raycast = not raycast or (args.n == 60 and abs(args.ring_light - 1 / 3) < 1e-12)
    if not (args.no_docs or overrides or gloss or args.kinds != "all" or flange is not None
            or args.distance != "280,520" or not default_raycast):
        if raycast:
            write_doc(text, RAY_START, RAY_END)
        else:
            write_doc(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
