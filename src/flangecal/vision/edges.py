"""Sub-pixel edge location along given normals (1-D searches in a grey image).

The pose fit samples points on the predicted image of every flange contour and asks, for each,
where the intensity step really is along the contour normal. :func:`subpixel_edges` answers that
for all samples at once (vectorised; ~3000 samples take a few ms).

Method
------
1. The image is cropped to the samples' reach (or a precomputed :class:`EdgeField` covering it
   is used) and its gradient is computed with sampled Gaussian-derivative kernels of scale
   ``smooth_sigma_px``, together with the gradient's cubic B-spline coefficients (one
   separable float32 FIR each; see :func:`_gradient_filters`).
2. Coarse search: the directional derivative ``g(t) = ∇I(p + t·n)·n`` is sampled at
   ``step_px`` (≤ 0.25 px) over ``[search_min_px, search_max_px]`` by bilinear interpolation of
   the gradient images (``cv2.remap``; its 1/32-px position quantisation is irrelevant here).
   The edge strength is ``−g`` for polarity +1 (intensity falls along the normal), ``+g`` for
   −1 and ``|g|`` for 0. Among the strict local maxima inside the interval whose strength is at
   least ``strong_fraction`` × the strongest one, the one nearest ``t = 0`` (the prediction)
   is taken.
3. Fine location: the gradient images are interpolated with exact cubic B-splines (float64
   arithmetic on the coefficients) at
   ``t₀ − h, t₀, t₀ + h`` and the vertex of the parabola through the three strengths is taken,
   re-centred until it moves less than 1e-3 px, i.e. the maximum of the smooth interpolated
   derivative profile. Because that profile is smooth (not a finite difference of a bilinear
   profile, and not cubic convolution, which pulls maxima of axis-aligned edges towards pixel
   centres by up to 0.075 px), the result is nearly free of pixel locking.

Measured on blurred steps rendered independently (tests/test_edges.py): straight edges,
σ 0.5–1.5 px, mean error < 0.002 px, worst sub-pixel-phase error 0.016 px (axis-aligned, σ
0.5–0.7 px; < 0.003 px at oblique angles); with 2 DN noise on a 160 DN step the 1σ scatter is
0.02–0.05 px per point.

Bias on curved edges
--------------------
The gradient maximum of a blurred circle of radius ``r`` lies ``σ²/(2r)`` *towards the centre
of curvature*, where ``σ²`` is the total variance of the edge profile (optics blur + pixel
area 1/12 px² + the derivative filter ``smooth_sigma_px²``); measured: within 2 % of that
formula for r ≥ 10 px. A Ø6 mm hole at 280–520 mm with f = 1600 px has r ≈ 9–17 px, so the bias
is 0.04–0.18 px — not negligible for metrology. When the caller passes the signed
``curvature_px`` of each sample the bias is removed: ``σ²`` is measured from the width of the
derivative peaks (median over all samples; or given as ``edge_sigma_px``) and every point
moves by ``κσ²/2`` away from its centre of curvature. Residual after correction: < 0.005 px
for r ≥ 10 px; at r = 5 px +0.007…+0.04 px and at r = 3 px +0.03…+0.23 px (the formula is a
first-order expansion in σ/r), so contours below ~5 px radius should not be trusted to 0.05 px.

Convention
----------
Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), x right, y down.
Normals are unit vectors in pixels; with polarity +1 they point from the bright side to the
dark side. ``t`` (the signed offset along the normal) is in pixels.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["subpixel_edges", "ellipse_samples", "gaussian_gradient", "EdgeField",
           "directional_derivative"]


# --------------------------------------------------------------------------------------------
# gradient and interpolation helpers
def _gaussian_kernels(sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Sampled Gaussian (sum 1) and its derivative (unit response to a unit ramp), radius 4σ."""
    radius = max(1, int(np.ceil(4.0 * sigma)))
    k = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (k / sigma) ** 2)
    g /= g.sum()
    d = -k * g
    # Normalise so that correlating with a ramp f(k) = k returns exactly 1.
    d /= np.sum(d * k)
    return g, d


