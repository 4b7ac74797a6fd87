"""Coarse detection of the flange face and its holes, with hole names from the flange geometry.

Pipeline (OpenCV for the coarse stage)
--------------------------------------
1. **Candidate regions.** At half resolution the image is binarised several ways (global Otsu,
   two local mean thresholds, a few grey-level quantiles) and every bright connected component
   of plausible size is a candidate: a region that may be the face (possibly joined with a
   bright side wall, the wrist or a touching object).
2. **Hole blobs.** At full resolution inside each candidate, a morphological black-hat (closing
   minus image, square kernel larger than the biggest expected hole) turns the holes into
   bright blobs whatever the illumination ramp; Otsu inside the region separates them, with a
   floor of 8 noise σ. Only pixels ≥ 2 px inside the region count and thin bridges are opened,
   so a hole close to the rim does not merge with a dark wall; blobs that are not filled
   ellipses of plausible size are dropped.
3. **Pattern assignment.** For every triple of blobs and every ordered triple of model holes an
   affinity model→image is computed; it must keep the face towards the camera (an image of the
   face is never mirrored: with OpenCV's y-down pixels the affinity's determinant is negative)
   and predict hole ellipses that match the blobs in size, elongation and orientation. Each
   hypothesis predicts all model holes; blobs within tolerance are matched, the affinity is
   refitted to all matches and its residual (mm in the flange plane) scores it. Among the
   assignments with the most holes, those with nearly the smallest residual compete on *rim
   support*: the fraction of the region outlines (from every binarisation) lying on the rim
   the assignment predicts. If a *different* assignment fits about as well the image is
   ambiguous and a :class:`DetectionError` is raised rather than guessing; with only three
   holes (where an affinity fits exactly) the rim must support at least half the outline and
   no other hole-like blob may lie on the face. An affinity ignores perspective: a large face
   seen close up and steeply (a Ø160 face at 350 mm, 50° tilt: ±15 % scale across it) can
   leave the right assignment no better than a wrong one, or its rim off the outline. Before
   such an image is refused, the candidates with ≥ 4 holes are scored again by the face
   plane's pose through the camera model (IPPE + LM on the undistorted blob centres; a
   missing hole is added when an unused blob of its size lies within 0.05 × the hole spacing of
   where that pose puts it), and one that this fits clearly best
   (same margins as above, on the residual in the flange plane) and whose predicted rim the
   outline supports is kept. Nothing here is specific to the 5-hole paper
   flange: any :class:`FlangeModel` works, and a layout whose pin cannot be told from the bolts
   by geometry is reported as such.
   **Fallback blob families.** When this first pass gives no flange (any refusal but an
   ambiguous pattern, which is final), the regions are searched again with hole blobs of other
   kinds, one family at a time: a hole whose inner wall is lit (a lamp beside the camera
   lights part of its far wall, a light at the lens all of it) can be only partly darker than
   the face, split into its two ends, or brighter than the face. The families are "dark"
   (black-hat over a ladder of levels, the largest hole-like blob of each nested branch, on the
   region's own unclipped stretch; a blob may be smaller than the hole's image, never larger),
   "pairs" (two small dark blobs, the ends of one hole, joined) and "bright" (excess over the
   local median, over a ladder of levels likewise). Their evidence is weaker, so an assignment must match ≥ 4
   holes and the region outlines must support its rim ≥ 0.4. Only the innermost regions are
   searched. On images the first pass detects nothing changes.
   **Rim first.** When every family fails too and the camera model is given, the face's
   ellipse is taken from the region outlines and the hole pattern's spin from the image's
   edges around the projected holes (:mod:`flangecal.vision.rim_first`): holes lit to within a
   few noise σ of the face show no blob but still show edges. Every hole must show, at one spin
   only; such a detection carries both circle-pose branches' poses (``rim_first_starts``).
4. **Sub-pixel holes and rim.** Each hole's edge is located with :func:`subpixel_edges` around
   its blob (≈ 0.25 px, vs ≈ 0.65 px for the threshold contour). The homography of the hole
   centres (an affinity for three holes) predicts the rim to ≈ 0.5 px; the rim edge is searched
   ±1.5 px around that prediction, either polarity (a side wall may be brighter or darker than
   the face), and fitted robustly, with the prediction standing in where no edge is found, so
   neither a side wall's silhouette nor a neighbouring object can pull it; where no rim is
   found there (hole centres biased by lit inner walls, all the same way), the predicted rim
   is first translated onto the edges that agree with it all round. One gradient of the
   flange's neighbourhood (:class:`~flangecal.vision.edges.EdgeField`, kept as
   ``Detection.edge_field`` for the pose stages) serves all these searches.

Measured on sim.render images (1280×960, f = 1600 px): 400/400 random cluttered scenes
(thin, thick + wrist, bright wall, 2-px clutter gaps) detected with the right pin; rim within
0.75 px and holes within ≈ 0.3 px of the truth (the rest is the gamma edge shift a pose fit
estimates); with random holes painted over, never a wrong assignment. On sim.raycast images
(``RaycastOptions.randomized``: a random lamp or a light at the lens, lit inner walls; 480
views at 1024×768 and 1280×960, thin and thick) the first pass refuses 50; the fallback
families detect 42 of them with the right names (each hole's centre within 0.76 × its short
semi-axis of the truth, p95 0.28: only part of a lit hole is dark or bright); the other 8
are lit by a light at the lens so that the holes' median level is within 1–7 noise σ of the
face's. With random holes painted over (3120 views), never a wrong assignment there either.

Convention
----------
Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), x right, y down.
Ellipses are ``(cx, cy, a, b, theta)``: centre (px), semi-axes ``a >= b`` (px) and the direction
of ``a`` in radians from +x towards +y, in ``[0, π)``. Model (flange-frame) coordinates are mm.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..camera import CameraModel
from ..errors import DetectionError, InputError
from ..flange import FlangeModel
from . import rim_first
from .edges import EdgeField, directional_derivative, ellipse_samples, subpixel_edges

logger = logging.getLogger(__name__)

__all__ = ["Detection", "detect_flange", "to_gray", "ellipse_points", "conic_of_ellipse",
           "ellipse_of_conic", "fit_ellipse_robust"]

#: Pixels kept between the face rim and the image border; closer means "cut by the border".
BORDER_MARGIN_PX = 3.0

#: Largest squared ratio (predicted hole image / blob) along any direction accepted by the
#: first pass's hole-shape test (see :func:`_match_pattern`): axes within ~1.5×, both ways.
HOLE_SHAPE_MAX = 2.2

#: The same bound, one-sided, for the fallback family "dark": a blob may be smaller than the
#: hole's image down to ~0.47× along a direction (never larger than 1.5×). A hole's inner wall
#: seen through its mouth is often lit (a light near the lens lights all of it), which leaves
#: only part of the hole dark, cut along the direction of the tilt — never more than the hole.
#: Measured on ray-cast images: the first pass's dark blob at a true hole exceeds 2.2 for 8 %
#: of the holes, 4.0 for 2.6 % and 4.5 for 2.6 % (the rest are holes split in two by a lit band,
#: see :func:`_pair_blobs`); it falls below 1 / 2.2 only for a blob merged with a shadow.
#: Not in the first pass: the two-sided bound also rejects wrong assignments whose affinity
#: implies larger holes (on ray-cast images with holes painted over, the one-sided bound there
#: let a rotated 4-hole assignment with a spurious blob beside the rim beat the right 3-hole
#: one); the fallback asks its matches for more rim support instead (FALLBACK_MIN_RIM_SUPPORT).
HOLE_SHRINK_MAX = 4.5

#: The same bound for blobs *brighter* than the face (the fallback family "bright"): a wall
#: lit more brightly than the face (a light at the lens, a steep view) is brightest where it
#: faces the camera, in the middle of the hole, and falls off towards both ends of the hole's
#: major axis, so the bright part can span a third of the hole's image along it (measured on
#: ray-cast images: λ > 4.5 for 79 % of the bright blobs at true holes, > 10 for 36 %).
BRIGHT_SHRINK_MAX = 12.0

#: Least rim support (see :class:`Detection`) of a detection by a fallback family, whatever
#: the number of holes (the first pass asks 0.2, or 0.5 with three holes): its hole evidence
#: is weaker (fainter blobs, looser shape bounds), so the face's outline must confirm it.
#: Measured: right detections of ray-cast images have ≥ 0.46 (238 images), those of sim.render
#: images ≥ 0.68; the wrong assignments the one-sided shape bound let through had 0.25–0.28.
FALLBACK_MIN_RIM_SUPPORT = 0.4
#: With four or more holes matched, a region outline that does not follow the predicted rim
#: (the face merged with a wrist or side wall as bright) is overruled when this share of the
#: rim's samples finds an edge within 1.5 px of the holes' homography's rim, all agreeing on
#: one ellipse.
RIM_EDGE_CONFIRM_SHARE = 0.8
#: ... and when that edge is a real one: its median |∇I·n| along the fitted rim at least this
#: many times the pixel noise after the filter (:func:`_rim_edge_sigmas`; rims of rendered
#: faces measure ≥ 15, median 33–55; plain noise finds "edges" within 1.5 px everywhere).
RIM_EDGE_CONFIRM_SIGMAS = 10.0


@dataclass(frozen=True, eq=False)
class Detection:
    """Coarse image of a flange: rim and hole ellipses, hole names, boundary points.

    Attributes
    ----------
    outer : tuple of 5 floats
        Face rim ellipse ``(cx, cy, a, b, theta)`` in distorted pixels.
    holes : dict of str to tuple of 5 floats
        Ellipse of every hole found, keyed by the flange model's hole names.
    missing : tuple of str
        Model holes that were not found (hidden, cut, covered by a highlight).
    contour_points : dict of str to ndarray, shape (N, 2)
        Boundary points (px) behind each ellipse: sub-pixel edge points (inliers of the fit,
        curvature-bias corrected) for the rim and the holes; for a hole whose edge could not be
        traced all round (partly covered) its pixel-accurate threshold contour instead.
    gray : ndarray, shape (H, W), float64
        The grey image used (0–255 scale; see :func:`to_gray`).
    model2image : ndarray, shape (3, 3)
        Approximate plane homography from flange-plane mm (z = 0) to distorted pixels, fitted
        to the matched hole centres (an affinity when only three holes matched).
    assignment_error_mm : float
        RMS residual of the hole-pattern fit in the flange plane (mm).
    runner_up_error_mm : float
        The same for the best *different* assignment with as many holes (inf if none).
    rim_support : float
        Fraction of the face region's outline lying on the rim the hole assignment predicts
        (below 0.2, or 0.5 with only three holes, the detection is refused; below 0.4 when a
        fallback blob family found the holes).
    edge_field : EdgeField or None
        The gradient of ``gray`` over the flange's bounding box (+ margin), as used for the
        sub-pixel edges here; pass it to :func:`subpixel_edges` instead of ``gray`` to reuse it.
    rim_first_starts : tuple of ndarray (4, 4), or None
        Set when the holes were placed by the rim-first spin search
        (:mod:`flangecal.vision.rim_first`) rather than found as blobs: the flange2cam of each
        circle-pose branch of the rim at its best spin, the accepted one first.  The holes'
        ellipses start as the model's at the first pose (refined to sub-pixel edges where
        those are found, kept as they are where not), whose branch the search does not decide:
        the pose stage fits both from these poses.
    coarse_regions : CoarseRegions or None
        The coarse stage's bright regions, kept so that the pose stage's second opinion
        (:func:`detect_rim_first`) need not search the image again; the binarisations the
        first scan did not reach are made only when it asks (:meth:`CoarseRegions.all`).
    """

    outer: tuple
    holes: dict
    missing: tuple
    contour_points: dict
    gray: np.ndarray = field(repr=False)
    model2image: np.ndarray = field(default_factory=lambda: np.eye(3), repr=False)
    assignment_error_mm: float = 0.0
    runner_up_error_mm: float = math.inf
    rim_support: float = math.nan
    edge_field: EdgeField | None = field(default=None, repr=False)
    rim_first_starts: tuple | None = field(default=None, repr=False)
    coarse_regions: "CoarseRegions | None" = field(default=None, repr=False, compare=False)


class CoarseRegions:
    """The coarse stage's regions of one image (:func:`_candidates`): those the scans have
    seen, and the rest of the binarisations, generated only when :meth:`all` is called (the
    first scan usually stops at the first matching one; generating the rest costs ~25 ms at
    1280×960)."""

    def __init__(self, seen: list, rest) -> None:
        self._seen, self._rest, self._all = list(seen), rest, None

    def all(self) -> list:
        """Every region, smallest first (the order the fallback scans use)."""
        if self._all is None:
            self._all = sorted(self._seen + list(self._rest or ()),
                               key=lambda c: c.bbox[2] * c.bbox[3])
            self._seen, self._rest = [], None
        return self._all


# ============================================================================================
# image conversion
def to_gray(image) -> np.ndarray:
    """Grey float64 image on a 0–255 scale from a grey, BGR or BGRA uint8/uint16/float image.

    Parameters
    ----------
    image : ndarray, shape (H, W), (H, W, 3) or (H, W, 4)
        uint8 (used as is), uint16 (scaled by the smallest bit depth ≥ 8 holding its maximum,
        so 10-, 12- and 16-bit data all map to 0–255) or float (used as is). Colour is BGR
        (OpenCV's order), converted with the ITU-R BT.601 luma weights.

    Returns
    -------
    gray : ndarray, shape (H, W), float64
        A new array, except for a float64 (H, W) input, which is returned itself (after the
        finiteness check): the pipeline converts once and passes the result on.
    """
    img = np.asarray(image)
    if img.ndim == 2 and img.dtype == np.float64:
        if not np.all(np.isfinite(img)):
            raise InputError("image contains NaN or infinite values.")
        return img
    if img.ndim == 3 and img.shape[2] in (3, 4):
        b, g, r = (img[:, :, k].astype(np.float64) for k in range(3))
        gray = 0.114 * b + 0.587 * g + 0.299 * r
    elif img.ndim == 3 and img.shape[2] == 1:
        gray = img[:, :, 0].astype(np.float64)
    elif img.ndim == 2:
        gray = img.astype(np.float64)
    else:
        raise InputError(f"image has shape {img.shape}, expected (H, W) grey or (H, W, 3) BGR.")
    if img.dtype == np.uint16:
        top = float(gray.max()) if gray.size else 0.0
        bits = max(8, int(math.ceil(math.log2(top + 1.0)))) if top > 0 else 8
        gray *= 255.0 / (2 ** bits - 1)
    elif img.dtype not in (np.uint8,) and not np.issubdtype(img.dtype, np.floating):
        raise InputError(f"image dtype is {img.dtype}, expected uint8, uint16 or float.")
    if np.issubdtype(img.dtype, np.floating) and not np.all(np.isfinite(gray)):
        raise InputError("image contains NaN or infinite values.")
    return gray


# ============================================================================================
# ellipse helpers (px)
def _canonical(cx, cy, a, b, theta) -> tuple:
    if b > a:
        a, b, theta = b, a, theta + 0.5 * math.pi
    return (float(cx), float(cy), float(a), float(b), float(theta % math.pi))


def _from_cv_box(box) -> tuple:
    (cx, cy), (w, h), ang = box
    return _canonical(cx, cy, 0.5 * w, 0.5 * h, math.radians(ang))


def conic_of_ellipse(ellipse) -> np.ndarray:
    """Conic matrix (3, 3) of an ellipse ``(cx, cy, a, b, theta)``: ``[x y 1] C [x y 1]ᵀ = 0``,
    negative inside, scaled so that the quadratic part has unit Frobenius norm."""
    cx, cy, a, b, theta = (float(v) for v in ellipse)
    c, s = math.cos(theta), math.sin(theta)
    # A = R diag(1/a², 1/b²) Rᵀ written out (scalar arithmetic: this runs for every fit)
    ia2, ib2 = 1.0 / (a * a), 1.0 / (b * b)
    a00 = c * c * ia2 + s * s * ib2
    a01 = c * s * (ia2 - ib2)
    a11 = s * s * ia2 + c * c * ib2
    g0 = -(a00 * cx + a01 * cy)
    g1 = -(a01 * cx + a11 * cy)
    f = -(g0 * cx + g1 * cy) - 1.0
    norm = math.sqrt(a00 * a00 + 2.0 * a01 * a01 + a11 * a11)
    return np.array([[a00, a01, g0], [a01, a11, g1], [g0, g1, f]]) / norm


def ellipse_of_conic(C) -> tuple | None:
    """``(cx, cy, a, b, theta)`` of an ellipse conic, or None if ``C`` is not a real ellipse."""
    C = np.asarray(C, dtype=np.float64)
    C = 0.5 * (C + C.T)
    A, g, f = C[:2, :2], C[:2, 2], C[2, 2]
    if np.linalg.det(A) <= 0:
        return None
    if np.trace(A) < 0:
        A, g, f = -A, -g, -f
    ctr = -np.linalg.solve(A, g)
    k = -(f + g @ ctr)  # A (x - c)·(x - c) = k on the ellipse
    if not k > 0:
        return None
    w, V = np.linalg.eigh(A / k)
    a, b = 1 / math.sqrt(w[0]), 1 / math.sqrt(w[1])
    theta = math.atan2(V[1, 0], V[0, 0])
    return _canonical(ctr[0], ctr[1], a, b, theta)


def ellipse_points(ellipse, n: int = 360) -> np.ndarray:
    """``n`` points (n, 2) evenly spaced in the ellipse's parameter."""
    cx, cy, a, b, theta = (float(v) for v in ellipse)
    s = np.linspace(0, 2 * math.pi, n, endpoint=False)
    c, si = math.cos(theta), math.sin(theta)
    x, y = a * np.cos(s), b * np.sin(s)
    return np.column_stack([cx + c * x - si * y, cy + si * x + c * y])


def _sampson_px(ellipse, pts: np.ndarray) -> np.ndarray:
    """Approximate geometric distance (px) of points to an ellipse (Sampson)."""
    C = conic_of_ellipse(ellipse)
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    x, y = pts[:, 0], pts[:, 1]
    # [x y 1] C [x y 1]ᵀ and its gradient written out (C is symmetric)
    gx = C[0, 0] * x + C[0, 1] * y + C[0, 2]
    gy = C[0, 1] * x + C[1, 1] * y + C[1, 2]
    val = x * gx + y * gy + (C[0, 2] * x + C[1, 2] * y + C[2, 2])
    return val / np.maximum(2.0 * np.sqrt(gx * gx + gy * gy), 1e-12)


def _median(values: np.ndarray) -> float:
    """``np.median`` of a 1-D float array (the same value: the middle order statistic, or the
    mean of the two middle ones; NaN if any value is NaN) from one partial sort, without
    np.median's general-axis overhead (it runs in every trimming round)."""
    n = values.size
    if n == 0 or np.isnan(values).any():
        return float(np.median(values)) if n else math.nan
    lo, hi = (n - 1) // 2, n // 2
    part = np.partition(values, [lo, hi])
    return float(part[lo]) if lo == hi else float((part[lo] + part[hi]) / 2.0)


def fit_ellipse_robust(pts, min_sigma_px: float = 0.3, iterations: int = 4
                       ) -> tuple[tuple, np.ndarray]:
    """Ellipse fit (OpenCV's direct fit) robust to outliers: best-supported of 24 spread
    6-point subsets, then iterative 3σ trimming.

    Parameters
    ----------
    pts : ndarray, shape (N, 2)
        Boundary points (px), N ≥ 6.
    min_sigma_px : float
        Floor of the residual scale used for trimming (px).
    iterations : int
        Trimming rounds.

    Returns
    -------
    ellipse : tuple of 5 floats
        ``(cx, cy, a, b, theta)``.
    inliers : ndarray, shape (N,), bool
    """
    pts = np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
    finite = np.isfinite(pts).all(axis=1)
    keep = finite.copy()
    n_f = int(np.count_nonzero(finite))
    if n_f < 6:
        raise DetectionError(f"ellipse fit: {n_f} boundary points, expected at least 6.")
    # all points finite (the usual case): the masked copies are the points themselves
    pts_f = pts if n_f == len(pts) else pts[finite]
    origin = pts_f.mean(axis=0)  # centred float32 input keeps OpenCV's fit well-posed
    def fit(mask):
        sel = pts if mask is None else pts[mask]
        box = cv2.fitEllipseDirect((sel - origin).astype(np.float32))
        (cx, cy), axes, ang = box
        return _from_cv_box(((cx + origin[0], cy + origin[1]), axes, ang))
    ell = fit(None if pts_f is pts else keep)
    r_first = np.abs(_sampson_px(ell, pts_f))
    best_support = np.sum(r_first < 1.0)
    # the subsets are only needed when the plain fit leaves many points off the ellipse
    if n_f >= 24 and best_support < 0.9 * n_f:
        # Robust start: deterministic spread subsets (one point per sextant, swept over a
        # sextant) so that a contiguous outlier arc cannot pull the first fit; the
        # best-supported one wins.
        idx_f = np.nonzero(finite)[0]
        order = idx_f[np.argsort(np.arctan2(*(pts[idx_f] - origin).T[::-1]))]
        for k in range(24):
            sub = order[(np.round(k * n_f / 144.0 + np.arange(6) * n_f / 6.0).astype(int)) % n_f]
            sub_mask = np.zeros(len(pts), bool)
            sub_mask[sub] = True
            try:
                cand = fit(sub_mask)
            except cv2.error:
                continue
            if not (np.all(np.isfinite(cand)) and cand[3] > 0):
                continue
            support = np.sum(np.abs(_sampson_px(cand, pts_f)) < 1.0)
            if support > best_support:
                ell, best_support = cand, support
        r_first = None  # the start has changed
        r0 = np.abs(_sampson_px(ell, pts))
        keep = finite & (r0 < max(1.0, 3.0 * min_sigma_px))
        if keep.sum() >= 6:
            ell = fit(keep)
        else:
            keep = finite.copy()
    for it in range(iterations):
        # the first round's distances are the support test's when nothing changed since
        r = r_first if it == 0 and r_first is not None and pts_f is pts \
            else np.abs(_sampson_px(ell, pts))
        sigma = max(min_sigma_px, 1.4826 * _median(r[keep]))
        new_keep = finite & (r < 3.0 * sigma)
        if new_keep.sum() < 6 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
        ell = fit(keep)
    return ell, keep


# ============================================================================================
# candidate regions
@dataclass
class _Blob:
    center: np.ndarray          # (2,) px, full-image coordinates
    ellipse: tuple              # (cx, cy, a, b, theta) px
    contour: np.ndarray         # (N, 2) px
    area: float
    pair: bool = False          # two dark blobs standing for one hole (see _pair_blobs)


@dataclass
class _Candidate:
    contour: np.ndarray         # (N, 2) outer contour (px)
    bbox: tuple                 # x, y, w, h
    blobs: list
    touches_border: bool
    # the region's smoothed ROI and mask with the blob parameters, for the fallback families
    roi_args: tuple = field(default=(), repr=False)
    family_blobs: dict = field(default_factory=dict, repr=False)

    def blobs_of(self, family: str) -> list:
        """The region's blobs of a fallback family (see :data:`_FAMILIES`), found once."""
        if family not in self.family_blobs:
            if family == "pairs":
                _, _, _, _, hole_frac_max, _, major, _ = self.roi_args
                blobs = _pair_blobs(self.blobs_of("dark"), max(5.0, hole_frac_max * major))
            else:
                blobs = _find_blobs_levels(*self.roi_args, polarity=family)
            self.family_blobs[family] = blobs
        return self.family_blobs[family]


def _binaries(u8: np.ndarray):
    """Several binarisations of the (smoothed) 8-bit image, most useful first: bright = 255."""
    h, w = u8.shape
    _, otsu = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    yield otsu
    for frac in (0.25, 0.5):
        block = max(int(frac * min(h, w)) | 1, 31)
        yield cv2.adaptiveThreshold(u8, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY,
                                    block, -4)
    levels = np.percentile(u8[::4, ::4], [60, 80, 92, 97])
    for lv in np.unique(np.round(levels)):
        if 0 < lv < 255:
            yield ((u8 > lv) * 255).astype(np.uint8)


def _noise_sigma(img: np.ndarray) -> float:
    """Robust 1σ of pixel noise (image units) from the MAD of a second difference (Immerkær)."""
    img = np.asarray(img)
    if img.dtype == np.uint8 and img.size:
        src = ints = img.astype(np.int32)
    else:
        img = np.asarray(img, dtype=np.float64)
        # 8-bit data (integers in [0, 2^20)): the same second differences, exact, in int32
        # (less memory traffic than float64 and no conversion for the histogram below)
        with np.errstate(invalid="ignore"):  # values beyond int32 fail the test below
            ints = img.astype(np.int32) if img.size else None
        if (ints is not None and np.array_equal(ints, img) and ints.min() >= 0
                and ints.max() < (1 << 20)):
            src = ints
        else:
            src = img
    lap = np.abs(src[:-2, 1:-1] + src[2:, 1:-1] + src[1:-1, :-2] + src[1:-1, 2:]
                 - 4 * src[1:-1, 1:-1]).ravel()
    # integer images (8-bit data) give integer |Δ| ≤ 4·255: the median from their histogram
    if src is ints:
        small = lap if lap.size and lap.max() <= 4096 else None
    else:
        small = lap.astype(np.int64) if lap.size and lap.max() <= 4096 else None
        if small is not None and not np.array_equal(small, lap):
            small = None
    if small is not None:
        cum = np.cumsum(np.bincount(small))
        n = lap.size
        lo, hi = np.searchsorted(cum, [(n - 1) // 2, n // 2], side="right")
        median = 0.5 * (float(lo) + float(hi))
    else:
        median = float(np.median(lap))
    return float(1.4826 * median / math.sqrt(20.0))


def _percentile_u8(values: np.ndarray, q: float) -> float:
    """``np.percentile(values, q)`` (linear interpolation between order statistics) of uint8
    data, from its histogram instead of a partial sort."""
    return _percentile_of_histogram(np.bincount(values.ravel(), minlength=256), q)


def _percentile_of_histogram(counts: np.ndarray, q: float) -> float:
    """:func:`_percentile_u8` of the data whose histogram over 0, 1, 2, … is ``counts``."""
    return _percentiles_of_counts(counts, [q])[0]


def _percentiles_quantized(values: np.ndarray, qs, resolution: int = 4) -> list:
    """``np.percentile(values, qs)`` (linear interpolation between order statistics, the same
    arithmetic) from a histogram when every value is a multiple of ``1 / resolution`` in
    ``[0, 65536 / resolution)`` — 8-bit data and their 2×2 means — instead of a partial sort;
    any other data go to ``np.percentile``."""
    v = np.ravel(values)
    n = v.size
    scaled = v * float(resolution)
    index = scaled.astype(np.int64) if n else None
    if (not n or index.min() < 0 or index.max() >= 65536
            or not np.array_equal(index, scaled)):
        return [float(x) for x in np.percentile(v, qs)]
    return _percentiles_of_indices(index, qs, resolution)


def _percentiles_of_indices(index: np.ndarray, qs, resolution: int = 4) -> list:
    """:func:`_percentiles_quantized` of the values ``index / resolution``, given the
    non-negative integers ``index`` (any shape, at least one)."""
    return _percentiles_of_counts(np.bincount(np.ravel(index)), qs, resolution)


def _percentiles_of_counts(counts: np.ndarray, qs, resolution: int = 1) -> list:
    """``np.percentile`` (linear interpolation between order statistics, numpy's arithmetic) at
    ``qs`` of the data whose histogram over the values 0, 1/resolution, 2/resolution, … is
    ``counts`` (at least one count)."""
    cum = np.cumsum(np.asarray(counts, dtype=np.int64))
    n = int(cum[-1])
    out = []
    for q in qs:
        h = (n - 1) * np.true_divide(q, 100)  # numpy's virtual index of the linear method
        k = math.floor(h)
        k1 = min(k + 1, n - 1)
        # the k-th order statistic (0-based) is the smallest value whose cumulative count
        # exceeds k
        a, b = (float(i) / resolution for i in np.searchsorted(cum, [k, k1], side="right"))
        t = h - k
        diff = b - a
        # numpy's _lerp: a + (b − a) t, or b − (b − a)(1 − t) from t = 0.5 on
        out.append(float(b - diff * (1 - t)) if t >= 0.5 else float(a + diff * t))
    return out


def _find_blobs(gray_s: np.ndarray, region_mask: np.ndarray, x0: int, y0: int,
                hole_frac_max: float, hole_frac_min: float, major_px: float,
                min_contrast: float = 6.0) -> list:
    """Dark elliptical blobs inside a region (ROI arrays; returns full-image coordinates).

    ``min_contrast`` is the smallest hole depth (face minus hole level) accepted, in the units
    of ``gray_s``.
    """
    d_max = max(5.0, hole_frac_max * major_px)
    k = int(1.6 * d_max + 3) | 1
    # A square kernel: OpenCV runs rectangular morphology separably (fast); it still fills
    # every hole smaller than the kernel with the surrounding face level.
    kernel = np.ones((k, k), np.uint8)
    roi = gray_s
    blackhat8 = cv2.morphologyEx(roi, cv2.MORPH_BLACKHAT, kernel, borderType=cv2.BORDER_REPLICATE)
    interior = cv2.erode(region_mask, np.ones((3, 3), np.uint8))
    # the level histogram of the interior straight from the masked image (no masked copy,
    # which only the Otsu level below needs); OpenCV counts in float32, exact below 2^24
    if interior.size < (1 << 24):
        counts = cv2.calcHist([blackhat8], [0], interior, [256], [0, 256]).reshape(-1)
    else:
        counts = np.bincount(blackhat8[interior > 0], minlength=256)
    if counts.sum(dtype=np.float64) < 50:
        return []
    top = _percentile_of_histogram(counts, 99.5)
    if top <= 1.0 or top < min_contrast:
        return []
    vals = blackhat8[interior > 0]
    # the levels in float32 arithmetic, on the region's values only
    scaled = np.clip(vals.astype(np.float32) * (255.0 / top), 0, 255).astype(np.uint8)
    t_otsu, _ = cv2.threshold(scaled.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    # the threshold sits between the face and the holes: at least half the minimum depth
    thresh = max(t_otsu * top / 255.0, 0.5 * min_contrast)
    # Only pixels ≥ 2 px inside the region, and thin bridges opened: near the rim a dark side
    # wall or the background can otherwise merge with a hole that is only a few px from it.
    # Whatever is still clipped or merged fails the ellipse tests below.
    deep = cv2.erode(region_mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    # compared with the threshold's float32 value, like the levels (8-bit values are exact)
    dark = ((blackhat8 > np.float32(thresh)) & (deep > 0)).astype(np.uint8)
    dark = cv2.morphologyEx(dark, cv2.MORPH_OPEN,
                            cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)))
    contours, _ = cv2.findContours(dark, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    min_axis = max(1.5, 0.5 * hole_frac_min * major_px * 0.2)
    return [blob for blob, _ in _elliptical_blobs(contours, x0, y0, d_max, min_axis)]


def _elliptical_blobs(contours, x0: int, y0: int, d_max: float, min_axis: float):
    """The contours (ROI px) that are filled ellipses of plausible hole size: ``(blob,
    contour)`` pairs, the blobs in full-image coordinates."""
    for c in contours:
        if len(c) < 6:
            continue
        area = cv2.contourArea(c)
        if area < 8.0:
            continue
        pts = c[:, 0, :].astype(np.float64)
        ell = _from_cv_box(cv2.fitEllipse(c))
        cx, cy, a, b, _ = ell
        if b < min_axis or 2 * a > 1.6 * d_max or b < 0.15 * a:
            continue
        # fill ratio: the contour encloses the ellipse's area (pixel contour ≈ 1/2 px inside)
        ell_area = math.pi * (a + 0.5) * (b + 0.5)
        if not 0.7 < (area + 0.5 * len(c)) / ell_area < 1.3:
            continue
        full = (cx + x0, cy + y0, a, b, ell[4])
        yield _Blob(np.array([full[0], full[1]]), full, pts + [x0, y0], area), c


#: Hole signals of the fallback blob families, in the order tried: a hole darker than the face
#: (black-hat, see :func:`_find_blobs_levels`); a pair of those dark blobs standing for the two
#: ends of one hole (:func:`_pair_blobs`: no new blob search); with its inner wall lit, a hole
#: brighter than the face (excess over the median).
_FAMILIES = ("dark", "pairs", "bright")
#: Per family: the shape bound of :func:`_match_pattern`. Every family's assignment must
#: match ≥ 4 holes (FALLBACK_MIN_HOLES): three fit any affinity exactly, and with the fainter
#: blobs and looser shape bounds of the fallback that is too weak evidence (on ray-cast images
#: with three holes painted over, a 3-hole "dark" assignment of blobs 30–60 px off the holes
#: had the rim support 0.5 asked of it; no right fallback detection used three holes).
_FAMILY_SHRINK_MAX = {"dark": HOLE_SHRINK_MAX, "bright": BRIGHT_SHRINK_MAX,
                      "pairs": HOLE_SHRINK_MAX}
FALLBACK_MIN_HOLES = 4
#: The bound for a pair's blob (its minor axis is only the width of the hole's two ends).
PAIR_SHRINK_MAX = BRIGHT_SHRINK_MAX


def _pair_blobs(blobs: list, d_max: float) -> list:
    """Blobs with every pair of dark blobs that may be the two ends of one hole replaced by
    one blob spanning both.

    Lit by a light near the lens, a hole's inner wall is seen at its darkest where it is seen
    edge-on: at both ends of the hole's major axis, as two small dark blobs, symmetric about
    the hole's centre, with the middle of the wall about as bright as the face. Two blobs
    pair when they are mutually nearest, at most ``d_max`` (the largest hole image) and at
    least their short axes apart, with areas within 4× of each other; the pair's blob is
    centred between them, its major axis along the line joining them and spanning both, its
    minor axis their mean extent across it. Unpaired blobs are kept as they are.
    """
    m = len(blobs)
    if m < 2:
        return list(blobs)
    centers = np.array([b.center for b in blobs])
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=2)
    np.fill_diagonal(dist, np.inf)
    nearest = np.argmin(dist, axis=1)
    out, used = [], set()
    for i in range(m):
        j = int(nearest[i])
        if i in used or j in used or nearest[j] != i or j < i:
            continue
        bi, bj = blobs[i], blobs[j]
        if not (bi.ellipse[3] + bj.ellipse[3] <= dist[i, j] <= d_max
                and max(bi.area, bj.area) <= 4.0 * min(bi.area, bj.area)):
            continue
        u = (bj.center - bi.center) / dist[i, j]
        v = np.array([-u[1], u[0]])

        def half_width(blob, direction):
            cx, cy, a, b, th = blob.ellipse
            c, s_ = math.cos(th), math.sin(th)
            along, across = direction @ [c, s_], direction @ [-s_, c]
            return math.sqrt((a * along) ** 2 + (b * across) ** 2)

        a_pair = 0.5 * dist[i, j] + 0.5 * (half_width(bi, u) + half_width(bj, u))
        b_pair = 0.5 * (half_width(bi, v) + half_width(bj, v))
        center = 0.5 * (bi.center + bj.center)
        ell = _canonical(center[0], center[1], a_pair, b_pair, math.atan2(u[1], u[0]))
        out.append(_Blob(center, ell, np.vstack([bi.contour, bj.contour]), bi.area + bj.area,
                         pair=True))
        used.update((i, j))
    out.extend(b for k, b in enumerate(blobs) if k not in used)
    return out


def _find_blobs_levels(gray_roi: np.ndarray, region_mask: np.ndarray, x0: int, y0: int,
                       hole_frac_max: float, hole_frac_min: float, major_px: float,
                       min_contrast: float, polarity: str) -> list:
    """Elliptical blobs darker (``polarity`` "dark") or brighter ("bright") than the
    surrounding face, over a ladder of levels instead of one Otsu level: the largest
    hole-like blob of each nested branch.

    :func:`_find_blobs` thresholds the black-hat once, between the face and the holes; when a
    hole's inner wall is lit that level can keep only part of it (or, with a dark gap beside
    the rim in the same region, none), and a wall lit more brightly than the face makes the
    hole brighter than it. Here the black-hat (or the excess over the local median) is
    thresholded at levels from half the minimum hole depth up, ×1.6 apart; going up the
    ladder a blob is kept unless it lies inside one kept at a lower level (the whole hole
    rather than its darkest part).

    ``gray_roi`` is the region's part of the image itself (not the first pass's stretch, which
    clips the brightest 0.2 % of the image: often just the holes when their walls are lit) and
    ``min_contrast`` is in its units; the ROI is stretched over its own range here.
    """
    lo_r, hi_r = float(np.min(gray_roi)), float(np.max(gray_roi))
    scale_r = 255.0 / max(hi_r - lo_r, 1e-6)
    gray_s = cv2.GaussianBlur(cv2.convertScaleAbs(np.subtract(gray_roi, lo_r, dtype=np.float64),
                                                  alpha=scale_r), (0, 0), 1.0)
    min_contrast = min_contrast * scale_r
    d_max = max(5.0, hole_frac_max * major_px)
    k = int(1.6 * d_max + 3) | 1
    kernel = np.ones((k, k), np.uint8)
    if polarity == "dark":
        signal = cv2.morphologyEx(gray_s, cv2.MORPH_BLACKHAT, kernel,
                                  borderType=cv2.BORDER_REPLICATE)
    else:
        # Brighter than the face level, which is the median over the kernel here: a top-hat
        # (minus an opening) would also flag the face's specular highlight, a bump that an
        # opening cuts off (≈ 5× more than a median does). Outside the region the image is
        # taken at the region's median level, so that the darker surroundings cannot lower the
        # level near the rim.
        src = gray_s.copy()
        outside = region_mask == 0
        src[outside] = int(round(_percentile_u8(gray_s[~outside], 50.0)))
        signal = cv2.subtract(gray_s, cv2.medianBlur(src, k))
    deep = cv2.erode(region_mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    inside = deep > 0
    if np.count_nonzero(inside) < 50:
        return []
    top = _percentile_u8(signal[inside], 99.5)
    level = 0.5 * min_contrast
    if top <= level:
        return []
    signal = np.where(inside, signal, 0).astype(np.uint8)
    min_axis = max(1.5, 0.5 * hole_frac_min * major_px * 0.2)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    claimed = np.zeros(signal.shape, np.uint8)
    blobs = []
    while level < top:
        dark = (signal > np.float32(level)).astype(np.uint8)
        dark = cv2.morphologyEx(dark, cv2.MORPH_OPEN, cross)
        contours, _ = cv2.findContours(dark, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        for blob, c in _elliptical_blobs(contours, x0, y0, d_max, min_axis):
            ix, iy = int(round(blob.center[0] - x0)), int(round(blob.center[1] - y0))
            if (0 <= iy < claimed.shape[0] and 0 <= ix < claimed.shape[1]
                    and claimed[iy, ix]):
                continue
            cv2.drawContours(claimed, [c], -1, 1, -1)
            blobs.append(blob)
        level *= 1.6
    return blobs


def _components(binary: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """``cv2.connectedComponentsWithStats`` (8-connectivity) of a binary image: ``(count,
    labels, stats)``.  16-bit labels where they suffice — the same components, at about a third
    of the CPU time — and 32-bit ones otherwise (OpenCV refuses, rather than wraps, beyond
    65535 labels)."""
    try:
        n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8,
                                                                   ltype=cv2.CV_16U)
    except cv2.error:
        n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    return n_lab, labels, stats


def _half_resolution(gray: np.ndarray) -> np.ndarray:
    """OpenCV's bilinear halving (``cv2.resize`` to (W // 2, H // 2), ``INTER_LINEAR``: 2×2
    pixel means) of a float64 image, in bands of fewer than 2¹⁶ output pixels.

    An exact halving samples source rows 2r and 2r + 1 for output row r only, so the bands give
    the whole image's values bit for bit; OpenCV runs a call that small in the calling thread,
    without waking its thread pool, whose workers spin on after each parallel call (with the
    ``cv2.max`` the detector used after it, ~1.5 ms CPU time per 1280×960 image for no gain in
    wall time).
    """
    h, w = gray.shape
    half_h, half_w = h // 2, w // 2
    out = np.empty((half_h, half_w))
    rows = max(1, (1 << 16) // max(half_w, 1) - 1)
    for r0 in range(0, half_h, rows):
        r1 = min(half_h, r0 + rows)
        out[r0:r1] = cv2.resize(gray[2 * r0:2 * r1, :2 * half_w], (half_w, r1 - r0),
                                interpolation=cv2.INTER_LINEAR)
    return out


def _half_resolution_sums_u8(image: np.ndarray) -> np.ndarray:
    """2×2 pixel sums (uint16, shape (H // 2, W // 2)) of an 8-bit grey image: a quarter of
    them is :func:`_half_resolution` of its float64 copy exactly (the sums of 8-bit values are
    exact in any order), from 1 byte per pixel read instead of 8.

    Each row is read as little-endian 16-bit words, which pair the pixels 2x and 2x + 1.
    """
    h, w = image.shape
    pairs = image[:2 * (h // 2), :2 * (w // 2)]
    if not pairs.flags.c_contiguous:
        pairs = np.ascontiguousarray(pairs)
    words = pairs.view(np.dtype("<u2"))
    row_sums = words & 0xFF
    row_sums += words >> 8
    return row_sums[0::2] + row_sums[1::2]


def _candidates(gray: np.ndarray, flange: FlangeModel, source: np.ndarray | None = None):
    """Yield candidate regions (with their hole-like blobs), binarisation by binarisation.

    Regions are found at half resolution (4× fewer pixels; the face is ≥ 75 px across there);
    the hole blobs are then segmented at full resolution inside each region. ``source``: the
    8-bit image ``gray`` holds as float64 (see :func:`_detect_gray`), whose bytes then stand in
    for ``gray`` here (the same values).
    """
    h, w = gray.shape
    if source is not None:
        # 8-bit data: the half-resolution image as 2×2 sums, its levels from their histogram
        # and its stretched 8-bit image by a table over the 1021 possible sums (each entry the
        # same arithmetic as on the image: the same bytes, without a float64 half image)
        sums = _half_resolution_sums_u8(source)
        lo, hi = _percentiles_of_indices(sums[::2, ::2], [0.5, 99.8])
        scale = 255.0 / max(float(hi - lo), 1e-6)
        levels = np.maximum(np.arange(4 * 255 + 1) * 0.25 - lo, 0.0)
        table = cv2.convertScaleAbs(levels[None, :], alpha=scale).reshape(-1)
        u8_half = cv2.GaussianBlur(np.take(table, sums), (0, 0), 0.7)
        # the same stretch of the full-resolution bytes, for the regions: a 256-entry table
        stretch = cv2.convertScaleAbs(np.maximum(np.arange(256.0) - lo, 0.0)[None, :],
                                      alpha=scale)
        full = source
    else:
        half = _half_resolution(gray)
        # a subsample is plenty for levels (8-bit data: from its histogram, same values)
        lo, hi = _percentiles_quantized(half[::2, ::2], [0.5, 99.8])
        scale = 255.0 / max(float(hi - lo), 1e-6)
        # the level clamp in place (no fresh image-sized temporaries: their page faults cost
        # more than the arithmetic)
        np.subtract(half, lo, out=half)
        np.maximum(half, 0.0, out=half)
        u8_half = cv2.GaussianBlur(cv2.convertScaleAbs(half, alpha=scale), (0, 0), 0.7)
        full = gray
    d_holes = np.array([hh.diameter for hh in flange.holes])
    hole_frac_max = float(d_holes.max() / flange.outer_diameter)
    hole_frac_min = float(d_holes.min() / flange.outer_diameter)
    min_area_half = 150.0
    hh_, ww_ = u8_half.shape
    # Holes must be clearly darker than the face: 8 noise σ (of the full-resolution image) and
    # 4 % of the image's range, in the stretched units the blobs are found in.
    cy, cx = h // 2, w // 2
    noise = _noise_sigma(full[max(0, cy - 128): cy + 128, max(0, cx - 128): cx + 128])
    min_contrast = max(8.0 * noise, 0.04 * float(hi - lo)) * scale
    seen: list[tuple] = []
    for binary in _binaries(u8_half):
        # Components first (fast, in C): only regions of plausible size get contours.
        n_lab, labels, stats = _components(binary)
        big = np.nonzero((stats[1:, cv2.CC_STAT_AREA] >= min_area_half)
                         & (np.minimum(stats[1:, 2], stats[1:, 3]) >= 8)
                         & (stats[1:, 2] * stats[1:, 3] <= 0.8 * hh_ * ww_))[0] + 1
        for lab in big:
            xh, yh, bwh, bhh, _ = (int(v) for v in stats[lab])
            key = (xh, yh, bwh, bhh)
            if any(abs(xh - s[0]) <= 1 and abs(yh - s[1]) <= 1 and abs(bwh - s[2]) <= 2
                   and abs(bhh - s[3]) <= 2 for s in seen):
                continue
            seen.append(key)
            comp = (labels[yh:yh + bhh, xh:xh + bwh] == lab).astype(np.uint8)
            contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            c_half = max(contours, key=len)[:, 0, :].astype(np.float64) + [xh, yh]
            # half-res pixel centre i is full-res 2i + 0.5
            c_full = 2.0 * c_half + 0.5
            pad = 4
            x, y = 2 * xh, 2 * yh
            bw, bh = 2 * bwh + 1, 2 * bhh + 1
            x0, y0 = max(0, x - pad), max(0, y - pad)
            x1, y1 = min(w, x + bw + pad), min(h, y + bh + pad)
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            poly = np.round(c_full - [x0, y0]).astype(np.int32)
            cv2.fillPoly(mask, [poly], 255)
            if source is not None:
                stretched = cv2.LUT(source[y0:y1, x0:x1], stretch)
            else:
                level = np.subtract(gray[y0:y1, x0:x1], lo)
                np.maximum(level, 0.0, out=level)
                stretched = cv2.convertScaleAbs(level, alpha=scale)
            roi = cv2.GaussianBlur(stretched, (0, 0), 1.0)
            major = float(max(bw, bh))
            blobs = _find_blobs(roi, mask, x0, y0, hole_frac_max, hole_frac_min, major,
                                min_contrast)
            touches = xh <= 1 or yh <= 1 or xh + bwh >= ww_ - 1 or yh + bhh >= hh_ - 1
            # every region is yielded (the fallback families search all of them); the first
            # pass uses those with ≥ 3 blobs, or one touching the border
            yield _Candidate(c_full, (x, y, bw, bh), blobs, touches,
                             (full[y0:y1, x0:x1], mask, x0, y0, hole_frac_max, hole_frac_min,
                              major, min_contrast / scale))


# ============================================================================================
# pattern assignment
@dataclass
class _Match:
    assignment: tuple           # per model hole: blob index or -1
    n_matched: int
    error_mm: float
    affine: np.ndarray          # (2, 3) model mm -> px


def _fit_affine(model_xy: np.ndarray, img_xy: np.ndarray) -> np.ndarray:
    X = np.column_stack([model_xy, np.ones(len(model_xy))])
    sol, *_ = np.linalg.lstsq(X, img_xy, rcond=None)
    return sol.T  # (2, 3)


def _affine_error_mm(affine: np.ndarray, model_xy: np.ndarray, img_xy: np.ndarray) -> float:
    L, t = affine[:, :2], affine[:, 2]
    back = np.linalg.solve(L, (img_xy - t).T).T
    return float(np.sqrt(np.mean(np.sum((back - model_xy) ** 2, axis=1))))


@functools.lru_cache(maxsize=16)
def _model_triples(model_key: tuple) -> tuple[float, np.ndarray]:
    """Hole spacing (mm) and the inverses (T, 3, 3) of the ``[x y 1]`` matrices of the
    non-collinear ordered model-hole triples, for the hole centres ``model_key`` (a tuple of
    (x, y) pairs, mm): they depend on the flange model only, so they are built once per model."""
    model = np.array(model_key, dtype=np.float64)
    n = len(model)
    dists = np.linalg.norm(model[:, None] - model[None], axis=2)
    spacing = float(np.min(dists[np.triu_indices(n, 1)]))
    mtrip = np.array(list(itertools.permutations(range(n), 3)))
    M = np.concatenate([model[mtrip], np.ones((len(mtrip), 3, 1))], axis=2)  # (T, 3, 3)
    area = np.abs(np.linalg.det(M))
    Minv = np.linalg.inv(M[area > 0.05 * spacing ** 2])
    Minv.flags.writeable = False
    return spacing, Minv


def _match_pattern(blobs: list, flange: FlangeModel, max_blobs: int = 14,
                   shrink_max: float = HOLE_SHAPE_MAX) -> tuple[list[_Match], list]:
    """All distinct hole assignments with ≥ 3 matched holes, best first, and the blobs used
    (the largest ``max_blobs``); assignments index into that blob list. ``shrink_max``: the
    largest squared ratio hole image / blob along a direction (see below)."""
    holes = flange.holes
    n = len(holes)
    model = np.array([[hh.x, hh.y] for hh in holes])
    radii = np.array([hh.radius for hh in holes])
    if len(blobs) > max_blobs:
        blobs = sorted(blobs, key=lambda b: -b.area)[:max_blobs]
    m = len(blobs)
    if m < 3:
        return [], blobs
    centers = np.array([b.center for b in blobs])
    blob_a = np.array([b.ellipse[2] for b in blobs])
    blob_b = np.array([b.ellipse[3] for b in blobs])
    spacing, Minv = _model_triples(tuple(map(tuple, model.tolist())))
    tol_mm = 0.3 * spacing

    # every ordered model triple (non-collinear) against every unordered blob triple
    btrip = np.array(list(itertools.combinations(range(m), 3)))
    U = centers[btrip]  # (B, 3, 2)
    # affine^T = Minv @ U for every (model triple, blob triple): (T, B, 3, 2), the three
    # products summed in order (broadcast arithmetic: a fraction of einsum's time)
    Mi = Minv[:, None, :, :, None]
    Ub = U[None, :, None, :, :]
    AT = (Mi[..., 0, :] * Ub[..., 0, :] + Mi[..., 1, :] * Ub[..., 1, :]
          + Mi[..., 2, :] * Ub[..., 2, :])
    L = np.swapaxes(AT[..., :2, :], -1, -2)  # (T, B, 2, 2) linear part
    det = L[..., 0, 0] * L[..., 1, 1] - L[..., 0, 1] * L[..., 1, 0]
    # singular values of the 2×2 linear parts in closed form (σ₁² + σ₂² = ‖L‖², σ₁σ₂ = |det|)
    frob2 = np.sum(L * L, axis=(-2, -1))
    s_max = np.sqrt(0.5 * (frob2 + np.sqrt(np.maximum(frob2 * frob2 - 4.0 * det * det, 0.0))))
    with np.errstate(divide="ignore", invalid="ignore"):
        s_min = np.where(s_max > 0, np.abs(det) / s_max, 0.0)
    ok = (det < 0) & (s_min > 0.15 * s_max) & (s_min * flange.outer_radius > 10.0)
    ti, bi = np.nonzero(ok)
    if ti.size == 0:
        return [], blobs
    AT = AT[ti, bi]  # (K, 3, 2)
    s_min = s_min[ti, bi]
    # predicted hole centres: [x y 1] @ affineᵀ, the three products summed in order
    pred = (model[None, :, 0, None] * AT[:, None, 0] + model[None, :, 1, None] * AT[:, None, 1]
            + AT[:, None, 2])  # (K, n, 2)
    # matching tolerance in px from the mm tolerance (conservative: the short axis)
    tol_px = tol_mm * s_min
    diff = pred[:, :, None, :] - centers[None, None, :, :]
    d = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1])  # (K, n, m)
    # Hole shape consistency: the blob's ellipse must match the affinity's image of the hole
    # circle in size, elongation and orientation. With Σ the ellipses' second-moment matrices
    # (+0.7² px² so that pixel-sized errors of small blobs do not count), the eigenvalues of
    # Σ_blob⁻¹ Σ_pred are the squared axis ratios along the principal directions; each must lie
    # within a factor 2.2 (axes within ~1.5×). Crescents of a side wall or the dark gap beside
    # the rim are elongated the wrong way and fail this. The fallback families allow blobs
    # smaller than the hole (``shrink_max``, see HOLE_SHRINK_MAX; a pair's blob always
    # PAIR_SHRINK_MAX), never larger. Only
    # (hypothesis, hole, blob) triples within the distance tolerance are tested (a few per cent
    # of them).
    kk, jj, mm = np.nonzero(d < tol_px[:, None, None])
    Lk = np.swapaxes(AT[:, :2, :], 1, 2)  # (K, 2, 2) linear part, model mm -> px
    LLt = Lk @ np.swapaxes(Lk, 1, 2)
    slack = 0.49 * np.eye(2)
    sig_pred = radii[jj, None, None] ** 2 * LLt[kk] + slack  # (S, 2, 2)
    th = np.array([b.ellipse[4] for b in blobs])
    rot = np.stack([np.stack([np.cos(th), -np.sin(th)], -1),
                    np.stack([np.sin(th), np.cos(th)], -1)], -2)
    sig_blob = rot @ (np.stack([blob_a ** 2, blob_b ** 2], -1)[..., None]
                      * np.swapaxes(rot, 1, 2)) + slack
    # trace and determinant of M = Σ_blob⁻¹ Σ_pred without forming M:
    # tr(AB) = Σ A_ij B_ji, det(AB) = det A · det B
    inv_blob = np.linalg.inv(sig_blob)[mm]
    tr = np.einsum("sij,sji->s", inv_blob, sig_pred)
    det_blob = sig_blob[:, 0, 0] * sig_blob[:, 1, 1] - sig_blob[:, 0, 1] * sig_blob[:, 1, 0]
    dt = np.linalg.det(sig_pred) * (1.0 / det_blob[mm]) if len(mm) else np.zeros(0)
    disc = np.sqrt(np.maximum(tr * tr / 4 - dt, 0.0))
    lam_hi, lam_lo = tr / 2 + disc, tr / 2 - disc
    shrink = np.where([b.pair for b in blobs], max(shrink_max, PAIR_SHRINK_MAX), shrink_max)
    size_ok = (lam_hi < shrink[mm]) & (lam_lo > 1 / HOLE_SHAPE_MAX)
    matched = np.full(d.shape, np.inf)
    matched[kk[size_ok], jj[size_ok], mm[size_ok]] = d[kk[size_ok], jj[size_ok], mm[size_ok]]
    nearest = np.argmin(matched, axis=2)  # (K, n)
    has = np.isfinite(np.take_along_axis(matched, nearest[..., None], axis=2)[..., 0])
    assign_all = np.where(has, nearest, -1)
    # Only the assignments with the most matched holes compete (see _choose).
    n_has = has.sum(axis=1)
    if n_has.max() < 3:
        return [], blobs
    assign_all = assign_all[n_has == n_has.max()]
    # the distinct rows in lexicographic order (np.unique(axis=0)'s), via one integer per row
    # (digits assignment + 1 in base m + 1) where that fits in 63 bits
    if n * math.log2(m + 1) < 62:
        code = (assign_all + 1) @ ((m + 1) ** np.arange(n - 1, -1, -1, dtype=np.int64))
        rows = assign_all[np.unique(code, return_index=True)[1]]
    else:
        rows = np.unique(assign_all, axis=0)
    results: dict[tuple, _Match] = {}
    for row in rows:
        assign = tuple(int(v) for v in row)
        used = [a for a in assign if a >= 0]
        if len(set(used)) != len(used):
            continue
        idx = [j for j in range(n) if assign[j] >= 0]
        src = model[idx]
        dst = centers[[assign[j] for j in idx]]
        aff = _fit_affine(src, dst)
        if np.linalg.det(aff[:, :2]) >= 0:
            continue
        results[assign] = _Match(assign, len(idx), _affine_error_mm(aff, src, dst), aff)
    return sorted(results.values(), key=lambda r: (-r.n_matched, r.error_mm)), blobs


# ============================================================================================
def _rim_support(contours: list, affine: np.ndarray, radius: float) -> float:
    """Largest fraction of a region outline lying on the rim an assignment predicts.

    Several binarisations give several outlines of the same face (with or without the side
    wall, the wrist or a touching object); the best of them is the evidence. The affinity
    ignores perspective, hence the tolerance of 1.5 px + 3 % of the semi-major axis.
    """
    return _ellipse_support(contours, _outer_from_homography(
        np.vstack([affine, [0.0, 0.0, 1.0]]), radius))


def _ellipse_support(contours: list, ell: tuple | None) -> float:
    """:func:`_rim_support` of a predicted rim ellipse ``ell`` (px; None: 0)."""
    if ell is None or not contours:
        return 0.0
    tol = 1.5 + 0.03 * ell[2]
    return float(max(np.mean(np.abs(_sampson_px(ell, c)) < tol) for c in contours))


def _choose(matches: list, contours: list, flange: FlangeModel, spacing: float):
    """Best assignment of one region, and a rival that fits about as well (or None).

    Among the assignments with the most matched holes, those whose residual is close to the
    smallest one compete; the rim then decides: the assignment whose affinity puts the face rim
    on the region's contour wins. A rival within 0.25 of its rim support makes it ambiguous
    (with three holes the affinity fits exactly, so only the rim can tell them apart).

    Returns
    -------
    best : _Match
    rival : _Match or None
    support : tuple (best support, rival support or nan, error of the best different
        assignment with as many holes (mm) or inf)
    """
    top_n = matches[0].n_matched
    same = [m for m in matches if m.n_matched == top_n]
    e0 = same[0].error_mm
    close = [m for m in same if m.error_mm < max(3.0 * e0, e0 + 0.05 * spacing)]
    if len(close) == 1:
        runner_err = same[1].error_mm if len(same) > 1 else math.inf
        s_best = _rim_support(contours, close[0].affine, flange.outer_radius)
        return close[0], None, (s_best, math.nan, runner_err)
    sup = [_rim_support(contours, m.affine, flange.outer_radius) for m in close]
    order = np.argsort(sup)[::-1]
    best, second = close[order[0]], close[order[1]]
    s_best, s_second = sup[order[0]], sup[order[1]]
    if s_second >= s_best - 0.25:
        return best, second, (s_best, s_second, second.error_mm)
    others = [m.error_mm for m in same if m is not best]
    return best, None, (s_best, s_second, min(others) if others else math.inf)


def _plane_pose_fit(match: _Match, blobs: list, flange: FlangeModel, camera: CameraModel):
    """An assignment's hole centres fitted by the pose of the face plane through the camera
    model (IPPE + Levenberg–Marquardt on the undistorted blob centres): the RMS distance (mm) in
    the flange plane between the model holes and the blob centres' rays, and the rim ellipse
    (px) that pose predicts; None if there is no such pose facing the camera.  (A blob's centre
    is not quite the image of its hole's centre, by < 0.1 px for these hole sizes.)"""
    holes = flange.holes
    idx = [j for j in range(len(holes)) if match.assignment[j] >= 0]
    if len(idx) < 4:
        return None
    obj = np.array([[holes[j].x, holes[j].y, 0.0] for j in idx])
    xn = camera.undistort(np.array([blobs[match.assignment[j]].center for j in idx]))
    if not np.all(np.isfinite(xn)):
        return None
    img = xn.reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, np.eye(3), None, rvec, tvec)
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3)
    normal = R[:, 2]
    # in front of the camera, and the face (not its back) towards it
    if not (t[2] > 0 and normal @ t < 0):
        return None
    rays = np.column_stack([xn, np.ones(len(xn))])
    along = rays @ normal
    if np.any(along >= 0):
        return None
    on_plane = rays * ((normal @ t) / along)[:, None]
    local = (on_plane - t) @ R
    error_mm = float(np.sqrt(np.mean(np.sum((local[:, :2] - obj[:, :2]) ** 2, axis=1))))
    theta = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
    rim = np.column_stack([flange.outer_radius * np.cos(theta),
                           flange.outer_radius * np.sin(theta), np.zeros(theta.size)])
    rim_px = camera.project(rim @ R.T + t)
    if not np.all(np.isfinite(rim_px)):
        return None
    # every model hole's predicted centre (px) and the smallest and largest px per mm there
    # (singular values of the plane-to-image Jacobian), for the re-matching
    centres = np.array([[hh.x, hh.y, 0.0] for hh in holes])
    holes_px = camera.project(centres @ R.T + t)
    jac = np.stack([camera.project((centres + [[1.0, 0.0, 0.0]]) @ R.T + t) - holes_px,
                    camera.project((centres + [[0.0, 1.0, 0.0]]) @ R.T + t) - holes_px], axis=2)
    scales = np.linalg.svd(jac, compute_uv=False)  # (n, 2), largest first
    return (error_mm, _from_cv_box(cv2.fitEllipse(rim_px.astype(np.float32))), holes_px,
            scales)


def _extend_by_pose(match: _Match, blobs: list, flange: FlangeModel, camera: CameraModel,
                    spacing: float):
    """:func:`_plane_pose_fit` of an assignment, with each missing hole added when an unused
    blob lies where the pose puts it (within 0.05 × the smallest hole spacing: the pose,
    unlike an affinity, predicts to a fraction of a mm) and has its size (semi-axes within
    1.5× of the hole's predicted image), and the pose fitted again: ``(match, error_mm, rim
    ellipse)`` or None."""
    fit = _plane_pose_fit(match, blobs, flange, camera)
    if fit is None:
        return None
    assign = list(match.assignment)
    centers = np.array([b.center for b in blobs])
    _, _, holes_px, scales = fit
    for j, hole in enumerate(flange.holes):
        if assign[j] >= 0:
            continue
        d = np.hypot(*(centers - holes_px[j]).T)
        d[[a for a in assign if a >= 0]] = np.inf
        k = int(np.argmin(d))
        a_px, b_px = blobs[k].ellipse[2], blobs[k].ellipse[3]
        a_pred, b_pred = hole.radius * scales[j, 0], hole.radius * scales[j, 1]
        if (d[k] < 0.05 * spacing * scales[j, 1] and 1 / 1.5 < a_px / a_pred < 1.5
                and 1 / 1.5 < b_px / b_pred < 1.5):
            assign[j] = k
    if tuple(assign) != match.assignment:
        idx = [j for j in range(len(assign)) if assign[j] >= 0]
        model = np.array([[flange.holes[j].x, flange.holes[j].y] for j in idx])
        affine = _fit_affine(model, centers[[assign[j] for j in idx]])
        grown = _Match(tuple(assign), len(idx), match.error_mm, affine)
        fit_grown = _plane_pose_fit(grown, blobs, flange, camera)
        if fit_grown is not None and fit_grown[0] < 0.05 * spacing:
            match, fit = grown, fit_grown
    return match, fit[0], fit[1]


def _resolve_by_perspective(matches: list, blobs: list, contours: list, flange: FlangeModel,
                            camera: CameraModel, spacing: float):
    """The assignment among those with the most holes that the face plane's pose (not an
    affinity) fits clearly best, with its rim support — or None when perspective does not
    decide either.  Returns ``(match, (support, nan, runner-up error mm))``."""
    top_n = matches[0].n_matched
    scored = {}
    for m in [m for m in matches if m.n_matched == top_n]:
        fit = _extend_by_pose(m, blobs, flange, camera, spacing)
        if fit is not None:
            grown, err_mm, rim_ell = fit
            if grown.assignment not in scored or err_mm < scored[grown.assignment][0]:
                scored[grown.assignment] = (err_mm, grown, rim_ell)
    if not scored:
        return None
    ranked = sorted(scored.values(), key=lambda item: item[0])
    err, best, rim = ranked[0]
    runner_err = ranked[1][0] if len(ranked) > 1 else math.inf
    # the same margins as _choose's, on the perspective residuals
    if not (err < 0.05 * spacing and runner_err > max(3.0 * err, err + 0.05 * spacing)):
        return None
    support = _ellipse_support(contours, rim)
    if not support >= 0.2:
        return None
    return replace(best, error_mm=err), (support, math.nan, runner_err)


def _homography(model_xy: np.ndarray, img_xy: np.ndarray, affine: np.ndarray) -> np.ndarray:
    if len(model_xy) >= 4:
        H, _ = cv2.findHomography(model_xy.astype(np.float64), img_xy.astype(np.float64), 0)
        if H is not None and np.all(np.isfinite(H)):
            return H / H[2, 2]
    return np.vstack([affine, [0.0, 0.0, 1.0]])


def _outer_from_homography(H: np.ndarray, radius: float) -> tuple | None:
    C_model = np.diag([1.0, 1.0, -radius ** 2])
    Hinv = np.linalg.inv(H)
    return ellipse_of_conic(Hinv.T @ C_model @ Hinv)


def _refine_outer(gray: np.ndarray | EdgeField, predicted: tuple, reach_px: float,
                  passes: int = 1) -> tuple[tuple, np.ndarray, float]:
    """Rim ellipse from sub-pixel edges searched within ``±reach_px`` of the predicted ellipse.

    Either polarity is accepted (the side wall may be brighter or darker than the face) and the
    edge nearest the prediction wins even when weaker (``strong_fraction`` 0.15): beside the
    face's rim the side wall's silhouette is often the stronger edge. Where no consistent edge
    is found (a side wall thinner than the blur merges both edges) the prediction itself stands
    in, so a missing arc cannot let the fit drift. With ``passes`` > 1 the search is repeated
    around the new ellipse (for a rough start); a good start uses one pass, since repeating
    would let a merged side-wall edge walk the rim outwards.
    """
    ell = predicted
    rim = np.empty((0, 2))
    for _ in range(passes):
        pts, normals, kappa = ellipse_samples(ell, spacing_px=1.5, min_count=64)
        found, strength = subpixel_edges(gray, pts, normals, -reach_px, reach_px, polarity=0,
                                         strong_fraction=0.15, curvature_px=kappa)
        ok = np.isfinite(found).all(axis=1)
        if ok.sum() < 0.3 * len(pts):
            raise DetectionError(f"the flange rim was not found around its predicted ellipse "
                                 f"({int(ok.sum())} of {len(pts)} edge points).")
        ok &= strength > 0.1 * _median(strength[ok])
        _, inl = fit_ellipse_robust(found[ok])
        good = ok.copy()
        good[ok] = inl
        if good.sum() < 0.3 * len(pts):
            raise DetectionError(f"the flange rim edge is broken: {int(good.sum())} of "
                                 f"{len(pts)} edge points agree on an ellipse.")
        new = fit_ellipse_robust(np.where(good[:, None], found, pts))[0]
        rim = found[good]
        # Arcs where the search found no consistent edge kept the previous ellipse; search
        # again around the new one (it moved towards the edges found elsewhere).
        moved = np.abs(_sampson_px(new, ellipse_points(ell, 90))).max()
        ell = new
        if good.mean() > 0.95 or moved < 0.3:
            break
    return ell, rim, float(good.mean())


def _refine_holes(gray: np.ndarray | EdgeField, blobs: dict) -> tuple[dict, dict]:
    """Hole ellipses from sub-pixel edges around their blobs (face bright outside, hole dark).

    Normals point into each hole (bright to dark, polarity +1) and the search stays within
    ±(1 px + 15 % of the short axis) of the blob's ellipse, so the visible inner wall's lower
    edge (inside the opening) is not taken; all holes go through one :func:`subpixel_edges`
    call. A hole falls back to its blob's threshold contour when fewer than 60 % of its samples
    agree on an ellipse (a partly covered hole).

    Returns
    -------
    ellipses, points : dict of str to ellipse tuple / ndarray (N, 2)
    """
    names = list(blobs)
    parts = [ellipse_samples(blobs[n].ellipse, spacing_px=1.0, min_count=32) for n in names]
    reach = np.concatenate([np.full(len(p[0]), 1.0 + 0.15 * blobs[n].ellipse[3])
                            for n, p in zip(names, parts)])
    pts = np.vstack([p[0] for p in parts])
    normals = np.vstack([p[1] for p in parts])
    kappa = np.concatenate([p[2] for p in parts])
    found, strength = subpixel_edges(gray, pts, -normals, -reach, reach, polarity=1,
                                     curvature_px=-kappa)
    ellipses, points = {}, {}
    start = 0
    for n, p in zip(names, parts):
        blob = blobs[n]
        a, b = blob.ellipse[2], blob.ellipse[3]
        f, st = found[start:start + len(p[0])], strength[start:start + len(p[0])]
        start += len(p[0])
        ellipses[n], points[n] = blob.ellipse, blob.contour
        ok = np.isfinite(f).all(axis=1)
        if ok.sum() < 0.6 * len(f):
            continue
        ok &= st > 0.3 * _median(st[ok])
        if ok.sum() < 0.6 * len(f):
            continue
        ell, inl = fit_ellipse_robust(f[ok], min_sigma_px=0.15)
        if (inl.sum() >= 0.6 * len(f) and abs(ell[2] - a) < 0.25 * a + 1.0
                and abs(ell[3] - b) < 0.25 * b + 1.0):
            ellipses[n], points[n] = ell, f[ok][inl]
    return ellipses, points


def detect_flange(image, camera: CameraModel, flange: FlangeModel, *,
                  border_margin_px: float = BORDER_MARGIN_PX) -> Detection:
    """Find the flange face, its holes and their names in one image.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3)
        Grey or BGR, uint8 or uint16 (or float on a 0–255 scale).
    camera : CameraModel
        Used for the image size check.
    flange : FlangeModel
        Outer diameter and hole layout (any layout with one pin and ≥ 2 bolts).
    border_margin_px : float
        The rim must stay at least this far from the image border.

    Returns
    -------
    Detection

    Raises
    ------
    DetectionError
        No flange; the flange cut by the image border; the pin hole or fewer than two bolt holes
        found; or a hole pattern that does not match the model unambiguously.

    Convention
    ----------
    Pixel coordinates with the centre of the top-left pixel at (0, 0); ellipses as in the
    module docstring.
    """
    gray = to_gray(image)
    camera.check_image_size(gray.shape, "image")
    return _detect_gray(gray, flange, border_margin_px, source=image, camera=camera)


def _outlines_around(candidates: list, blobs: list) -> list:
    """The outlines of every region (any binarisation) around these blobs (whose bounding box
    holds their mean centre): the rim evidence."""
    blob_center = np.mean([b.center for b in blobs], axis=0)
    return [c.contour for c in candidates
            if c.bbox[0] <= blob_center[0] <= c.bbox[0] + c.bbox[2]
            and c.bbox[1] <= blob_center[1] <= c.bbox[1] + c.bbox[3]]


def _detect_gray(gray: np.ndarray, flange: FlangeModel, border_margin_px: float,
                 source=None, camera: CameraModel | None = None) -> Detection:
    """:func:`detect_flange` on an already converted and size-checked grey image.

    ``source``: the image ``gray`` was converted from (:func:`to_gray`), optional. A 2-D uint8
    one (``gray`` is then its float64 copy) serves the coarse stages, which read its bytes
    instead of the float64 image (the same values, an eighth of the memory traffic); any other
    is ignored. ``camera``: for the perspective check of an assignment the affinities cannot
    decide (without it such an image is refused as before).
    """
    if not (isinstance(source, np.ndarray) and source.dtype == np.uint8
            and source.shape == gray.shape and min(gray.shape) >= 2):
        source = None
    holes = flange.holes
    spacing = float(min(math.hypot(a.x - b.x, a.y - b.y)
                        for a, b in itertools.combinations(holes, 2)))
    candidates = _candidates(gray, flange, source)
    regions: list = []  # every region found, for the fallback families
    best, seen, cut_hint = _scan(candidates, None, flange, spacing, regions)
    coarse = CoarseRegions(regions, candidates)
    try:
        det = _finish(gray, flange, camera, border_margin_px, spacing, best, seen, cut_hint)
        return replace(det, coarse_regions=coarse)
    except _Ambiguous:
        raise
    except DetectionError as exc:
        first_error = exc
    # The dark blobs at one Otsu level did not give a flange. A hole whose inner wall is lit
    # can be only partly darker than the face, split into its two dark ends, or brighter than
    # the face: the regions are searched again, one blob family at a time (a pattern must
    # match within one), smallest first: a region holding a much smaller one that holds
    # hole-like blobs is skipped (see _scan)
    regions = coarse.all()
    holding = [c.bbox for c in regions if len(c.blobs) >= 3]
    for family in _FAMILIES:
        best, seen, cut_hint = _scan(regions, family, flange, spacing, evidence=regions,
                                     holding=holding)
        if best is None:
            continue
        try:
            det = _finish(gray, flange, camera, border_margin_px, spacing, best, regions,
                          cut_hint, min_support=FALLBACK_MIN_RIM_SUPPORT)
        except _Ambiguous:
            raise
        except DetectionError as exc:
            logger.debug("fallback blob family %r: %s", family, exc)
            continue
        logger.debug("flange found with the fallback blob family %r (first pass: %s)", family,
                     first_error)
        return replace(det, coarse_regions=coarse)
    # No blob family found the holes: last, the rim first and the hole pattern's spin from the
    # image's edges (holes lit to within a few noise σ of the face; see rim_first)
    if camera is not None:
        try:
            det = rim_first.detect_by_rim(gray, flange, camera, regions, border_margin_px,
                                          spacing)
        except DetectionError as exc:
            logger.debug("rim-first detection: %s", exc)
        else:
            logger.debug("flange found rim first (first pass: %s)", first_error)
            return det
    raise first_error


def detect_rim_first(gray: np.ndarray, flange: FlangeModel, camera: CameraModel,
                     border_margin_px: float = BORDER_MARGIN_PX, source=None,
                     regions=None) -> Detection:
    """The rim-first detection (:mod:`flangecal.vision.rim_first`) of an image whatever the
    blob families find: the pose stage's second opinion when the blobs' detection gave a pose
    whose holes disagree with their edges (a lit inner wall leaves each hole a crescent whose
    blob puts the pattern's spin degrees off). ``gray``, ``source`` as for
    :func:`_detect_gray`; ``regions``: the coarse stage's regions of that image
    (``Detection.coarse_regions``, a :class:`CoarseRegions`), found again when None. Raises
    DetectionError when no rim candidate's hole pattern is accepted."""
    holes = flange.holes
    spacing = float(min(math.hypot(a.x - b.x, a.y - b.y)
                        for a, b in itertools.combinations(holes, 2)))
    if isinstance(regions, CoarseRegions):
        regions = regions.all()
    elif regions is None:
        if not (isinstance(source, np.ndarray) and source.dtype == np.uint8
                and source.shape == gray.shape and min(gray.shape) >= 2):
            source = None
        candidates = _candidates(gray, flange, source)
        found: list = []
        _scan(candidates, None, flange, spacing, found)
        regions = CoarseRegions(found, candidates).all()
    return rim_first.detect_by_rim(gray, flange, camera, list(regions), border_margin_px,
                                   spacing)


def _box_inside(inner: tuple, outer: tuple) -> bool:
    """Whether the box ``inner`` (x, y, w, h) lies within ``outer``."""
    return (outer[0] <= inner[0] and outer[1] <= inner[1]
            and inner[0] + inner[2] <= outer[0] + outer[2]
            and inner[1] + inner[3] <= outer[1] + outer[3])


class _Ambiguous(DetectionError):
    """A hole pattern that fits the image in two ways: a refusal no other blob family may
    overturn."""


def _scan(candidates, family: str | None, flange: FlangeModel, spacing: float,
          regions: list | None = None, evidence: list | None = None,
          holding: list | None = None):
    """The best hole assignment over the candidate regions: ``(best, seen, cut_hint)``.

    ``family`` None: the regions' first-pass blobs (a region counts with ≥ 3 of them, or one
    touching the border); otherwise that fallback family's blobs of every region but one that
    holds (bounding box) a region of under a quarter of its box area with ≥ 3 blobs (of the
    first pass or any family so far: ``holding``, the boxes, extended here): the face joined
    with the background, the wrist or a bright surround, which adds nothing but most of the
    fallback's time (its morphology kernels grow with it). The scan
    stops at a region matching every hole tightly, with no rival, whose rim the outlines of
    ``evidence`` (default: the regions seen so far) support. ``regions``: a list collecting
    every region taken from ``candidates``. ``best`` is None or ``(key, region, matches,
    blobs)``; ``seen`` the regions counted.
    """
    holes = flange.holes
    best = None
    cut_hint = False
    seen = []
    holding = [] if holding is None else holding
    matched: list = []  # fallback: the blob centres of the regions matched so far
    for cand in candidates:
        if regions is not None:
            regions.append(cand)
        if family is None:
            if not (len(cand.blobs) >= 3 or (cand.blobs and cand.touches_border)):
                continue
            blobs_c = cand.blobs
        else:
            area = cand.bbox[2] * cand.bbox[3]
            if any(4 * b[2] * b[3] < area and _box_inside(b, cand.bbox) for b in holding):
                continue
            blobs_c = cand.blobs_of(family)
            if len(blobs_c) >= 3:
                holding.append(cand.bbox)
        seen.append(cand)
        if len(blobs_c) < 3:
            matches, blobs = [], []
        elif family is None:
            matches, blobs = _match_pattern(blobs_c, flange)
        else:
            # The regions of several binarisations often hold the same blobs (to a pixel or
            # two): a region whose blobs all lie where an earlier region's did adds nothing.
            centers_c = np.array([b.center for b in blobs_c])
            if any(np.all(np.min(np.linalg.norm(centers_c[:, None] - prev[None], axis=2),
                                 axis=1) < 1.5) for prev in matched if len(prev) <= 14):
                continue
            matched.append(centers_c)
            matches, blobs = _match_pattern(blobs_c, flange,
                                            shrink_max=_FAMILY_SHRINK_MAX[family])
            if matches and matches[0].n_matched < FALLBACK_MIN_HOLES:
                matches = []
        if not matches:
            cut_hint |= cand.touches_border
            continue
        top = matches[0]
        key = (top.n_matched, -top.error_mm)
        if best is None or key > best[0]:
            best = (key, cand, matches, blobs)
        # Every hole matched, tightly and with no rival: no other region can do better — once
        # the outlines seen so far support its rim (a region joining the face with part of the
        # background, as a global threshold on a background ramp gives, does not: the regions
        # of the other binarisations then supply the face's outline).
        if (top.n_matched == len(holes) and top.error_mm < 0.05 * spacing
                and (len(matches) == 1 or matches[1].n_matched < top.n_matched
                     or matches[1].error_mm > max(3.0 * top.error_mm,
                                                  top.error_mm + 0.05 * spacing))
                and _rim_support(_outlines_around(seen if evidence is None else evidence,
                                                  blobs), top.affine,
                                 flange.outer_radius)
                >= (0.2 if family is None else FALLBACK_MIN_RIM_SUPPORT)):
            break
    return best, seen, cut_hint


def _finish(gray: np.ndarray, flange: FlangeModel, camera: CameraModel | None,
            border_margin_px: float, spacing: float, best, seen: list,
            cut_hint: bool, min_support: float = 0.0) -> Detection:
    """The detection from the best assignment of :func:`_scan`: the checks that may refuse it
    (ambiguity as :class:`_Ambiguous`), sub-pixel holes and rim. ``min_support``: a least rim
    support on top of the usual 0.2 (0.5 with three holes)."""
    h, w = gray.shape
    holes = flange.holes
    n_pins_bolts = f"{len(holes)} holes"
    if best is None:
        if cut_hint:
            raise DetectionError("no complete flange found: the only region holding hole-like "
                                 "blobs touches the image border (flange cut by the border?).")
        raise DetectionError(f"no flange found in the image: no bright region holds dark blobs "
                             f"matching the {n_pins_bolts} of flange '{flange.name}'.")
    _, _cand, matches, blobs = best
    outlines = _outlines_around(seen, blobs)
    top, runner, support = _choose(matches, outlines, flange, spacing)
    # An affinity ignores perspective: a large face seen close up and steeply can leave the
    # right assignment no better than a wrong one, or its predicted rim off the outline.  Before
    # refusing, the candidates are scored again with the plane's pose through the camera model.
    if (camera is not None and top.n_matched >= 4
            and (runner is not None or not support[0] >= 0.2)):
        resolved = _resolve_by_perspective(matches, blobs, outlines, flange, camera, spacing)
        if resolved is not None:
            top, support = resolved
            runner = None
    if top.error_mm > 0.15 * spacing:
        raise DetectionError(f"the dark blobs on the flange match its hole pattern poorly "
                             f"(RMS {top.error_mm:.2f} mm in the flange plane).")
    runner_err = runner.error_mm if runner is not None else math.inf
    # With three holes the affinity fits them exactly, so the rim must confirm it, and no
    # unexplained hole-like blob may sit on the face: a decoy with dark dots is not a flange.
    need = max(0.5 if top.n_matched == 3 else 0.2, min_support)
    ambiguous = (f"the hole pattern is ambiguous: two assignments of the {top.n_matched} holes "
                 f"found on flange '{flange.name}' fit the image (RMS {top.error_mm:.2f} mm and "
                 f"{runner_err:.2f} mm, rim support {support[0]:.0%} and {support[1]:.0%}); the "
                 f"pin cannot be told from the bolts.")
    pin_j = next(j for j, hh in enumerate(holes) if hh.role == "pin")
    pin_missing = top.assignment[pin_j] < 0 and (runner is None or runner.assignment[pin_j] < 0)
    pin_message = (f"the pin hole '{holes[pin_j].name}' of flange '{flange.name}' was not found "
                   f"(hidden or covered?); {top.n_matched} other holes were found, but only the "
                   f"pin fixes the flange's x axis.")
    # with ≥ 4 holes a rival that fits as well is the reason, whatever the rim (a symmetric
    # layout seen so close that the affinities' rims miss the outline)
    if runner is not None and top.n_matched >= 4:
        if pin_missing:
            raise DetectionError(pin_message)
        raise _Ambiguous(ambiguous)
    unsupported = None
    if not support[0] >= need:
        unsupported = (f"the {top.n_matched} dark blobs matching the hole pattern of flange "
                       f"'{flange.name}' are not surrounded by its rim (only {support[0]:.0%} "
                       f"of the region's outline lies on the predicted rim).")
        # With four or more holes the region's outline is not the only witness: a face that
        # merges with a wrist or a side wall as bright (one region, its outline theirs) still
        # shows its rim as an edge where the holes' homography puts it (checked below).  Not
        # for a fallback family, whose weaker hole evidence the outline must confirm
        # (FALLBACK_MIN_RIM_SUPPORT).
        if top.n_matched < 4 or min_support > 0:
            raise DetectionError(unsupported)
    if pin_missing:
        # an unconfirmed rim is the first thing wrong with dark dots that only look alike
        raise DetectionError(unsupported or pin_message)
    if runner is not None:
        raise _Ambiguous(ambiguous)
    if top.n_matched == 3 and len(blobs) > 3:
        rim = _outer_from_homography(np.vstack([top.affine, [0, 0, 1]]), flange.outer_radius)
        used = set(top.assignment)
        extra = [b for k, b in enumerate(blobs) if k not in used
                 and rim is not None and _sampson_px(rim, b.center[None])[0] < 0]
        if extra:
            raise DetectionError(f"only 3 holes of flange '{flange.name}' match and "
                                 f"{len(extra)} other hole-like blob(s) lie on the face: the "
                                 f"pattern does not match the flange model.")
    found = {hh.name: blobs[top.assignment[j]] for j, hh in enumerate(holes)
             if top.assignment[j] >= 0}
    missing = tuple(hh.name for j, hh in enumerate(holes) if top.assignment[j] < 0)
    pin = flange.pin.name
    if pin not in found:
        raise DetectionError(unsupported or (
            f"the pin hole '{pin}' of flange '{flange.name}' was not found (hidden or "
            f"covered?); its position fixes the flange's x axis."))
    n_bolts = sum(1 for hh in flange.bolts if hh.name in found)
    if n_bolts < 2:
        raise DetectionError(f"only {n_bolts} bolt hole(s) of flange '{flange.name}' found, "
                             f"expected at least 2.")
    # One gradient of the flange's neighbourhood serves every sub-pixel search below (and the
    # pose stages after detection): the affinity's rim, grown for its perspective error (up to
    # ~8 % of the size) plus the rim search reach, side-wall bands and search windows.
    edge_field = _flange_edge_field(gray, top.affine, flange.outer_radius)
    try:
        # sub-pixel hole ellipses first: their centres give the model→image homography
        hole_ellipses, hole_points = _refine_holes(edge_field, found)
        idx = [j for j, hh in enumerate(holes) if hh.name in found]
        model_xy = np.array([[holes[j].x, holes[j].y] for j in idx])
        img_xy = np.array([hole_ellipses[holes[j].name][:2] for j in idx])
        H = _homography(model_xy, img_xy, top.affine)
        predicted = _outer_from_homography(H, flange.outer_radius)
        if predicted is None:
            predicted = _outer_from_homography(np.vstack([top.affine, [0, 0, 1]]),
                                               flange.outer_radius)
        if predicted is None:
            raise DetectionError("the hole pattern implies no valid rim ellipse.")
        _check_border(predicted, w, h, border_margin_px + 2.0)
    except DetectionError:
        if unsupported is not None:  # the rim the outline does not confirm comes first
            raise DetectionError(unsupported) from None
        raise
    # With ≥ 4 holes the homography of the sub-pixel hole centres predicts the rim to ~0.5 px
    # (search ±1.5 px, which also keeps a side-wall silhouette out); an affinity (3 holes) ignores
    # perspective, which can shift the rim by up to ~8 % of its size at close range and strong
    # tilt. Then the region outlines near the predicted rim are fitted first (a face outline
    # follows the rim wherever no side wall or object touches it), and the edge search starts
    # from that ellipse.
    # A hole whose inner wall is lit shows only part of itself dark, and that part's centre lies
    # off the hole's (up to ~0.5 × its short axis, the same way for every hole): the
    # homography then misses the rim by more than the ±1.5 px window, and the rim is searched
    # as for three holes instead.
    if len(idx) >= 4:
        try:
            outer, rim_points, rim_share = _refine_outer(edge_field, predicted, 1.5)
        except DetectionError as exc:
            if unsupported is not None:
                raise DetectionError(unsupported) from None
            reach = 1.5 + 0.6 * max(hole_ellipses[holes[j].name][2] for j in idx)
            shifted = _shift_to_edges(edge_field, predicted, reach)
            if shifted is None:
                raise exc
            logger.debug("rim not found within 1.5 px of the hole homography's (%s); shifted by "
                         "%.1f, %.1f px to the edges", exc, shifted[0] - predicted[0],
                         shifted[1] - predicted[1])
            outer, rim_points, rim_share = _refine_outer(edge_field, shifted, 1.5)
        if unsupported is not None:
            contrast = _rim_edge_sigmas(edge_field, gray, outer)
            if not (rim_share >= RIM_EDGE_CONFIRM_SHARE
                    and contrast >= RIM_EDGE_CONFIRM_SIGMAS):
                raise DetectionError(unsupported)
            logger.debug("%s; the rim's edge confirms it (%.0f%% of its samples within 1.5 px "
                         "of the holes' homography, %.0f× the noise)", unsupported,
                         100 * rim_share, contrast)
    else:
        outer, rim_points = _refine_outer_wide(edge_field, predicted, outlines)
    _check_border(outer, w, h, border_margin_px)
    contour_points = {"outer": rim_points, **hole_points}
    return Detection(outer=outer, holes=hole_ellipses, missing=missing,
                     contour_points=contour_points, gray=gray, model2image=H,
                     assignment_error_mm=float(top.error_mm), runner_up_error_mm=float(support[2]),
                     rim_support=float(support[0]), edge_field=edge_field)


def edge_strength_sigmas(edge_src, gray: np.ndarray, points_px, normals_px,
                         filter_sigma_px: float) -> float:
    """Median |∇I·n| at ``points_px`` across ``normals_px`` (a Gaussian-derivative filter of
    ``filter_sigma_px``, from ``edge_src``: an EdgeField or the grey image) in units of the
    pixel noise's 1σ after that filter: :func:`_noise_sigma` over the points' bounding box
    (+8 px) × the filter's noise gain sqrt(Σg'² Σg²) = 1 / (sqrt(8π) s²)."""
    pts = np.asarray(points_px, dtype=np.float64)
    strength = float(np.median(np.abs(directional_derivative(edge_src, pts, normals_px,
                                                             filter_sigma_px))))
    lo = np.floor(pts.min(axis=0)).astype(int) - 8
    hi = np.ceil(pts.max(axis=0)).astype(int) + 9
    h, w = gray.shape
    crop = gray[max(0, lo[1]):min(h, hi[1]), max(0, lo[0]):min(w, hi[0])]
    noise = max(_noise_sigma(crop), 0.25)  # an 8-bit image's quantisation at least
    gain = 1.0 / (math.sqrt(8.0 * math.pi) * filter_sigma_px ** 2)
    return strength / (noise * gain)


def _rim_edge_sigmas(edge_field: EdgeField, gray: np.ndarray, ellipse: tuple) -> float:
    """:func:`edge_strength_sigmas` along ``ellipse`` at the edge field's own filter."""
    pts, normals, _ = ellipse_samples(ellipse, spacing_px=1.5, min_count=64)
    return edge_strength_sigmas(edge_field, gray, pts, normals, edge_field.sigma)


def _shift_to_edges(edge_field: EdgeField, predicted: tuple, reach_px: float,
                    tol_px: float = 0.75) -> tuple | None:
    """The predicted rim ellipse translated onto the image's edges: the translation (px,
    within ``reach_px``) that most edge points found along the rim's normals (either polarity,
    ±``reach_px``) agree with to ``tol_px``, refined by least squares on them; None when fewer
    than half of the samples agree.

    Only a translation is fitted: the hole centres behind the prediction are all biased the
    same way when lit inner walls leave only part of each hole dark, which moves the predicted
    rim (the shape is right). Agreement all round the rim decides, so a side wall's silhouette,
    beside one arc only, cannot pull it.
    """
    pts, normals, kappa = ellipse_samples(predicted, spacing_px=1.5, min_count=64)
    found, _ = subpixel_edges(edge_field, pts, normals, -reach_px, reach_px, polarity=0,
                              strong_fraction=0.15, curvature_px=kappa)
    ok = np.isfinite(found).all(axis=1)
    if ok.sum() < 0.5 * len(pts):
        return None
    nrm = normals[ok] / np.linalg.norm(normals[ok], axis=1)[:, None]
    t = np.sum((found[ok] - pts[ok]) * nrm, axis=1)
    grid = np.arange(-reach_px, reach_px + 0.25, 0.5)
    gx, gy = np.meshgrid(grid, grid)
    d = np.column_stack([gx.ravel(), gy.ravel()])  # (G, 2) candidate translations
    votes = (np.abs(t[None, :] - d @ nrm.T) < tol_px).sum(axis=1)
    best = d[int(np.argmax(votes))]
    for _ in range(3):
        inl = np.abs(t - nrm @ best) < tol_px
        if inl.sum() < 0.5 * len(pts):
            return None
        best = np.linalg.lstsq(nrm[inl], t[inl], rcond=None)[0]
    return (predicted[0] + float(best[0]), predicted[1] + float(best[1])) + tuple(predicted[2:])


def _refine_outer_wide(edge_field: EdgeField, predicted: tuple, outlines: list
                       ) -> tuple[tuple, np.ndarray]:
    """Rim ellipse from a rough prediction (an affinity's, up to ~8 % of its size off): the
    edge search from the prediction (±max(4 px, 6 %)) and from the region outline's arc near it
    (±4 px), three passes each; the start whose search explains most of the rim wins."""
    starts = [(predicted, max(4.0, 0.06 * predicted[2]))]
    tol = 2.0 + 0.1 * predicted[2]
    near = [c[np.abs(_sampson_px(predicted, c)) < tol] for c in outlines]
    near = [c for c in near if len(c) >= 20]
    if near:
        ell_a, inl_a = fit_ellipse_robust(max(near, key=len), min_sigma_px=0.7)
        if inl_a.sum() >= 20 and abs(ell_a[2] - predicted[2]) < 0.15 * predicted[2]:
            starts.append((ell_a, 4.0))
    tries = []
    last_error = DetectionError("the flange rim was not found around its predicted ellipse.")
    for start, reach in starts:
        try:
            tries.append(_refine_outer(edge_field, start, reach, passes=3))
        except DetectionError as exc:
            last_error = exc
    if not tries:
        raise last_error
    # the start whose edge search explains most of the rim wins
    outer, rim_points, _ = max(tries, key=lambda t: t[2])
    return outer, rim_points


def _flange_edge_field(gray: np.ndarray, affine: np.ndarray, outer_radius: float) -> EdgeField:
    """:class:`EdgeField` of ``gray`` over the rim the hole affinity predicts, grown by 12 % of
    its major semi-axis + 16 px (the whole image if the affinity implies no ellipse)."""
    rim = _outer_from_homography(np.vstack([affine, [0.0, 0.0, 1.0]]), outer_radius)
    if rim is None or not np.all(np.isfinite(rim)):
        return EdgeField(gray)
    pts = ellipse_points(rim, 180)
    grow = 0.12 * rim[2] + 16.0
    lo = np.floor(pts.min(axis=0) - grow)
    hi = np.ceil(pts.max(axis=0) + grow) + 1
    return EdgeField(gray, roi=(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])))


def _check_border(ellipse: tuple, width: int, height: int, margin: float) -> None:
    cx, cy, a, b, theta = (float(v) for v in ellipse)
    # The 720 rim points below lie on the ellipse, inside its exact bounding box: when that box
    # keeps the margin (with 1e-6 px to spare for rounding) so do they, and no test is needed.
    c, s = math.cos(theta), math.sin(theta)
    half_w = math.sqrt((a * c) ** 2 + (b * s) ** 2) + 1e-6
    half_h = math.sqrt((a * s) ** 2 + (b * c) ** 2) + 1e-6
    if (cx - half_w >= margin and cy - half_h >= margin and cx + half_w <= width - 1 - margin
            and cy + half_h <= height - 1 - margin):
        return
    pts = ellipse_points(ellipse, 720)
    x_lo, y_lo = pts.min(axis=0)
    x_hi, y_hi = pts.max(axis=0)
    sides = []
    if x_lo < margin:
        sides.append("left")
    if y_lo < margin:
        sides.append("top")
    if x_hi > width - 1 - margin:
        sides.append("right")
    if y_hi > height - 1 - margin:
        sides.append("bottom")
    if sides:
        raise DetectionError(f"the flange is cut by the image border: its rim reaches within "
                             f"{margin:.0f} px of the {' and '.join(sides)} edge.")
