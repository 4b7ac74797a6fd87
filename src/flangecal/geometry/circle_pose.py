"""3-D pose of a circle from its image conic, and images of the centres of coplanar circles.

Implements the paper's §2.2.1 (eqs. 3–8, after Safaee-Rad et al., IEEE T-RA 8(5), 1992) and
§2.2.2 (eqs. 9–10), plus a projective cross-check (vanishing line and pole).

Convention
----------
Conics are in **normalised camera coordinates** (undistorted, ``K⁻¹`` applied: the plane z = 1 of
the OpenCV camera frame), in the sign/scale convention of :mod:`flangecal.geometry.conics`.
Centres are in the camera frame in the unit of the radius (mm). Normals are unit vectors pointing
out of the visible face, towards the camera (``normal · center < 0``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import DegenerateError, InputError
from .conics import normalize_conic

logger = logging.getLogger(__name__)

#: relative size of an imaginary part of a pencil eigenvalue accepted as rounding
_IMAG_TOL = 1e-6


@dataclass(frozen=True)
class CirclePose:
    """One solution of the circle-pose problem.

    Attributes
    ----------
    normal : ndarray, shape (3,)
        Unit normal of the circle's plane in the camera frame, towards the camera
        (``normal · center < 0``).
    center : ndarray, shape (3,)
        Circle centre in the camera frame, in the unit of the radius (mm).
    """

    normal: np.ndarray
    center: np.ndarray


def _check_conic(C, what: str) -> np.ndarray:
    try:
        return normalize_conic(C)
    except InputError as exc:
        raise InputError(f"{what}: {exc}") from None


def circle_poses_from_conic(C, radius: float) -> list[CirclePose]:
    """Both 3-D poses of a circle of known radius whose image is the conic ``C``.

    Method (paper eqs. 3–8): the cone through the optical centre and the image ellipse is
    ``Pᵀ C P = 0`` (P in the camera frame). Its eigen-decomposition ``C = V diag(λ) Vᵀ`` with
    ``λ1 >= λ2 > 0 > λ3`` (the roots of the paper's cubic (6), here from a symmetric
    eigen-solver) gives the canonical cone ``λ1 X² + λ2 Y² + λ3 Z² = 0`` (eq. 5). Subtract
    ``λ2 (X² + Y² + Z²)`` and the cone becomes ``(λ1 − λ2) X² − (λ2 − λ3) Z² = −λ2 |P|²``, a
    product of two planes through the origin plus a sphere: the planes ``l X + n Z = h`` with
    ``l = ±sqrt((λ1−λ2)/(λ1−λ3))``, ``m = 0``, ``n = sqrt((λ2−λ3)/(λ1−λ3))`` (eq. 7) cut the cone
    in circles — this confirms the paper's index convention (the middle eigenvalue is the one
    with ``m = 0``). On the plane ``l X + n Z = h`` the cone coincides with the sphere
    ``|P|² + k (l X − n Z) = 0``, ``k = h (λ1−λ3)/λ2``; the circle is the plane section of that
    sphere, which gives the centre in closed form and ``h`` from the radius.

    Parameters
    ----------
    C : array_like, shape (3, 3)
        Image conic of the circle, normalised coordinates (any scale and sign).
    radius : float
        Circle radius (mm); the centres scale with it.

    Returns
    -------
    poses : list of CirclePose, length 2
        The two solutions (the sign of ``l``), in no particular order. When the normal points
        along the line of sight to the centre (``λ1 = λ2``; not the same as facing the optical
        axis) they coincide; near it the normal is known to about ``sqrt(eps)`` ≈ 1e-8.

    Raises
    ------
    DegenerateError
        If ``C`` is not the image of a circle in front of the camera (signature not (+, +, −)).
    """
    if not (np.isfinite(radius) and radius > 0):
        raise InputError(f"circle radius is {radius}, expected a positive number (mm).")
    C = _check_conic(C, "circle pose")
    evals, evecs = np.linalg.eigh(C)  # ascending: λ3, λ2, λ1
    lam3, lam2, lam1 = evals
    if not (lam3 < 0 < lam2):
        raise DegenerateError(f"the conic is not the image of a circle in front of the camera "
                              f"(eigenvalues {lam1:.3g}, {lam2:.3g}, {lam3:.3g}, expected two "
                              f"positive and one negative).")
    V = evecs[:, ::-1]  # columns for λ1, λ2, λ3
    span = lam1 - lam3
    # rounding can make λ1 − λ2 slightly negative in the frontal case
    l_abs = np.sqrt(max(lam1 - lam2, 0.0) / span)
    n = np.sqrt(max(lam2 - lam3, 0.0) / span)
    alpha = span / lam2
    poses = []
    for l in (l_abs, -l_abs):
        normal_c = np.array([l, 0.0, n])  # canonical frame, away from the camera
        # sphere |P|² + k (lX − nZ) = 0 with k = alpha h: centre S = (k/2)(−l, 0, n)
        S_unit = 0.5 * alpha * np.array([-l, 0.0, n])  # S for h = 1
        offset_unit = 1.0 - normal_c @ S_unit  # signed distance from S to the plane, h = 1
        rho2_unit = S_unit @ S_unit - offset_unit ** 2
        if not rho2_unit > 0:
            raise DegenerateError("the conic is not the image of a circle (empty section).")
        h = radius / np.sqrt(rho2_unit)
        center_c = h * (S_unit + offset_unit * normal_c)
        center = V @ center_c
        normal = V @ normal_c
        # V's column signs are arbitrary: orient the plane so that the centre is in front
        # (z > 0), then the normal towards the camera.
        if center[2] < 0:
            center = -center
        if normal @ center > 0:
            normal = -normal
        poses.append(CirclePose(normal=normal / np.linalg.norm(normal), center=center))
    return poses


# --------------------------------------------------------------------------------------------
# images of centres of coplanar circles
def _pencil_eigen(C_a: np.ndarray, C_b: np.ndarray):
    """Real eigenvalues and eigenvectors (points) of ``C_a⁻¹ C_b``: the vertices of the
    degenerate members ``C_b − μ C_a`` of the pencil."""
    M = np.linalg.solve(C_a, C_b)
    evals, evecs = np.linalg.eig(M)
    scale = np.max(np.abs(evals))
    if np.max(np.abs(evals.imag)) > _IMAG_TOL * scale:
        raise DegenerateError("the two circles' images intersect or touch (complex pencil "
                              "eigenvalues): the line of centres is not defined by them.")
    return evals.real, evecs.real


def line_of_centers(C_a, C_b, rule: str = "paper") -> np.ndarray:
    """Image of the line through the centres of two coplanar circles (paper §2.2.2, eqs. 9–10).

    The eigenvectors of ``q_ab = C_a⁻¹ C_b`` are the vertices of the three degenerate conics of
    the pencil ``C_b − μ C_a``: the two *limiting points* of the circle pair (real for disjoint or
    nested circles), which lie on the line of centres, and the vanishing point of the radical
    axis direction (vertex of the line pair {radical axis, vanishing line}).

    Parameters
    ----------
    C_a, C_b : array_like, shape (3, 3)
        Image conics of two coplanar, non-intersecting, non-concentric circles.
    rule : {"paper", "signature"}
        How the two limiting points are told from the vanishing point. ``"paper"``: the pair of
        eigenvectors closest to each other after normalising to the image plane (paper step b).
        ``"signature"``: drop the vertex of the member with signature (+, −, 0), the real line
        pair; this holds even when the vanishing point is close to the ellipses (strong
        perspective), and agrees with the paper's rule otherwise.

    Returns
    -------
    line : ndarray, shape (3,)
        Homogeneous line ``(a, b, c)``, ``a x + b y + c = 0``, scaled to ``a² + b² = 1``.

    Raises
    ------
    DegenerateError
        Intersecting circles (complex limiting points), concentric or tangent circles (a double
        eigenvalue: the limiting points coincide, so any line through them fits).
    """
    return lines_of_centers([C_a, C_b], [(0, 1)], rule)[0]


def lines_of_centers(conics, pairs, rule: str = "paper") -> np.ndarray:
    """:func:`line_of_centers` of several pairs of conics at once.

    The pencil eigen-problems of all pairs are solved in one batched call each (the same
    LAPACK routine per matrix, so the same numbers as one call per pair), and every conic is
    normalised once however many pairs it is in.

    Parameters
    ----------
    conics : sequence of array_like, shape (3, 3)
        Image conics of coplanar circles.
    pairs : sequence of (int, int)
        Index pairs ``(a, b)`` into ``conics``: the line of centres of circle ``a`` and ``b``
        for each.
    rule : {"paper", "signature"}
        As in :func:`line_of_centers`.

    Returns
    -------
    lines : ndarray, shape (K, 3)
        One line per pair, as :func:`line_of_centers` returns it.

    Raises
    ------
    DegenerateError
        The error :func:`line_of_centers` raises for the first pair (in the order given) that
        has one.
    """
    if rule not in ("paper", "signature"):
        raise InputError(f"rule '{rule}' is unknown, expected 'paper' or 'signature'.")
    pairs = np.asarray(pairs, dtype=np.intp).reshape(-1, 2)
    # each conic checked and normalised once, in the order the pairs first use them (the order
    # of line_of_centers' checks pair by pair)
    normalised = {}
    for a, b in pairs:
        for k, what in ((a, "line of centres, first conic"), (b, "line of centres, second conic")):
            if k not in normalised:
                normalised[k] = _check_conic(conics[k], what)
    C_a = np.array([normalised[a] for a in pairs[:, 0]]).reshape(-1, 3, 3)
    C_b = np.array([normalised[b] for b in pairs[:, 1]]).reshape(-1, 3, 3)
    try:
        M = np.linalg.solve(C_a, C_b)
    except np.linalg.LinAlgError:
        # a singular first conic: the pair-by-pair order decides which error is raised
        return np.array([lines_of_centers(conics, [pair], rule)[0] for pair in pairs])
    evals_c, evecs_c = np.linalg.eig(M)
    K = len(pairs)
    # per pair, the message of its first failing test (None: no failure)
    failure = [None] * K
    scale = np.max(np.abs(evals_c), axis=1)
    complex_pencil = np.max(np.abs(evals_c.imag), axis=1) > _IMAG_TOL * scale
    evals, evecs = evals_c.real, evecs_c.real
    # A double eigenvalue: concentric circles (the pencil contains the doubled vanishing line
    # and the limiting points merge at the centre) or tangent circles (they merge at the
    # point of contact); either way the two circles give no line.
    spread = np.max(np.abs(evals), axis=1)
    combos = ((0, 1), (0, 2), (1, 2))
    double = np.zeros(K, dtype=bool)
    for i, j in combos:
        double |= np.abs(evals[:, i] - evals[:, j]) < 1e-9 * spread
    for k in range(K):
        if complex_pencil[k]:
            failure[k] = ("the two circles' images intersect or touch (complex pencil "
                          "eigenvalues): the line of centres is not defined by them.")
        elif double[k]:
            failure[k] = ("line of centres: the two circles are concentric (or tangent), "
                          "their centres do not define a line.")
    if rule == "paper":
        with np.errstate(divide="ignore", invalid="ignore"):
            pts = evecs[:, :2] / evecs[:, 2:3]  # (K, 2, 3)
            dist = np.stack([np.hypot(*(pts[:, :, i] - pts[:, :, j]).T) for i, j in combos],
                            axis=1)
        dist = np.where(np.isfinite(dist), dist, np.inf)
        # the first of equally close pairs, as a strict comparison in order would keep
        best = np.argmin(dist, axis=1)
        for k in range(K):
            if failure[k] is None and not np.isfinite(dist[k, best[k]]):
                failure[k] = ("line of centres: no two pencil eigenvectors are finite image "
                              "points.")
        chosen = [combos[b] for b in best]
    else:  # "signature"
        D = C_b[:, None] - evals[:, :, None, None] * C_a[:, None]  # (K, 3, 3, 3)
        ev = np.linalg.eigvalsh(0.5 * (D + np.swapaxes(D, -1, -2)))  # (K, 3, 3)
        big = np.max(np.abs(ev), axis=2)
        indefinite = (ev[:, :, 0] < -1e-9 * big) & (ev[:, :, -1] > 1e-9 * big)
        chosen = []
        for k in range(K):
            if failure[k] is None and indefinite[k].sum() != 1:
                failure[k] = ("line of centres: the pencil has no unique real line pair "
                              "(are the circles coplanar and disjoint?).")
            rest = [m for m in range(3) if not indefinite[k, m]]
            chosen.append(tuple(rest) if len(rest) == 2 else (0, 1))
    lines = np.empty((K, 3))
    for k, (i, j) in enumerate(chosen):
        if failure[k] is not None:
            raise DegenerateError(failure[k])
        v_i = evecs[k, :, i] / np.linalg.norm(evecs[k, :, i])
        v_j = evecs[k, :, j] / np.linalg.norm(evecs[k, :, j])
        # the cross product written out (np.cross's arithmetic, without its overhead)
        line = np.array([v_i[1] * v_j[2] - v_i[2] * v_j[1], v_i[2] * v_j[0] - v_i[0] * v_j[2],
                         v_i[0] * v_j[1] - v_i[1] * v_j[0]])
        if np.linalg.norm(line) < 1e-12:
            raise DegenerateError("line of centres: the two limiting points coincide "
                                  "(concentric circles), their centres do not define a line.")
        lines[k] = line / np.hypot(line[0], line[1])
    return lines


def _intersect_lines(lines: np.ndarray, what: str, min_sin: float = 1e-6) -> np.ndarray:
    """Least-squares intersection of homogeneous lines (rows scaled to a² + b² = 1)."""
    L = np.asarray(lines, dtype=np.float64)
    L = L / np.hypot(L[:, 0], L[:, 1])[:, None]
    normals = L[:, :2]
    # conditioning: the smallest singular value of the normals measures the crossing angle
    sv = np.linalg.svd(normals, compute_uv=False)
    if len(L) < 2 or sv[-1] < min_sin * sv[0]:
        raise DegenerateError(f"{what}: the lines are (nearly) parallel — the circle centres are "
                              f"collinear, so their intersection is not defined.")
    xy, *_ = np.linalg.lstsq(normals, -L[:, 2], rcond=None)
    return xy


def _real_line_pair(C_a: np.ndarray, C_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two lines of the real line-pair member of the pencil ``C_b − μ C_a``: the image of
    the line at infinity of the circles' plane and the image of their radical axis."""
    evals, _ = _pencil_eigen(C_a, C_b)
    best = None
    for mu in evals:
        D = C_b - mu * C_a
        D = 0.5 * (D + D.T)
        ev, vec = np.linalg.eigh(D)
        # the member with one clearly positive and one clearly negative eigenvalue; its third
        # eigenvalue is zero up to noise
        order = np.argsort(np.abs(ev))
        small, e1, e2 = ev[order]
        if e1 * e2 < 0:
            score = abs(small) / min(abs(e1), abs(e2))
            if best is None or score < best[0]:
                best = (score, ev, vec)
    if best is None:
        raise DegenerateError("the two conics' pencil has no real line pair (are the circles "
                              "coplanar and disjoint?).")
    _, ev, vec = best
    pos, neg = int(np.argmax(ev)), int(np.argmin(ev))
    u = np.sqrt(ev[pos]) * vec[:, pos]
    v = np.sqrt(-ev[neg]) * vec[:, neg]
    # D ≈ u uᵀ − v vᵀ = ½ [(u + v)(u − v)ᵀ + (u − v)(u + v)ᵀ]
    return u + v, u - v