def _smoothing_and_derivative_kernels(sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Separable (smoothing, derivative) kernels: Gaussian ones, or a central difference at 0."""
    if sigma <= 0:
        return np.array([1.0]), np.array([0.5, 0.0, -0.5])
    return _gaussian_kernels(sigma)


def gaussian_gradient(gray: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Image gradient ``(dI/dx, dI/dy)`` by Gaussian-derivative filtering, float64.

    Parameters
    ----------
    gray : ndarray, shape (H, W)
        Intensity image (any real dtype).
    sigma : float
        Scale of the Gaussian (px). ``sigma <= 0`` means central differences without smoothing.

    Returns
    -------
    gx, gy : ndarray, shape (H, W), float64
        Intensity change per pixel along +x (right) and +y (down).
    """
    img = np.ascontiguousarray(gray, dtype=np.float64)
    g, d = _smoothing_and_derivative_kernels(sigma)
    # cv2 filters are correlations: dst(x) = Σ k[i] src(x + i − r), so d (odd, −k·g) gives +dI/dx.
    gx = cv2.sepFilter2D(img, cv2.CV_64F, d, g, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.sepFilter2D(img, cv2.CV_64F, g, d, borderType=cv2.BORDER_REPLICATE)
    return gx, gy


#: Pole of the cubic B-spline interpolation prefilter (the inverse of [1, 4, 1] / 6).
_SPLINE_POLE = np.sqrt(3.0) - 2.0
#: Half-length of its truncated impulse response √3·z^|k|: |z|^10 ≈ 2e-6 (the tail beyond
#: it changes a coefficient by < 5e-6 of the gradient, far below an 8-bit image's rounding).
_SPLINE_FIR_RADIUS = 9


def _gradient_filters(gray: np.ndarray, sigma: float):
    """Gaussian-derivative gradient of an image and the cubic B-spline coefficients of it.

    Returns ``(packed, cx, cy)``: ``packed`` (H, W, 2) float32 ``[gx, gy]`` (as
    :func:`gaussian_gradient`) for the coarse search, and the interpolation coefficients of
    ``gx`` and ``gy`` (H, W) float32 for the fine location (:func:`_bicubic` sums them in
    float64: the same values as a float64 copy, without the copy, and half the memory
    traffic per tap).

    The coefficients come from one separable FIR each: the derivative and smoothing kernels
    convolved with the B-spline prefilter's impulse response ``√3 z^|k|`` (``z = √3 − 2``,
    truncated at 2e-6), which is the prefilter applied to the gradient (the filters commute);
    only the border handling differs, within ~12 px of the crop's edge, where no search runs.
    The filtering runs in float32 (OpenCV's fast path, 5–10× faster than float64): its
    rounding, ~1e-6 of the gradient, is far below the 8-bit quantisation of the image itself.
    """
    img = np.ascontiguousarray(gray, dtype=np.float32)
    g, d = _smoothing_and_derivative_kernels(sigma)
    k = np.arange(-_SPLINE_FIR_RADIUS, _SPLINE_FIR_RADIUS + 1)
    pre = np.sqrt(3.0) * _SPLINE_POLE ** np.abs(k)
    gd, gg = np.convolve(d, pre), np.convolve(g, pre)
    border = cv2.BORDER_REPLICATE
    packed = np.empty(img.shape + (2,), dtype=np.float32)
    packed[..., 0] = cv2.sepFilter2D(img, cv2.CV_32F, d, g, borderType=border)
    packed[..., 1] = cv2.sepFilter2D(img, cv2.CV_32F, g, d, borderType=border)
    cx = cv2.sepFilter2D(img, cv2.CV_32F, gd, gg, borderType=border)
    cy = cv2.sepFilter2D(img, cv2.CV_32F, gg, gd, borderType=border)
    return packed, cx, cy


def _remap_bilinear(both: np.ndarray, x: np.ndarray, y: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples at (x, y) (2-D arrays) of a two-channel float32 image ``both``
    (H, W, 2) with ``cv2.remap``."""
    mx = x.astype(np.float32)
    my = y.astype(np.float32)
    out = np.empty(x.shape + (2,), dtype=np.float32)
    rows = 30000  # OpenCV image dimensions must stay below 2**15
    for r0 in range(0, x.shape[0], rows):
        out[r0:r0 + rows] = cv2.remap(both, mx[r0:r0 + rows], my[r0:r0 + rows], cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE)
    return out[..., 0].astype(np.float64), out[..., 1].astype(np.float64)


def _bicubic(images: tuple[np.ndarray, ...], x: np.ndarray, y: np.ndarray,
             clip=None) -> list[np.ndarray]:
    """Cubic B-spline interpolation (4×4 taps) at points (x, y) (1-D arrays) of same-size
    images given as spline coefficients (:func:`_gradient_filters`).

    ``clip`` ``(x_lo, y_lo, x_hi, y_hi)`` bounds the positions (default: the whole image, one
    pixel in from the top-left and three from the bottom-right, so all 16 taps exist).  The
    sums run in ``scipy.ndimage.map_coordinates`` (order 3 on the given coefficients, no
    prefilter: the taps ⌊x⌋−1 … ⌊x⌋+2 with the cubic B-spline weights), compiled code, in
    float64 whatever the coefficients' dtype (float32 ones are read exactly); the results are
    float64.

    Cubic convolution (Keys, a = −0.5) on the pixel values instead pulls the gradient maxima
    of axis-aligned edges towards pixel centres by up to 0.075 px; the exact B-spline
    interpolant brings that below 0.02 px.
    """
    from scipy.ndimage import map_coordinates

    h, w = images[0].shape
    if clip is None:
        clip = (1.0, 1.0, w - 3.000001, h - 3.000001)
    coords = np.stack([np.clip(y, clip[1], clip[3]), np.clip(x, clip[0], clip[2])])
    # a preallocated float64 output: the sums are float64 either way, and scipy skips its
    # output-dtype handling
    out = np.empty((len(images), coords.shape[1]))
    for img, row in zip(images, out):
        map_coordinates(img, coords, order=3, prefilter=False, mode="nearest", output=row)
    return list(out)


# --------------------------------------------------------------------------------------------
class EdgeField:
    """A grey image with its Gaussian-derivative gradient over a region, computed once.

    Several :func:`subpixel_edges` calls on the same part of one image (the holes, the rim,
    the passes of a pose fit) then share one gradient and one set of spline coefficients
    instead of filtering the image again each time.  Searches that reach outside the region
    fall back to filtering their own crop of the image, so the region only affects speed.

    Parameters
    ----------
    gray : ndarray, shape (H, W)
        Grey image (used as float64; not copied: do not modify it while the field is in use).
    smooth_sigma_px : float
        Scale of the Gaussian-derivative filter (px); a call with another scale does not use
        the field's gradient.
    roi : tuple of int, optional
        ``(x0, y0, x1, y1)``: the pixel region (x1, y1 exclusive) the searches will touch,
        filter support not included (it is added).  Default: the whole image.

    Convention
    ----------
    Pixel coordinates with the centre of the top-left pixel at (0, 0), x right, y down.
    """

    def __init__(self, gray, smooth_sigma_px: float = 1.0, roi=None):
        img = np.asarray(gray)
        if img.ndim != 2:
            raise ValueError(f"gray has shape {img.shape}, expected a 2-D grey image (H, W).")
        self.gray = img
        self.sigma = float(smooth_sigma_px)
        height, width = img.shape
        if roi is None:
            roi = (0, 0, width, height)
        self._roi = tuple(int(v) for v in roi)
        self._siblings = {}
        margin = _filter_margin(self.sigma)
        x0, y0 = max(0, int(roi[0]) - margin), max(0, int(roi[1]) - margin)
        x1, y1 = min(width, int(roi[2]) + margin), min(height, int(roi[3]) + margin)
        #: the filtered crop ``(x0, y0, x1, y1)`` (x1, y1 exclusive)
        self.crop = (x0, y0, max(x0, x1), max(y0, y1))
        self._filtered = None

    def at_scale(self, smooth_sigma_px: float, roi=None) -> "EdgeField":
        """The field of the same image at another filter scale, over ``roi`` (default this
        field's region), made on the first call and then reused whatever ``roi`` (the pose
        stage searches its contours at a scale of its own, near the contours only; searches
        outside the region filter their own crop, as always)."""
        sigma = float(smooth_sigma_px)
        if abs(sigma - self.sigma) <= 1e-12:
            return self
        if sigma not in self._siblings:
            self._siblings[sigma] = EdgeField(self.gray, sigma,
                                              roi=self._roi if roi is None else roi)
        return self._siblings[sigma]

    def covers(self, x0: int, y0: int, x1: int, y1: int) -> bool:
        """True when the crop ``[x0, x1) × [y0, y1)`` lies inside the filtered region."""
        c = self.crop
        return c[0] <= x0 and c[1] <= y0 and x1 <= c[2] and y1 <= c[3]

    def _filters(self):
        """``(packed, cx, cy)`` of :func:`_gradient_filters` over the crop (computed once)."""
        if self._filtered is None:
            x0, y0, x1, y1 = self.crop
            self._filtered = _gradient_filters(self.gray[y0:y1, x0:x1], self.sigma)
        return self._filtered


def _filter_margin(sigma: float) -> int:
    """Pixels of context a search crop keeps beyond the searched positions."""
    return int(np.ceil(4.0 * max(sigma, 0.5))) + 4


class _CropView:
    """Packed float32 gradient and spline coefficients holding one search crop: the arrays of
    an :class:`EdgeField` (with the crop's offset in them: no copies), or computed for the crop
    alone."""

    def __init__(self, img, sigma, x0, y0, x1, y1, field=None):
        self.box = (x0, y0, x1, y1)
        if field is not None:
            self.packed, self.cx, self.cy = field._filters()
            #: offset (x, y) of the crop's origin in the arrays
            self.offset = (x0 - field.crop[0], y0 - field.crop[1])
        else:
            self.packed, self.cx, self.cy = _gradient_filters(img[y0:y1, x0:x1], sigma)
            self.offset = (0, 0)

    def clip(self):
        """Interpolation bounds of the crop in the arrays' coordinates."""
        ox, oy = self.offset
        x0, y0, x1, y1 = self.box
        return (ox + 1.0, oy + 1.0, ox + (x1 - x0) - 3.000001, oy + (y1 - y0) - 3.000001)


def ellipse_samples(ellipse, spacing_px: float = 1.5, min_count: int = 24
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, outward unit normals and signed curvature sampled on an image ellipse.

    Parameters
    ----------
    ellipse : tuple of float
        ``(cx, cy, a, b, theta)``: centre (px), semi-axes (px), angle of the ``a`` axis from +x
        towards +y (rad).
    spacing_px : float
        Approximate arc-length spacing of the samples (px).
    min_count : int
        Minimum number of samples.

    Returns
    -------
    points : ndarray, shape (N, 2)
        Pixel coordinates on the ellipse.
    normals_out : ndarray, shape (N, 2)
        Outward unit normals.
    curvature_out : ndarray, shape (N,)
        Curvature (1/px) signed for the outward normals: negative (the centre of curvature
        lies inward). For normals pointing inward use ``-normals_out`` and ``-curvature_out``.
    """
    cx, cy, a, b, theta = (float(v) for v in ellipse)
    perimeter = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))
    n = max(int(min_count), int(np.ceil(perimeter / spacing_px)))
    s = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    c, si = np.cos(s), np.sin(s)
    ct, st = np.cos(theta), np.sin(theta)
    rot = np.array([[ct, -st], [st, ct]])
    local = np.stack([a * c, b * si], axis=1)
    points = local @ rot.T + [cx, cy]
    nrm_local = np.stack([b * c, a * si], axis=1)
    nrm_len = np.linalg.norm(nrm_local, axis=1)
    normals = (nrm_local / nrm_len[:, None]) @ rot.T
    curvature = -(a * b) / nrm_len ** 3
    return points, normals, curvature


# --------------------------------------------------------------------------------------------
def _image_and_field(gray, smooth_sigma_px: float):
    """``(grey image (H, W), EdgeField or None)`` of an image or an :class:`EdgeField`; the
    field is dropped when it was filtered at another scale (its gradient does not apply)."""
    field = gray if isinstance(gray, EdgeField) else None
    img = field.gray if field is not None else np.asarray(gray)
    if img.ndim != 2:
        raise ValueError(f"gray has shape {img.shape}, expected a 2-D grey image (H, W).")
    if field is not None and abs(field.sigma - float(smooth_sigma_px)) > 1e-12:
        field = None
    return img, field


def subpixel_edges(gray, samples_px, normals_px, search_min_px, search_max_px, polarity=0, *,
                   smooth_sigma_px: float = 1.0, step_px: float = 0.25,
                   strong_fraction: float = 0.5, min_strength: float = 0.0,
                   curvature_px=None, edge_sigma_px: float | None = None,
                   return_sigma: bool = False):
    """Locate the intensity step along each sample's normal with sub-pixel precision.

    Parameters
    ----------
    gray : ndarray, shape (H, W), or EdgeField
        Grey image (uint8, uint16 or float); used as float64.  An :class:`EdgeField` of it
        reuses the gradient already computed over its region (same result, less time).
    samples_px : ndarray, shape (M, 2)
        Predicted edge positions (px).
    normals_px : ndarray, shape (M, 2)
        Search directions (normalised internally). For polarity +1 they point from the bright
        side to the dark side.
    search_min_px, search_max_px : float or ndarray, shape (M,)
        Search interval of the offset ``t`` along the normal (px), ``search_min <= 0 <=
        search_max`` typically; edges outside are never returned, so a caller can keep the
        search away from a neighbouring edge (e.g. the flange side wall's silhouette).
    polarity : {+1, -1, 0} or ndarray, shape (M,)
        +1: intensity falls along the normal; −1: it rises; 0: either (strongest wins; among
        comparably strong ones the one nearest the prediction).  Per sample, the result is
        that of one call per polarity value with its samples (each value's coarse grid starts
        at its own lowest search bound and its curvature correction uses its own peak widths):
        bit for bit on an :class:`EdgeField`, to ~1e-7 px on a bare image (where each call
        filters its own crop); from one call (one crop, one interpolation per stage for all).
    smooth_sigma_px : float
        Scale of the Gaussian-derivative filter (px).
    step_px : float
        Coarse sampling step along the normal (px); at most 0.25 is used.
    strong_fraction : float
        A local maximum counts as a candidate if its strength is at least this fraction of the
        strongest one in the sample's interval; the candidate nearest ``t = 0`` wins.
    min_strength : float
        Candidates weaker than this (intensity units per px) are discarded.
    curvature_px : float or ndarray, shape (M,), optional
        Signed curvature of the true contour at each sample (1/px), positive when the centre of
        curvature lies on the +normal side. When given, the curvature bias of the gradient
        maximum (≈ σ²κ/2 towards the centre of curvature) is removed.
    edge_sigma_px : float, optional
        Total σ of the edge profile after the derivative filter, for the curvature correction;
        by default measured from the derivative peak widths (median over all samples of the
        same polarity).
    return_sigma : bool
        Also return the total σ of the edge profile (px): the median width of the derivative
        peaks over the edges found (``edge_sigma_px`` when given), which
        ``sqrt(σ² − smooth_sigma_px²)`` turns into the blur before the filter (optics and pixel
        area); NaN when no edge was found or ``curvature_px`` is not given.

    Returns
    -------
    points_px : ndarray, shape (M, 2)
        Edge positions (px); NaN rows where no edge was found in the interval.
    strength : ndarray, shape (M,)
        Edge strength |dI/dn| at the located edge (intensity units per px); 0 where none.
    sigma_px : float
        Only with ``return_sigma``: the total edge σ above.

    Convention
    ----------
    Pixel coordinates with the centre of the top-left pixel at (0, 0) (OpenCV), x right, y down.
    """
    img, field = _image_and_field(gray, smooth_sigma_px)
    samples = np.asarray(samples_px, dtype=np.float64).reshape(-1, 2)
    normals = np.asarray(normals_px, dtype=np.float64).reshape(-1, 2)
    m = samples.shape[0]
    if normals.shape[0] != m:
        raise ValueError(f"normals_px has {normals.shape[0]} rows, expected {m} (one per sample).")
    pol_all = np.broadcast_to(np.asarray(polarity), (m,))
    if not np.all(np.isin(pol_all, (-1, 0, 1))):
        raise ValueError(f"polarity is {polarity!r}, expected +1, -1 or 0 (or an array of "
                         f"them, one per sample).")
    points_out = np.full((m, 2), np.nan)
    strength_out = np.zeros(m)
    sigma_out = float("nan")
    if m == 0:
        return _edges_result(points_out, strength_out, sigma_out, return_sigma)
    tmin = np.broadcast_to(np.asarray(search_min_px, dtype=np.float64), (m,)).copy()
    tmax = np.broadcast_to(np.asarray(search_max_px, dtype=np.float64), (m,)).copy()
    nlen = np.linalg.norm(normals, axis=1)
    ok = np.isfinite(samples).all(axis=1) & np.isfinite(nlen) & (nlen > 0) & (tmax >= tmin)
    ok &= np.isfinite(tmin) & np.isfinite(tmax)
    if not ok.any():
        return _edges_result(points_out, strength_out, sigma_out, return_sigma)
    idx_ok = np.nonzero(ok)[0]
    p0 = samples[idx_ok]
    nrm = normals[idx_ok] / nlen[idx_ok, None]
    lo, hi = tmin[idx_ok], tmax[idx_ok]
    h = min(float(step_px), 0.25)
    pol = pol_all[idx_ok]
    # the polarity values present, each with its own coarse grid and curvature correction
    groups = [pol == v for v in np.unique(pol)]

    # Crop to the region the searches can touch (+ filter support) so the gradient is cheap.
    height, width = img.shape
    reach = np.maximum(np.abs(lo), np.abs(hi)) + 2.0
    margin = _filter_margin(smooth_sigma_px)
    ext_lo = np.floor((p0 - reach[:, None]).min(axis=0)).astype(int) - margin
    ext_hi = np.ceil((p0 + reach[:, None]).max(axis=0)).astype(int) + margin
    x0, y0 = int(max(0, ext_lo[0])), int(max(0, ext_lo[1]))
    x1, y1 = int(min(width, ext_hi[0] + 1)), int(min(height, ext_hi[1] + 1))
    if x1 - x0 < 5 or y1 - y0 < 5:
        return _edges_result(points_out, strength_out, sigma_out, return_sigma)
    if field is not None and not field.covers(x0, y0, x1, y1):
        field = None
    # The crop's values come from a field filtered over a larger region when one covers it
    # (same filter; only the replicated border context differs, ≥ 8 px from any search).
    view = _CropView(img, smooth_sigma_px, x0, y0, x1, y1, field)
    crop_h, crop_w = y1 - y0, x1 - x0
    origin = np.array([x0, y0], dtype=np.float64)
    q0 = p0 - origin
    # strength = sign · g (−g for polarity +1, +g for −1) or |g| (polarity 0), per sample
    sign_all = np.where(pol == 1, -1.0, 1.0)
    either_all = pol == 0

    def strength_of(g, sign, either):
        return np.where(either, np.abs(g), sign * g)

    # ---- coarse search on a t grid per polarity (one extra step each side for the local-max
    # test), as rows of one array: a row's grid is its polarity's, the rest is out of range
    t_lo = np.empty(len(q0))
    nt = 0
    for grp in groups:
        lo_g, hi_g = float(lo[grp].min()) - h, float(hi[grp].max()) + h
        t_lo[grp] = lo_g
        nt = max(nt, int(np.floor((hi_g - lo_g) / h + 1e-9)) + 1)
    t = t_lo[:, None] + h * np.arange(nt)[None, :]
    px = q0[:, 0:1] + t * nrm[:, 0:1]
    py = q0[:, 1:2] + t * nrm[:, 1:2]
    inside_img = (px >= 0) & (py >= 0) & (px <= crop_w - 1) & (py <= crop_h - 1)
    # The coarse stage only needs the peak to ±h/2, so OpenCV's fast bilinear remap (which
    # quantises positions to 1/32 px) is good enough here; the fine stage is float64 throughout.
    dx, dy = _remap_bilinear(view.packed, px + view.offset[0], py + view.offset[1])
    s = strength_of(dx * nrm[:, 0:1] + dy * nrm[:, 1:2], sign_all[:, None], either_all[:, None])
    in_range = (t >= lo[:, None] - 1e-9) & (t <= hi[:, None] + 1e-9) & inside_img
    s_masked = np.where(in_range, s, -np.inf)
    left = np.concatenate([np.full((len(q0), 1), -np.inf), s_masked[:, :-1]], axis=1)
    right = np.concatenate([s_masked[:, 1:], np.full((len(q0), 1), -np.inf)], axis=1)
    # A peak must be a strict local maximum with both neighbours in range (not the interval end).
    is_peak = in_range & (s_masked >= left) & (s_masked > right) & np.isfinite(left) & np.isfinite(right)
    is_peak &= s_masked > 0
    best = np.where(is_peak, s_masked, -np.inf).max(axis=1)
    cand = is_peak & (s_masked >= strong_fraction * best[:, None]) & (s_masked > min_strength)
    dist = np.where(cand, np.abs(t), np.inf)
    pick = np.argmin(dist, axis=1)
    found = np.isfinite(dist[np.arange(len(q0)), pick])
    if not found.any():
        return _edges_result(points_out, strength_out, sigma_out, return_sigma)
    sel = np.nonzero(found)[0]
    t0 = t[sel, pick[sel]]
    q = q0[sel]
    nn = nrm[sel]
    sign_sel, either_sel = sign_all[sel], either_all[sel]

    # ---- fine location: parabola vertex on spline-interpolated strengths, re-centred.
    # Cubic-convolution (Keys) interpolation pulls the maxima of axis-aligned edges towards
    # pixel centres by up to 0.075 px; exact cubic B-spline interpolation removes that.
    cx_, cy_ = view.cx, view.cy
    crop_clip = view.clip()

    def strengths_at(tt, rows=slice(None)):
        """Strengths at offsets ``tt`` (n,) or (n, k) of the selected rows."""
        tt = np.asarray(tt)
        t2 = tt.reshape(tt.shape[0], -1)
        qr, nr = q[rows], nn[rows]
        nx, ny = nr[:, 0:1], nr[:, 1:2]
        ddx, ddy = _bicubic((cx_, cy_), (qr[:, 0:1] + view.offset[0] + t2 * nx).ravel(),
                            (qr[:, 1:2] + view.offset[1] + t2 * ny).ravel(), clip=crop_clip)
        g = ddx.reshape(t2.shape) * nx + ddy.reshape(t2.shape) * ny
        return strength_of(g, sign_sel[rows][:, None], either_sel[rows][:, None]).reshape(
            tt.shape)

    active = np.arange(len(sel))
    three = np.array([-h, 0.0, h])
    s_final = np.zeros(len(sel))
    for _ in range(3):  # converges to < 1e-3 px in two steps from the coarse peak
        ta = t0[active]
        sm, sc, sp = strengths_at(ta[:, None] + three[None, :], active).T
        curv = sm - 2.0 * sc + sp
        with np.errstate(divide="ignore", invalid="ignore"):
            delta = np.where(curv < 0, 0.5 * h * (sm - sp) / curv, 0.0)
        delta = np.clip(delta, -h, h)
        t0[active] = ta + delta
        # strength at the vertex of the parabola (the peak value)
        s_final[active] = sc - 0.25 * (sm - sp) * delta / h
        active = active[np.abs(delta) >= 1e-3]
        if active.size == 0:
            break
    # Keep only edges that stayed inside the requested interval.
    inside = (t0 >= lo[sel] - 1e-6) & (t0 <= hi[sel] + 1e-6)
    good = inside & (s_final > 0) & (s_final > min_strength)
    # within 2 px of the image border the filters see replicated pixels: no reliable edge
    fin = q + t0[:, None] * nn + origin
    good &= ((fin[:, 0] >= 2) & (fin[:, 0] <= width - 3) & (fin[:, 1] >= 2)
             & (fin[:, 1] <= height - 3))

    if curvature_px is not None:
        kappa = np.broadcast_to(np.asarray(curvature_px, dtype=np.float64), (m,))[idx_ok][sel]
        if edge_sigma_px is None:
            # the median width of each polarity's peaks needs only a few hundred of them
            var = np.zeros(len(sel))
            pol_sel = pol[sel]
            subs = []
            for v in np.unique(pol_sel):
                good_v = good & (pol_sel == v)
                subs.append((pol_sel == v, np.nonzero(good_v)[0][:: max(1, int(good_v.sum())
                                                                          // 400)]))
            both = np.concatenate([sub for _, sub in subs])
            # no edge survived: nothing to correct, nothing is returned
            if both.size:
                s_pm = strengths_at(t0[both][:, None] + np.array([-1.0, 1.0])[None, :], both)
                at = 0
                for rows_v, sub in subs:
                    part = slice(at, at + sub.size)
                    at += sub.size
                    if sub.size:
                        var[rows_v] = _peak_variance(s_pm[part, 0], s_final[sub],
                                                     s_pm[part, 1], np.ones(sub.size, bool))
        else:
            var = float(edge_sigma_px) ** 2
        var_good = np.broadcast_to(var, (len(sel),))[good]
        var_good = var_good[var_good > 0]
        if var_good.size:
            sigma_out = float(np.sqrt(np.median(var_good)))
        # The gradient maximum sits σ²κ/2 towards the centre of curvature: move it back.
        t0 = t0 - 0.5 * var * np.where(np.isfinite(kappa), kappa, 0.0)

    pts = q + t0[:, None] * nn + origin
    out_idx = idx_ok[sel[good]]
    points_out[out_idx] = pts[good]
    strength_out[out_idx] = s_final[good]
    return _edges_result(points_out, strength_out, sigma_out, return_sigma)


def _edges_result(points, strength, sigma, return_sigma: bool):
    return (points, strength, sigma) if return_sigma else (points, strength)


def directional_derivative(gray, points_px, normals_px, smooth_sigma_px: float = 1.0
                           ) -> np.ndarray:
    """Gaussian-derivative directional derivative ``∇I(p)·n`` at given points (bilinear).

    The same gradient as :func:`subpixel_edges` sees (from an :class:`EdgeField` when one
    covers the points, else filtered over the points' bounding box), without any search: the
    building block of a correlation of predicted contours with the image's edges.

    Parameters
    ----------
    gray : ndarray, shape (H, W), or EdgeField
        Grey image, or a field of it.
    points_px : ndarray, shape (M, 2)
        Sample positions (px).
    normals_px : ndarray, shape (M, 2)
        Unit directions (px).
    smooth_sigma_px : float
        Scale of the Gaussian-derivative filter (px).

    Returns
    -------
    ndarray, shape (M,)
        ``∇I·n`` (intensity units per px); 0 at non-finite points and outside the image.

    Convention
    ----------
    Pixel coordinates with the centre of the top-left pixel at (0, 0) (OpenCV), x right, y down.
    """
    img, field = _image_and_field(gray, smooth_sigma_px)
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    nrm = np.asarray(normals_px, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(pts))
    height, width = img.shape
    ok = (np.all(np.isfinite(pts), axis=1) & np.all(np.isfinite(nrm), axis=1)
          & (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] <= width - 1)
          & (pts[:, 1] <= height - 1))
    if not ok.any():
        return out
    p = pts[ok]
    margin = _filter_margin(smooth_sigma_px)
    x0, y0 = (max(0, int(np.floor(v)) - margin) for v in p.min(axis=0))
    x1 = min(width, int(np.ceil(p[:, 0].max())) + margin + 1)
    y1 = min(height, int(np.ceil(p[:, 1].max())) + margin + 1)
    if field is not None and not field.covers(x0, y0, x1, y1):
        field = None
    view = _CropView(img, smooth_sigma_px, x0, y0, x1, y1, field)
    gx, gy = _remap_bilinear(view.packed, (p[:, 0] - x0 + view.offset[0])[:, None],
                             (p[:, 1] - y0 + view.offset[1])[:, None])
    out[ok] = gx[:, 0] * nrm[ok, 0] + gy[:, 0] * nrm[ok, 1]
    return out


def _peak_variance(s_minus: np.ndarray, s_peak: np.ndarray, s_plus: np.ndarray,
                   valid: np.ndarray) -> float:
    """Median variance (px²) of the derivative peaks, from a log-parabola through t ± 1 px.

    For a Gaussian peak ``s(t) ∝ exp(−t²/2σ²)`` the log-parabola gives σ² exactly:
    ``σ² = −1 / ln(s₋ s₊ / s₀²)``.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = s_minus * s_plus / (s_peak * s_peak)
        var = -1.0 / np.log(ratio)
    use = valid & (s_minus > 0) & (s_plus > 0) & (ratio > 0) & (ratio < 1) & np.isfinite(var)
    if not use.any():
        return 0.0
    return float(np.median(var[use]))
