"""Last-resort detection from the rim: the face's ellipse first, then the hole pattern's spin.

The blob detector (:mod:`flangecal.vision.detect`) needs each hole to show as a blob darker (or
brighter) than the face.  A light at the lens can light a hole's inner wall and bottom to
within a few noise σ of the face, so that no blob family finds it, while the hole is still
plain to see as *structure*: its mouth is an edge (of either polarity, changing along it) and
its lit wall a crescent.  Here the evidence comes the other way round:

1. **Rim.** Every region outline of the coarse stage that an ellipse explains (≥
   ``RIM_OUTLINE_SHARE`` of its points within 1.5 px + 3 % of the semi-major axis, the
   detector's rim-support tolerance) is a rim candidate; its edge is
   searched sub-pixel, either polarity, and both circle poses of its undistorted conic are
   computed.
2. **Spin.** Each pose is then known up to the spin about the face normal.  For spins all
   round (steps of a quarter of the smallest hole's image radius, then ``SPIN_STEP_PX`` around
   the best) the hole mouths are projected through the camera model; a hole's *evidence* is
   the mean |∇I · n| across its projected mouth, in
   units of the same quantity's median over all spins and holes (the face's own texture and
   noise: most spins put the holes on plain face), and a spin's score is the geometric mean of
   its holes' evidence (every hole must agree; one strong feature cannot outvote the rest).
3. **Acceptance.** At the best spin every hole of the model must show evidence ≥
   ``HOLE_EVIDENCE_MIN``; every spin farther than ``RIVAL_APART_HOLES`` angular radii of the
   off-centre holes (at most 0.45 × the smallest angular gap between them; a hole around the
   centre says nothing about the spin) must have fewer such holes and a score lower by
   ``RIVAL_RATIO`` (the paper flange's bolts map onto each other under 90°, 180° and 270°,
   where the pin lands on plain face).  A hole painted over, a foreign hole layout or a
   mirrored one is refused (tests/test_detect.py).

The accepted spin's hole ellipses stand for the blobs of the ordinary detection, which then
finishes as usual (sub-pixel holes and rim, rim support, border).  The search does not decide
the circle-pose branch (near a frontal view both put the holes within a few px), so the
detection carries both branches' poses at their best spins (``Detection.rim_first_starts``)
and the pose stage fits both from there, with a stricter margin for a near tie, and checks
the spin (±10°) and each hole (a few px) as for any detection; the alias check over the whole
turn is this module's.  Images reach this stage when every blob family refused them, or, as the
pose stage's second opinion (:func:`flangecal.vision.detect.detect_rim_first`), when the holes'
edges refused every pose fitted from the blobs' detection; nothing changes on the others.

Convention: pixels as in :mod:`flangecal.vision.detect` (OpenCV, top-left pixel centre at 0, 0).
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import cv2
import numpy as np

from ..camera import CameraModel
from ..errors import DetectionError
from ..flange import FlangeModel
from ..geometry.circle_pose import circle_poses_from_conic
from ..geometry.conics import fit_conic
from ..geometry.transforms import transform_points
from .edges import EdgeField, directional_derivative

logger = logging.getLogger(__name__)

#: Least evidence (mean |∇I·n| across the projected mouth, in units of its median over all
#: spins and holes; plain face ≈ 1) of every hole at the accepted spin.  Measured on the 240
#: ray-cast views of seed 1 at the true branch's best spin: the weakest hole's evidence has a
#: median of 15–24 per scene kind; the two thin views no blob family found, 6.2 and 3.8.
HOLE_EVIDENCE_MIN = 3.0
#: Evidence below this counts as this in a spin's score (the log of a hole's evidence): a
#: contour on plain face has ≈ 1, so a missing hole costs its share of the score, no more.
EVIDENCE_FLOOR = 0.5
#: The best spin's geometric-mean evidence must exceed every distinct spin's by this factor:
#: on the paper flange the 90° alias matches four holes and puts the pin on plain face
#: (evidence ≈ 1 against ≥ 3), a factor ≥ 3^(1/5) ≈ 1.25.
RIVAL_RATIO = 1.2
#: Distinct spins: more than this many times a hole's angular radius seen from the centre
#: apart (at 2 a contour can still touch a strong hole edge tangentially).
RIVAL_APART_HOLES = 3.0
#: Least share of a region outline that its robust ellipse must explain to be a rim candidate.
RIM_OUTLINE_SHARE = 0.8
#: At most this many rim candidates (the largest) are searched: each costs tens of ms, and an
#: image of many plain bright discs would otherwise pay for every one before it is refused (40
#: at 1280×960: 0.5 s with this cap, 1.1 s without, 0.13 s before the rim-first search).
MAX_RIM_CANDIDATES = 8
#: Spin steps: all round, a quarter of the smallest hole's image radius (at least
#: SPIN_STEP_PX, at most MAX_SPINS spins); around the best of them, steps that move a hole
#: centre at most SPIN_STEP_PX.
COARSE_STEP_HOLE_RADII = 0.25
SPIN_STEP_PX = 0.5
MAX_SPINS = 4000
#: Samples along each projected hole mouth.
MOUTH_SAMPLES = 24
#: Smallest hole radius in the image (px) for which the hole evidence means anything.
MIN_HOLE_RADIUS_PX = 2.0


def hole_rims_px(camera: CameraModel, flange2cam, centres, radii, spins,
                 samples: int = MOUTH_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Image points and inward unit normals of hole rims spun about the face normal.

    ``centres`` (H, 2) and ``radii`` (H,) in the flange frame (mm), ``spins`` (S,) radians
    about the flange's z axis, applied before ``flange2cam``; returns ``uv, normal`` of shape
    (S, H, samples, 2): each rim sampled at ``samples`` angles, the normals from the projected
    tangent (neighbouring samples), pointing into the hole.
    """
    theta = np.linspace(0, 2 * np.pi, samples, endpoint=False)
    local = np.asarray(centres, dtype=np.float64)[:, None, :] + np.asarray(
        radii, dtype=np.float64)[:, None, None] * np.stack([np.cos(theta), np.sin(theta)],
                                                          axis=-1)[None, :, :]
    spins = np.asarray(spins, dtype=np.float64)
    cs, sn = np.cos(spins)[:, None, None], np.sin(spins)[:, None, None]
    P = np.zeros((len(spins),) + local.shape[:2] + (3,))
    P[..., 0] = cs * local[None, ..., 0] - sn * local[None, ..., 1]
    P[..., 1] = sn * local[None, ..., 0] + cs * local[None, ..., 1]
    uv = camera.project(transform_points(flange2cam, P.reshape(-1, 3))).reshape(
        P.shape[:3] + (2,))
    tangent = np.roll(uv, -1, axis=2) - np.roll(uv, 1, axis=2)
    normal = np.stack([tangent[..., 1], -tangent[..., 0]], axis=-1)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    inward = np.sum((uv.mean(axis=2, keepdims=True) - uv) * normal, axis=-1, keepdims=True)
    return uv, np.where(inward < 0, -normal, normal)