def vanishing_line_from_conics(C_a, C_b, C_c) -> np.ndarray:
    """Image of the line at infinity of the plane of three coplanar circles, from their conics.

    Each pair's pencil contains a real line pair, {vanishing line, radical axis}; the two
    pairs (a, b) and (a, c) share the vanishing line. Its pole with respect to a circle's conic
    is the image of that circle's centre (:func:`image_of_center_from_normal`), and in
    normalised coordinates it *is* the plane normal (``n · (x, y, 1) = 0``), which tells the two
    solutions of :func:`circle_poses_from_conic` apart without any model dimension — exactly,
    but with noisy conics of small holes it is a weak test (simulated 0.1 px edge noise, views
    8–15° off the normal: 6 % wrong, against none for the pin/all-holes tests of the paper
    method), so it is provided as a cross-check, not used for the decision.

    Parameters
    ----------
    C_a, C_b, C_c : array_like, shape (3, 3)
        Image conics (normalised coordinates) of three coplanar, pairwise disjoint circles.
        Collinear centres are fine here (unlike :func:`image_of_center`): the radical axes
        are then parallel but distinct.

    Returns
    -------
    line : ndarray, shape (3,)
        Homogeneous line, unit norm (as a 3-vector), sign with positive third component.
    """
    C_a = _check_conic(C_a, "vanishing line, first conic")
    C_b = _check_conic(C_b, "vanishing line, second conic")
    C_c = _check_conic(C_c, "vanishing line, third conic")
    pair_ab = [l / np.linalg.norm(l) for l in _real_line_pair(C_a, C_b)]
    pair_ac = [l / np.linalg.norm(l) for l in _real_line_pair(C_a, C_c)]
    # the common line: the two lines closest to parallel as 3-vectors (sign-free)
    candidates = sorted(((np.linalg.norm(np.cross(p, q)), i, j)
                         for i, p in enumerate(pair_ab) for j, q in enumerate(pair_ac)))
    if candidates[1][0] < 1e-9:
        raise DegenerateError("vanishing line: the two circle pairs have the same radical axis, "
                              "so the common line of their pencils is not unique.")
    _, i, j = candidates[0]
    p, q = pair_ab[i], pair_ac[j]
    line = p + np.sign(p @ q) * q
    line /= np.linalg.norm(line)
    return line if line[2] >= 0 else -line


