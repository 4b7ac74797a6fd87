"""The paper's flange pose from one image (Wei, Zhang & Zhang 2011, §2.2.1–2.2.3).

Input: image conics of the flange's contours in normalised camera coordinates. Steps, as in
``NOTES.md`` "H1 from one image":

1. circle pose of the outer rim from its conic: two solutions (normal, centre);
2. image of each hole centre from three coplanar conics (:func:`image_of_center`);
3. image of the pin-hole centre by least squares over the lines pin → bolt_k (Fig. 6);
4. for each solution, back-project the pin centre onto that plane and compare ``|OO1|`` with the
   model's ``d``; the matching solution is the true one;
5. rotation about the normal from eqs. 11–18 with the pin at ``(+d, 0)`` (ISO 9787, this
   project's convention; the paper writes ``(−d, 0)``).

Convention
----------
The result ``flange2cam`` maps flange points into the camera (NOTES.md erratum: the paper's
``[R1 | t1]`` of §2.2.3 is this matrix, the inverse of its H1), lengths in mm; its z axis is the
face normal towards the camera and its x axis points to the pin hole.
"""

from __future__ import annotations

import functools
import itertools
import logging
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from ..errors import DegenerateError, DetectionError, InputError
from ..flange import FlangeModel
from ..geometry.circle_pose import (CirclePose, circle_poses_from_conic, image_of_center,
                                    intersect_lines, line_of_centers, lines_of_centers)
from ..geometry.conics import normalize_conic
from ..geometry.transforms import angle_between_deg, transform_from

logger = logging.getLogger(__name__)


#: Margin (mm) by which the |OO1| test (or the holes' RMS) must prefer one circle-pose
#: solution to decide.
DEFAULT_AMBIGUITY_MM = 0.05


@dataclass(frozen=True)
class PaperPose:
    """Result of :func:`paper_flange_pose`.

    Attributes
    ----------
    flange2cam : ndarray, shape (4, 4)
        Chosen solution, mm.
    alternative : ndarray, shape (4, 4)
        ``flange2cam`` of the rejected circle-pose solution, with its own spin.
    pin_distance_mm : ndarray, shape (2,)
        ``|OO1|`` of the back-projected pin centre for (chosen, alternative), mm.
    pin_image : ndarray, shape (2,)
        Image of the pin-hole centre, normalised coordinates.
    hole_images : dict of str to ndarray, shape (2,)
        Image of every available hole centre (the pin included), normalised coordinates.
    method : str
        ``"paper"``.
    ambiguous : bool
        True when neither test could tell the solutions apart and they were equivalent
        (near-frontal, normals within ``equivalent_deg``).
    selection : str
        What decided: ``"pin_distance"`` (the paper's |OO1| test), ``"all_holes"`` (secondary
        test, see :func:`paper_flange_pose`) or ``"equivalent"``.
    hole_rms_mm : ndarray, shape (2,)
        RMS in-plane error of all hole centres for (chosen, alternative), mm.
    """

    flange2cam: np.ndarray
    alternative: np.ndarray
    pin_distance_mm: np.ndarray
    pin_image: np.ndarray
    hole_images: dict = field(default_factory=dict)
    method: str = "paper"
    ambiguous: bool = False
    selection: str = "pin_distance"
    hole_rms_mm: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))