def _face_frame(normal: np.ndarray, center: np.ndarray) -> np.ndarray:
    """A flange2cam with z along ``normal`` and origin ``center`` (the spin arbitrary)."""
    z = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = a - z * (a @ z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, center
    return T


def _spun(T: np.ndarray, spin: float) -> np.ndarray:
    """``T`` turned by ``spin`` (rad) about its own z axis."""
    c, s = math.cos(spin), math.sin(spin)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ R
    return out


def _rim_candidates(outlines: list, flange: FlangeModel) -> list:
    """Distinct ellipses (px) that lie on ≥ ``RIM_OUTLINE_SHARE`` of a region outline (within
    the detector's rim-support tolerance, 1.5 px + 3 % of the semi-major axis) and are large
    enough for the holes to be judged (``MIN_HOLE_RADIUS_PX``), largest first."""
    from .detect import _ellipse_support, _from_cv_box, fit_ellipse_robust

    min_b = MIN_HOLE_RADIUS_PX * flange.outer_radius / min(hh.radius for hh in flange.holes)
    found: list = []
    for pts in outlines:
        if len(pts) < 40 or np.min(np.ptp(pts, axis=0)) < 2 * min_b:
            continue
        # a direct fit first (cheap): the robust one only for outlines near an ellipse
        rough = _from_cv_box(cv2.fitEllipseDirect(pts.astype(np.float32)))
        if _ellipse_support([pts], rough) < 0.6:
            continue
        ell, _ = fit_ellipse_robust(pts, min_sigma_px=0.7)
        if (not np.all(np.isfinite(ell)) or ell[3] < min_b
                or _ellipse_support([pts], ell) < RIM_OUTLINE_SHARE):
            continue
        if any(abs(ell[0] - e[0]) < 3 and abs(ell[1] - e[1]) < 3 and abs(ell[2] - e[2]) < 3
               for e in found):
            continue
        found.append(ell)
    return sorted(found, key=lambda e: -e[2] * e[3])


def _spin_score(evidence: np.ndarray) -> np.ndarray:
    """Per spin, the log of the geometric mean of its holes' evidence (S, H): every hole must
    agree, none can outvote the others, and a strong edge peaks where the contour lies on it
    (no plateau)."""
    return np.log(np.maximum(evidence, EVIDENCE_FLOOR)).mean(axis=1)


def spin_search(camera: CameraModel, flange: FlangeModel, rim_points: np.ndarray,
                edge_field: EdgeField) -> list:
    """Both circle-pose branches of the rim with sub-pixel points ``rim_points`` (px), each at
    the spin whose hole pattern the image's edges support best: a list of ``(flange2cam,
    evidence, score, accepted)``, best score first, with ``evidence`` (H,) the holes' evidence
    at that spin and ``accepted`` whether it passes the rules of the module docstring; empty
    when the rim gives no pose, the holes would be too small to judge on either branch, or no
    hole lies off the centre (then nothing fixes the spin)."""
    holes = flange.holes
    centres = np.array([[hh.x, hh.y] for hh in holes])
    radii = np.array([hh.radius for hh in holes])
    xn = camera.undistort(rim_points)
    xn = xn[np.all(np.isfinite(xn), axis=1)]
    if len(xn) < 20:
        return []
    try:
        poses = circle_poses_from_conic(fit_conic(xn), flange.outer_radius)
    except (ValueError, np.linalg.LinAlgError, ArithmeticError, DetectionError):
        return []
    dist = np.hypot(centres[:, 0], centres[:, 1])
    off_centre = dist > radii  # a hole around the centre tells nothing about the spin
    if not np.any(off_centre):
        return []
    pitch = float(np.max(dist))
    # spins closer than RIVAL_APART_HOLES holes' angular radii (seen from the centre) are the
    # same detection, but never closer than 0.45 × the smallest angular gap between holes (no
    # alias of one hole onto another may fall inside)
    window = RIVAL_APART_HOLES * float(np.max(np.arcsin(radii[off_centre] / dist[off_centre])))
    angles = np.sort(np.arctan2(centres[off_centre, 1], centres[off_centre, 0]))
    gaps = np.diff(np.append(angles, angles[0] + 2 * math.pi))
    gaps = gaps[gaps > 1e-6]
    if gaps.size:
        window = min(window, 0.45 * float(np.min(gaps)))
    out = []
    for cp in poses:
        T0 = _face_frame(cp.normal, cp.center)
        # px per mm on the face: the singular values of the projection's Jacobian at the centre
        origin = camera.project(transform_points(T0, np.zeros((1, 3))))
        ends = camera.project(transform_points(T0, np.array([[1.0, 0, 0], [0, 1.0, 0]])))
        jac = (ends - origin).T
        if not np.all(np.isfinite(jac)):
            return []
        s_max, s_min = np.linalg.svd(jac, compute_uv=False)
        if s_min * radii.min() < MIN_HOLE_RADIUS_PX:
            return []

        def evidence_at(spins):
            uv, nrm = hole_rims_px(camera, T0, centres, radii, spins)
            g = np.abs(directional_derivative(edge_field, uv.reshape(-1, 2),
                                              nrm.reshape(-1, 2), edge_field.sigma))
            return g.reshape(uv.shape[:3]).mean(axis=2)  # (S, H)

        # all round on a coarse grid (a quarter of the smallest hole's radius), then the best
        # spin on the fine one
        circumference = 2 * math.pi * pitch * s_max
        coarse = max(SPIN_STEP_PX, COARSE_STEP_HOLE_RADII * s_min * radii.min())
        spins = np.linspace(0.0, 2 * math.pi, int(min(MAX_SPINS, math.ceil(
            circumference / coarse))), endpoint=False)
        evidence = evidence_at(spins)
        base = float(np.median(evidence))
        if not base > 0:
            return []
        evidence = evidence / base

        score = _spin_score(evidence)
        k = int(np.argmax(score))
        step = spins[1] - spins[0]
        fine = spins[k] + np.linspace(-step, step, 2 * int(math.ceil(
            step * pitch * s_max / SPIN_STEP_PX)) + 1)
        fine_evidence = evidence_at(fine) / base
        fine_score = _spin_score(fine_evidence)
        j = int(np.argmax(fine_score))
        best_spin, best_evidence, best_score = float(fine[j]), fine_evidence[j], fine_score[j]
        n_ok = np.sum(evidence >= HOLE_EVIDENCE_MIN, axis=1)
        apart = np.abs((spins - best_spin + math.pi) % (2 * math.pi) - math.pi)
        far = apart > window
        rival = float(score[far].max()) if np.any(far) else -np.inf
        rival_n = int(n_ok[far].max()) if np.any(far) else 0
        accepted = bool(np.all(best_evidence >= HOLE_EVIDENCE_MIN) and rival_n < len(holes)
                        and best_score - rival >= math.log(RIVAL_RATIO))
        logger.debug("rim-first spin search: evidence %s (geometric mean %.2f), best rival "
                     "%.2f with %d holes: %s", np.round(best_evidence, 2).tolist(),
                     math.exp(best_score), math.exp(rival), rival_n,
                     "accepted" if accepted else "refused")
        out.append((_spun(T0, best_spin), best_evidence, float(best_score), accepted))
    return sorted(out, key=lambda r: -r[2])


def detect_by_rim(gray: np.ndarray, flange: FlangeModel, camera: CameraModel, regions: list,
                  border_margin_px: float, spacing: float):
    """A :class:`~flangecal.vision.detect.Detection` found rim first (module docstring) among
    the coarse stage's ``regions``; raises DetectionError when no rim candidate's hole pattern
    is accepted."""
    from . import detect as _d

    holes = flange.holes
    model_xy = np.array([[hh.x, hh.y] for hh in holes])
    outlines = [c.contour for c in regions]
    last_error = DetectionError("no rim candidate's hole pattern is supported by the image's "
                                "edges.")
    for ell in _rim_candidates(outlines, flange)[:MAX_RIM_CANDIDATES]:
        grow = 0.12 * ell[2] + 16.0
        field = EdgeField(gray, roi=(int(ell[0] - ell[2] - grow), int(ell[1] - ell[2] - grow),
                                     int(ell[0] + ell[2] + grow) + 1,
                                     int(ell[1] + ell[2] + grow) + 1))
        try:
            outer, rim_points, _ = _d._refine_outer(field, ell, 3.0, passes=3)
        except DetectionError:
            continue
        branches = spin_search(camera, flange, rim_points, field)
        # both branches are needed: the pose stage chooses between them
        if len(branches) < 2 or not any(b[3] for b in branches):
            continue
        flange2cam, evidence = next((b[0], b[1]) for b in branches if b[3])
        blobs = []
        t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        for hh in holes:
            ring = np.column_stack([hh.x + hh.radius * np.cos(t), hh.y + hh.radius * np.sin(t),
                                    np.zeros_like(t)])
            pts = camera.project(transform_points(flange2cam, ring))
            if not np.all(np.isfinite(pts)):
                break
            hole_ell, _ = _d.fit_ellipse_robust(pts, min_sigma_px=0.05)
            blobs.append(_d._Blob(np.array(hole_ell[:2]), hole_ell, pts,
                                  math.pi * hole_ell[2] * hole_ell[3]))
        if len(blobs) != len(holes):
            continue
        img_xy = np.array([b.center for b in blobs])
        affine = _d._fit_affine(model_xy, img_xy)
        match = _d._Match(tuple(range(len(holes))), len(holes),
                          _d._affine_error_mm(affine, model_xy, img_xy), affine)
        logger.debug("flange found rim first: hole evidence %s",
                     np.round(evidence, 2).tolist())
        try:
            det = _d._finish(gray, flange, camera, border_margin_px, spacing,
                             ((len(holes), -match.error_mm), None, [match], blobs), regions,
                             False, min_support=_d.FALLBACK_MIN_RIM_SUPPORT)
        except DetectionError as exc:  # e.g. the rim too near the border: the next candidate
            last_error = exc
            continue
        # the accepted branch first, then the other: the pose stage starts its fits there
        starts = (flange2cam,) + tuple(b[0] for b in branches if b[0] is not flange2cam)
        return replace(det, rim_first_starts=starts)
    raise last_error