def image_of_center(C_a, C_b, C_c, rule: str = "paper") -> np.ndarray:
    """Image of the centre of circle ``a`` from the image conics of three coplanar circles.

    The paper's §2.2.2: the image of the line of centres a–b (:func:`line_of_centers`) and of
    a–c meet at the image of the centre of ``a``. (Not the centre of ellipse ``a``: under
    perspective these differ.)

    Parameters
    ----------
    C_a, C_b, C_c : array_like, shape (3, 3)
        Image conics (normalised coordinates) of three coplanar, pairwise disjoint circles.
    rule : {"paper", "signature"}
        Passed to :func:`line_of_centers`.

    Returns
    -------
    center : ndarray, shape (2,)
        Normalised image coordinates of the centre of circle ``a``.

    Raises
    ------
    DegenerateError
        If the three centres are collinear (the two lines coincide; this includes three equal
        circles in a row), or if a pair is concentric or intersecting. Use
        :func:`image_of_center_from_normal` when the plane normal is known.
    """
    lines = np.vstack([line_of_centers(C_a, C_b, rule), line_of_centers(C_a, C_c, rule)])
    # 1e-3 rad: below that the intersection of the two lines is ill-conditioned by > 1000x.
    return _intersect_lines(lines, "image of a circle centre", min_sin=1e-3)