def _spin_rotation(normal: np.ndarray, center: np.ndarray, pin_image: np.ndarray,
                   d: float, spin: str = "paper") -> np.ndarray:
    """Paper eqs. 11–18 with the pin at (+d, 0): ``s [a b c]ᵀ = [r1 r2 t] [d 0 1]ᵀ``.

    ``r1 = (s x − t) / d`` with ``|r1| = 1`` (eq. 16) is a quadratic in ``s``. Of its two roots
    (the ray meets the sphere of radius d about the centre twice) the one with ``r1`` closest to
    the face plane is taken; if noise makes the ray miss the sphere, the closest approach is
    used. ``r1`` is then projected onto the face plane — the paper leaves ``r1 ⟂ r3`` implicit,
    and without it ``[r1 r2 r3]`` would not be a rotation — and ``r2 = r3 × r1`` (eq. 17).

    ``spin="plane"`` replaces eq. 16 by the plane constraint ``r1 · r3 = 0`` (``s`` from the
    ray–plane intersection, then ``r1`` normalised). The sphere root of eq. 16 slides along the
    ray with any error of the pin distance, worst when the ray is nearly tangent to the sphere
    (perpendicular to r1). In simulation (0.1 px edge noise, random views with tilts 0–60°) the
    paper's spin error was 0.10–0.17° RMS (up to 1.3°) against 0.03° (max 0.1°) for the plane
    variant.
    """
    x = np.array([pin_image[0], pin_image[1], 1.0])
    r3 = normal
    if spin == "plane":
        denom = r3 @ x
        if abs(denom) < 1e-12:
            raise DetectionError("paper flange pose: the pin hole's viewing ray is parallel to "
                                 "the flange face.")
        r1 = ((r3 @ center) / denom * x - center) / d
    else:
        qa = x @ x
        qb = -2.0 * (x @ center)
        qc = center @ center - d * d
        disc = max(qb * qb - 4.0 * qa * qc, 0.0)
        roots = [(-qb + sgn * np.sqrt(disc)) / (2.0 * qa) for sgn in (1.0, -1.0)]
        r1_candidates = [(s * x - center) / d for s in roots]
        r1 = min(r1_candidates, key=lambda r: abs(r @ r3) / max(np.linalg.norm(r), 1e-300))
    r1 = r1 - (r1 @ r3) * r3
    norm = np.linalg.norm(r1)
    if norm < 1e-12:
        raise DetectionError("paper flange pose: the pin-hole image coincides with the flange "
                             "centre, the rotation about the normal is undefined.")
    r1 = r1 / norm
    r2 = np.cross(r3, r1)
    return np.column_stack([r1, r2, r3])


def _pin_distance(pose: CirclePose, pin_image: np.ndarray) -> float:
    """|OO1|: back-project the pin image onto the solution's plane, distance to its centre."""
    x = np.array([pin_image[0], pin_image[1], 1.0])
    denom = pose.normal @ x
    if abs(denom) < 1e-12:
        return np.inf
    P = (pose.normal @ pose.center) / denom * x
    return float(np.linalg.norm(P - pose.center))


def _hole_rms(flange2cam: np.ndarray, hole_images: Mapping[str, np.ndarray],
              flange: FlangeModel) -> float:
    """RMS in-plane distance (mm) between back-projected hole-centre images and the model holes
    placed by ``flange2cam`` (secondary disambiguation criterion)."""
    R, t = flange2cam[:3, :3], flange2cam[:3, 3]
    normal = R[:, 2]
    sq = []
    for h in flange.holes:
        if h.name not in hole_images:
            continue
        x = np.array([hole_images[h.name][0], hole_images[h.name][1], 1.0])
        denom = normal @ x
        if abs(denom) < 1e-12:
            return np.inf
        P_cam = (normal @ t) / denom * x
        xy = (R.T @ (P_cam - t))[:2]
        sq.append(np.sum((xy - h.center) ** 2))
    return float(np.sqrt(np.mean(sq)))


def _best_partners(name: str, centers: Mapping[str, np.ndarray]) -> tuple[str, str]:
    """The two other contours whose lines from ``name`` cross at the largest angle (model)."""
    # a property of the model and of the contours present only: chosen once per combination
    key = tuple((k, float(c[0]), float(c[1])) for k, c in centers.items())
    return _best_partners_of(name, key)


@functools.lru_cache(maxsize=256)
def _best_partners_of(name: str, centers_key: tuple) -> tuple[str, str]:
    """:func:`_best_partners` of the centres given as ``((name, x, y), ...)``."""
    centers = {k: np.array([x, y]) for k, x, y in centers_key}
    here = centers[name]
    best, best_sin = None, 0.0
    others = [k for k in centers if k != name and np.linalg.norm(centers[k] - here) > 1e-9]
    for b, c in itertools.combinations(others, 2):
        u = centers[b] - here
        v = centers[c] - here
        sin = abs(u[0] * v[1] - u[1] * v[0]) / (np.linalg.norm(u) * np.linalg.norm(v))
        if sin > best_sin + 1e-12:
            best, best_sin = (b, c), sin
    if best is None or best_sin < 1e-3:
        raise DetectionError(f"paper flange pose: the centres of '{name}' and the other contours "
                             f"are collinear, its centre image cannot be intersected.")
    return best