def images_of_centers(conics, triples, rule: str = "paper") -> np.ndarray:
    """:func:`image_of_center` of several circles at once (their lines of centres in one
    :func:`lines_of_centers` call).

    Parameters
    ----------
    conics : sequence of array_like, shape (3, 3)
        Image conics (normalised coordinates) of coplanar, pairwise disjoint circles.
    triples : sequence of (int, int, int)
        Index triples ``(a, b, c)`` into ``conics``: the image of the centre of circle ``a``
        from the lines a–b and a–c, for each.
    rule : {"paper", "signature"}
        Passed to :func:`lines_of_centers`.

    Returns
    -------
    centers : ndarray, shape (K, 2)
        Normalised image coordinates, the same numbers as :func:`image_of_center`.

    Raises
    ------
    DegenerateError
        As :func:`image_of_center` for the first triple that has an error (the lines of all
        triples are computed first).
    """
    triples = np.asarray(triples, dtype=np.intp).reshape(-1, 3)
    pairs = np.stack([triples[:, [0, 1]], triples[:, [0, 2]]], axis=1).reshape(-1, 2)
    try:
        lines = lines_of_centers(conics, pairs, rule).reshape(-1, 2, 3)
        # 1e-3 rad: below that the intersection of the two lines is ill-conditioned by > 1000x
        return np.array([_intersect_lines(pair, "image of a circle centre", min_sin=1e-3)
                         for pair in lines]).reshape(-1, 2)
    except DegenerateError:
        # the error that circle by circle (lines, then their intersection) comes first
        for a, b, c in triples:
            image_of_center(conics[a], conics[b], conics[c], rule)
        raise


def intersect_lines(lines) -> np.ndarray:
    """Least-squares intersection point (2,) of >= 2 homogeneous image lines (K, 3).

    Minimises the sum of squared point-to-line distances.
    """
    return _intersect_lines(np.atleast_2d(lines), "line intersection", min_sin=1e-3)


def vanishing_line(normal) -> np.ndarray:
    """Image (normalised coordinates) of the line at infinity of the plane with this normal.

    The plane's directions ``D`` satisfy ``normal · D = 0``; their images ``D/D_z`` form the line
    ``normal · (x, y, 1) = 0``. Returned scaled to ``a² + b² = 1``.
    """
    n = np.asarray(normal, dtype=np.float64).reshape(3)
    s = np.hypot(n[0], n[1])
    if s < 1e-15:
        raise DegenerateError("the plane is parallel to the image plane: its vanishing line is at "
                              "infinity.")
    return n / s


def image_of_center_from_normal(C, normal) -> np.ndarray:
    """Image of a circle's centre as the pole of its plane's vanishing line: ``C⁻¹ normal``.

    Projective cross-check of :func:`image_of_center`: the centre of a circle is the pole of the
    line at infinity with respect to the circle, and poles and polars are preserved by the
    projection. Stable also for frontal views and collinear centres.

    Parameters
    ----------
    C : array_like, shape (3, 3)
        Image conic (normalised coordinates).
    normal : array_like, shape (3,)
        Plane normal in the camera frame (either sign).

    Returns
    -------
    center : ndarray, shape (2,)
    """
    C = _check_conic(C, "image of a circle centre")
    p = np.linalg.solve(C, np.asarray(normal, dtype=np.float64).reshape(3))
    if abs(p[2]) < 1e-12 * np.linalg.norm(p):
        raise DegenerateError("the circle centre is imaged at infinity.")
    return p[:2] / p[2]