def paper_flange_pose(conics: Mapping[str, np.ndarray], flange: FlangeModel,
                      pin_tol_mm: float | None = None, ambiguity_mm: float | None = None,
                      equivalent_deg: float = 1.0, rule: str = "paper",
                      spin: str = "paper") -> PaperPose:
    """Flange pose from the image conics of its contours, by the paper's method (§2.2.1–2.2.3).

    Parameters
    ----------
    conics : mapping of str to ndarray, shape (3, 3)
        Image conics in normalised camera coordinates, keyed by contour name: ``"outer"`` and
        hole names of ``flange`` (``FlangeModel.circles()``). Holes may be missing as long as the
        pin and at least two bolt holes are present.
    flange : FlangeModel
        Flange geometry (mm). The outer radius fixes the scale; the pin is at ``(+d, 0)``.
    pin_tol_mm : float, optional
        A solution matches if ``| |OO1| − d | <= pin_tol_mm``. Default ``0.15 d`` (3 mm for the
        paper's flange): generous, because only the comparison of the two solutions decides.
    ambiguity_mm : float, optional
        A test decides only if the two solutions' errors differ by more than this. Default
        0.05 mm, the paper's hole-centre uncertainty; pass 0 for exact (synthetic) conics.
    equivalent_deg : float
        If neither test decides but the two normals are within this angle (a view along the
        flange normal), the solutions are equivalent for the normal: the one with the smaller
        all-holes error is returned and ``ambiguous`` is set.
    rule : {"paper", "signature"}
        Eigenvector-pair rule of :func:`line_of_centers`.
    spin : {"paper", "plane"}
        Rotation about the normal: ``"paper"`` solves eqs. 13–16 (``|r1| = 1``); ``"plane"``
        intersects the pin's viewing ray with the face plane instead, about 3–5× less noisy
        (see :func:`_spin_rotation`).

    Returns
    -------
    PaperPose

    Notes
    -----
    Choosing between the two solutions. The paper's test compares ``| |OO1| − d |``. It is weak
    when the pin lies near the axis about which the two solutions are mirror images: then both
    back-projected pins are at almost exactly ``d`` (with exact conics, differences below 0.01 mm
    occur at every tilt). The pin-only test therefore decides only when its margin exceeds
    ``ambiguity_mm`` and a secondary test does not decisively contradict it. The secondary test
    uses every available hole: back-project each hole-centre image onto the solution's plane,
    express it in that solution's flange frame (with its own spin) and take the RMS distance to
    the model holes. When it decides and the pin test does not (or they contradict each other),
    it chooses. ``selection`` reports which test decided. Near a view along the normal both
    tests lose power, which is fundamental (the two solutions give nearly the same image); the
    refined estimate (``vision.refine``) uses all edges instead.

    Raises
    ------
    DetectionError
        The outer conic, the pin or two bolts are missing; no solution matches ``d``; or the two
        solutions are distinct but the ``|OO1|`` test cannot tell them apart.
    DegenerateError
        A conic is not an ellipse, or the hole centres are collinear.
    """
    if spin not in ("paper", "plane"):
        raise InputError(f"spin '{spin}' is unknown, expected 'paper' or 'plane'.")
    names = {name: (center, radius) for name, center, radius in flange.circles()}
    unknown = sorted(set(conics) - set(names))
    if unknown:
        expected = ", ".join(["outer"] + [h.name for h in flange.holes])
        raise InputError(f"paper flange pose: conic name(s) {', '.join(unknown)} are not contours "
                         f"of flange '{flange.name}' (expected {expected}).")
    if "outer" not in conics:
        raise DetectionError("paper flange pose: the outer contour's conic is missing.")
    pin_name = flange.pin.name
    if pin_name not in conics:
        raise DetectionError(f"paper flange pose: the pin hole '{pin_name}' conic is missing.")
    bolts = [h.name for h in flange.bolts if h.name in conics]
    if len(bolts) < 2:
        raise DetectionError(f"paper flange pose: {len(bolts)} bolt-hole conic(s) present, at "
                             f"least 2 are needed.")
    C = {}
    for name, conic in conics.items():
        try:
            C[name] = normalize_conic(conic)
        except InputError as exc:
            raise InputError(f"paper flange pose, conic '{name}': {exc}") from None
    d = flange.pin_distance
    pin_tol = 0.15 * d if pin_tol_mm is None else float(pin_tol_mm)
    ambiguity = DEFAULT_AMBIGUITY_MM if ambiguity_mm is None else float(ambiguity_mm)

    # (1) the two circle-pose solutions of the outer rim
    solutions = circle_poses_from_conic(C["outer"], flange.outer_radius)

    # (3) pin centre image: least squares over the lines pin → bolt_k (Fig. 6); (2) images of
    # the other hole centres from three coplanar conics each. All lines of centres in one
    # batched call (the same numbers as line by line).
    order = list(C)
    index = {name: k for k, name in enumerate(order)}
    centers = {k: names[k][0] for k in C}
    others = [h.name for h in flange.holes if h.name in C and h.name != pin_name]
    try:
        triples = [(name, *_best_partners(name, centers)) for name in others]
        pairs = [(pin_name, b) for b in bolts]
        pairs += [(name, partner) for name, b, c in triples for partner in (b, c)]
        lines = lines_of_centers([C[name] for name in order],
                                 [(index[a], index[b]) for a, b in pairs], rule)
        pin_image = intersect_lines(lines[:len(bolts)])
        hole_lines = lines[len(bolts):].reshape(-1, 2, 3)
        hole_images = {pin_name: pin_image}
        hole_images.update((name, intersect_lines(pair)) for name, pair in zip(others, hole_lines))
    except (DetectionError, DegenerateError):
        # the error that step by step (the pin's lines, then hole by hole: its partners, its
        # centre image) comes first
        intersect_lines(np.vstack([line_of_centers(C[pin_name], C[b], rule) for b in bolts]))
        for name in others:
            b, c = _best_partners(name, centers)
            image_of_center(C[name], C[b], C[c], rule)
        raise

    # (5, for both solutions) rotation about the normal, eqs. 11–18
    flange2cams = [transform_from(_spin_rotation(s.normal, s.center, pin_image, d, spin),
                                  s.center) for s in solutions]

    # (4) choose the solution whose back-projected pin lies at d from the centre
    pin_dist = np.array([_pin_distance(s, pin_image) for s in solutions])
    pin_err = np.abs(pin_dist - d)
    hole_rms = np.array([_hole_rms(T, hole_images, flange) for T in flange2cams])
    normal_gap = angle_between_deg(solutions[0].normal, solutions[1].normal)
    if not pin_err.min() <= pin_tol:
        raise DetectionError(f"paper flange pose: neither circle-pose solution puts the pin hole "
                             f"at d = {d:.3f} mm from the centre (|OO1| = {pin_dist[0]:.3f} and "
                             f"{pin_dist[1]:.3f} mm, tolerance {pin_tol:.3f} mm).")
    by_pin = int(np.argmin(pin_err))
    by_holes = int(np.argmin(hole_rms))
    pin_decides = abs(pin_err[0] - pin_err[1]) > ambiguity
    holes_decide = abs(hole_rms[0] - hole_rms[1]) > ambiguity
    ambiguous = False
    if pin_decides and (by_pin == by_holes or not holes_decide):
        chosen, selection = by_pin, "pin_distance"
    elif holes_decide:
        chosen, selection = by_holes, "all_holes"
    elif normal_gap <= equivalent_deg:
        chosen, selection, ambiguous = by_holes, "equivalent", True
    else:
        raise DetectionError(f"paper flange pose: the |OO1| test cannot tell the two solutions "
                             f"apart (|OO1| = {pin_dist[0]:.3f} and {pin_dist[1]:.3f} mm for "
                             f"d = {d:.3f} mm, hole RMS {hole_rms[0]:.3f} and {hole_rms[1]:.3f} "
                             f"mm) although their normals differ by {normal_gap:.2f}°.")
    other = 1 - chosen
    if not pin_err[chosen] <= pin_tol:
        raise DetectionError(f"paper flange pose: the solution that fits the holes puts the pin "
                             f"hole at {pin_dist[chosen]:.3f} mm from the centre, not within "
                             f"{pin_tol:.3f} mm of d = {d:.3f} mm.")
    logger.debug("paper pose: |OO1| %s (d = %.3f), hole RMS %s, normals %.3f° apart, by %s",
                 pin_dist, d, hole_rms, normal_gap, selection)
    return PaperPose(flange2cam=flange2cams[chosen], alternative=flange2cams[other],
                     pin_distance_mm=pin_dist[[chosen, other]], pin_image=pin_image,
                     hole_images=hole_images, method="paper", ambiguous=ambiguous,
                     selection=selection, hole_rms_mm=hole_rms[[chosen, other]])
