"""Camera intrinsics and OpenCV's lens-distortion model: projection, undistortion, readers.

Convention
----------
OpenCV pinhole camera: x right, y down, z forward; pixel coordinates with the centre of the
top-left pixel at (0, 0). "Normalised" coordinates are ``(X/Z, Y/Z)`` of the ideal pinhole, before
distortion. Distortion is OpenCV's model with 4, 5, 8, 12 or 14 coefficients
``k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]`` (tilt angles in radians), implemented here in
float64 and checked against ``cv2.projectPoints``.
"""

from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from ._io import finite_array, load_yaml
from .errors import InputError

logger = logging.getLogger(__name__)

VALID_DIST_COUNTS = (0, 4, 5, 8, 12, 14)


def _tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """OpenCV's tilted-sensor projection matrix (``computeTiltProjectionMatrix``)."""
    cx, sx = np.cos(tau_x), np.sin(tau_x)
    cy, sy = np.cos(tau_y), np.sin(tau_y)
    rot_x = np.array([[1, 0, 0], [0, cx, sx], [0, -sx, cx]])
    rot_y = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]])
    rot_xy = rot_y @ rot_x
    proj_z = np.array([[rot_xy[2, 2], 0, -rot_xy[0, 2]], [0, rot_xy[2, 2], -rot_xy[1, 2]], [0, 0, 1]])
    return proj_z @ rot_xy


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics ``K`` (3, 3), distortion coefficients (n,), and image size in pixels.

    Parameters
    ----------
    K : ndarray, shape (3, 3)
        Camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    dist : ndarray, shape (n,)
        OpenCV distortion coefficients, n in {0, 4, 5, 8, 12, 14}.
    width, height : int
        Image size in pixels.
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        d = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if d.size not in VALID_DIST_COUNTS:
            raise InputError(f"camera{self._where()}: {d.size} distortion coefficients, expected "
                             f"4, 5, 8, 12 or 14 (OpenCV's model).")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[1:, 0] != 0):
            # cx, cy in the last row and zeros in the last column: written column by column
            transposed = (np.all(K[:2, 2] == 0) and np.any(K[2, :2] != 0))
            hint = " (it is written transposed, cx and cy in the last row)" if transposed else ""
            raise InputError(f"camera{self._where()}: camera_matrix must be [[fx, s, cx], "
                             f"[0, fy, cy], [0, 0, 1]] with fx, fy > 0{hint}.")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InputError(f"camera{self._where()}: image_width and image_height must be positive.")
        full = np.zeros(14)
        full[: d.size] = d
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "_dist14", full)
        object.__setattr__(self, "_tilt", _tilt_matrix(full[12], full[13]) if d.size == 14 else None)
        object.__setattr__(self, "_rational_or_prism", bool(np.any(full[5:12] != 0)))

    def _where(self) -> str:
        return f" '{self.source}'" if self.source else ""

    # ----------------------------------------------------------------------------------------
    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def distort(self, xn) -> np.ndarray:
        """Pixels (N, 2) of normalised pinhole coordinates ``xn`` (N, 2), distortion applied."""
        xn = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = self._dist14[:12]
        x, y = xn[:, 0], xn[:, 1]
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        if self._rational_or_prism:
            radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
        else:
            # the usual 5-coefficient model: the same arithmetic without the terms that are
            # exactly 0 (denominator 1, no thin prism), so the same bits at half the calls
            radial = 1 + k1 * r2 + k2 * r4 + k3 * r6
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        if self._tilt is not None:
            v = np.stack([xd, yd, np.ones_like(xd)], axis=1) @ self._tilt.T
            xd, yd = v[:, 0] / v[:, 2], v[:, 1] / v[:, 2]
        K = self.K
        return np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)

    def distort_jacobian(self, xn, h: float = 1e-7) -> np.ndarray:
        """d(pixel)/d(normalised), shape (N, 2, 2), by central differences (the model is smooth)."""
        return self._distort_and_jacobian(xn, h, with_value=False)[1]

    def _distort_and_jacobian(self, xn, h: float = 1e-7, with_value: bool = True):
        """``distort(xn)`` (or None) and :meth:`distort_jacobian`, from one :meth:`distort`
        call on all the shifted points stacked (the per-call overhead is the cost)."""
        xn = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
        n = xn.shape[0]
        shifts = [np.array([h, 0.0]), np.array([-h, 0.0]), np.array([0.0, h]),
                  np.array([0.0, -h])]
        stacked = [xn + e for e in shifts]
        if with_value:
            stacked.append(xn)
        out = self.distort(np.concatenate(stacked))
        J = np.empty((n, 2, 2))
        J[:, :, 0] = (out[:n] - out[n:2 * n]) / (2 * h)
        J[:, :, 1] = (out[2 * n:3 * n] - out[3 * n:4 * n]) / (2 * h)
        return (out[4 * n:] if with_value else None), J

    def pinhole_normalize(self, px) -> np.ndarray:
        """``K⁻¹`` applied to pixels (no distortion removed)."""
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        K = self.K
        y = (px[:, 1] - K[1, 2]) / K[1, 1]
        x = (px[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=1)

    def undistort(self, px, tol_px: float = 1e-9, max_iter: int = 30,
                  start=None) -> np.ndarray:
        """Normalised pinhole coordinates (N, 2) of distorted pixels ``px`` (N, 2).

        Newton's method on the forward model, to ``tol_px`` pixels; points where it does not
        converge (far outside the calibrated field) are NaN.  ``start`` (N, 2), optional:
        normalised coordinates near each solution (e.g. a model point's, plus the pinhole image
        of the pixel offset from it), used where finite instead of the pinhole coordinates —
        which are up to ~30 px off near the image corners — so that the first Jacobian serves
        every step (same solution, fewer lens-model calls).
        """
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        xn = self.pinhole_normalize(px)
        if not self.has_distortion:
            return xn
        if start is not None:
            start = np.asarray(start, dtype=np.float64).reshape(-1, 2)
            given = np.all(np.isfinite(start), axis=1)
            xn[given] = start[given]
        active = np.ones(len(xn), dtype=bool)
        # Newton steps while far off; once every point is within 0.5 px its Jacobian hardly
        # changes over the remaining distance, so it is kept (chord steps: one distort call of
        # the points instead of five) unless the error then fails to shrink tenfold
        inv = None
        err_prev = np.inf
        for _ in range(max_iter):
            idx = np.nonzero(active)[0]
            if idx.size == 0:
                break
            if inv is None:
                value, J = self._distort_and_jacobian(xn[idx])
                det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
                inv = (J[:, 1, 1] / det, -J[:, 0, 1] / det, -J[:, 1, 0] / det, J[:, 0, 0] / det)
            else:
                value = self.distort(xn[idx])
            r = value - px[idx]
            # the 2×2 Newton systems solved in closed form
            step = np.stack([inv[0] * r[:, 0] + inv[1] * r[:, 1],
                             inv[2] * r[:, 0] + inv[3] * r[:, 1]], axis=1)
            xn[idx] -= step
            err = np.abs(r).max(axis=1)
            done = err < tol_px
            active[idx[done]] = False
            left = ~done
            err_max = float(err[left].max()) if left.any() else 0.0
            if err_max > 0.5 or not err_max < 0.1 * err_prev:
                inv = None
            else:
                inv = tuple(c[left] for c in inv)
            err_prev = err_max
        bad = np.zeros(len(xn), dtype=bool)
        if active.any():  # the converged points are within tol_px
            idx = np.nonzero(active)[0]
            bad[idx] = np.abs(self.distort(xn[idx]) - px[idx]).max(axis=1) > 1e-6
        xn[bad] = np.nan
        return xn

    def project(self, P_cam) -> np.ndarray:
        """Pixels (N, 2) of camera-frame points ``P_cam`` (N, 3), mm; points behind are NaN."""
        P = np.asarray(P_cam, dtype=np.float64).reshape(-1, 3)
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = P[:, :2] / z[:, None]
        xn[z <= 0] = np.nan
        return self.distort(xn)

    def ray(self, px) -> np.ndarray:
        """Unit viewing rays (N, 3) in the camera frame through pixels ``px`` (N, 2)."""
        xn = self.undistort(px)
        v = np.column_stack([xn, np.ones(len(xn))])
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    def check_image_size(self, shape, image_name: str) -> None:
        """Raise if an image of numpy ``shape`` does not match the intrinsics."""
        h, w = shape[:2]
        if (w, h) != (self.width, self.height):
            hint = (" (image_width and image_height swapped?)"
                    if (w, h) == (self.height, self.width) else "")
            raise InputError(f"image '{image_name}' is {w}×{h} px but the camera intrinsics"
                             f"{self._where()} are for {self.width}×{self.height} px{hint}.")

    # ----------------------------------------------------------------------------------------
    def to_opencv_yaml(self) -> str:
        """OpenCV FileStorage YAML text (``%YAML:1.0``), as ``cv2.FileStorage`` writes it."""
        def mat(name: str, M: np.ndarray) -> str:
            M = np.atleast_2d(M)
            data = ", ".join(f"{v:.17g}" for v in M.reshape(-1))
            return (f"{name}: !!opencv-matrix\n   rows: {M.shape[0]}\n   cols: {M.shape[1]}\n"
                    f"   dt: d\n   data: [ {data} ]\n")
        return ("%YAML:1.0\n---\n" + f"image_width: {self.width}\nimage_height: {self.height}\n"
                + mat("camera_matrix", self.K) + mat("distortion_coefficients", self.dist[None, :]))


# --------------------------------------------------------------------------------------------
def _matrix_field(doc: dict, key: str, where: str, shape: tuple[int, int] | None = None
                  ) -> np.ndarray:
    """The matrix ``doc[key]``: an OpenCV / ROS ``{rows, cols, data}`` mapping or a plain list.

    ``shape``, if given, is the shape a declared ``rows``/``cols`` pair must have (the camera
    matrix: 3×3; a 1×9 declaration with the right number of values is still not a 3×3 matrix).
    """
    node = doc[key]
    if node is None or (isinstance(node, dict) and not node):
        raise InputError(f"{where}: field '{key}' is empty, expected a matrix "
                         f"{{rows, cols, data}} or a list of numbers.")
    if isinstance(node, dict):
        if "data" not in node:
            raise InputError(f"{where}: field '{key}' has no 'data' list.")
        data = finite_array(node["data"], where, f"{key}.data")
        # OpenCV's element type codes (one code, possibly with a channel count such as '3d';
        # OpenCV 5 adds U, n and b); another value is no FileStorage matrix (the values
        # themselves are read as numbers)
        dt = node.get("dt")
        if dt is not None and not re.fullmatch(r"[0-9]*[ucwsifdhUnb]", str(dt)):
            raise InputError(f"{where}: field '{key}.dt' is {dt!r}, expected an OpenCV element "
                             f"type such as 'd' (float64) or 'f' (float32).")
        rows, cols = node.get("rows"), node.get("cols")
        if rows is not None and cols is not None:
            dims = []
            for name, v in (("rows", rows), ("cols", cols)):
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise InputError(f"{where}: field '{key}.{name}' is {v!r}, expected a "
                                     f"non-negative whole number.")
                dims.append(v)
            if dims[0] * dims[1] != data.size:
                raise InputError(f"{where}: field '{key}' declares {rows}×{cols} but holds "
                                 f"{data.size} values.")
            if shape is not None and tuple(dims) != shape:
                raise InputError(f"{where}: field '{key}' is declared {rows}×{cols}, expected "
                                 f"{shape[0]}×{shape[1]}.")
            return data.reshape(dims[0], dims[1])
        return data
    return finite_array(node, where, key)


def _first_key(doc: dict, keys: tuple[str, ...]) -> str | None:
    for k in keys:
        if k in doc:
            return k
    return None


def read_camera(path: str | os.PathLike) -> CameraModel:
    """Read intrinsics: OpenCV FileStorage YAML (``%YAML:1.0`` or ``%YAML 1.2``) or ROS camera_info.

    Accepted keys: ``camera_matrix`` (or ``K``/``k``), ``distortion_coefficients`` (or
    ``dist_coeffs``, ``D``/``d``), ``image_width``/``image_height`` (or ``width``/``height``).
    """
    where = f"camera file '{path}'"
    doc = load_yaml(path, "camera")
    kkey = _first_key(doc, ("camera_matrix", "K", "k"))
    if kkey is None:
        raise InputError(f"{where}: missing field 'camera_matrix' (3×3 intrinsics).")
    K = _matrix_field(doc, kkey, where, (3, 3))
    if K.size != 9:
        raise InputError(f"{where}: field '{kkey}' has {K.size} values, expected 9 (3×3).")
    dkey = _first_key(doc, ("distortion_coefficients", "dist_coeffs", "D", "d"))
    if dkey is None:
        raise InputError(f"{where}: missing field 'distortion_coefficients' (OpenCV model, "
                         f"4, 5, 8, 12 or 14 values).")
    dist = _matrix_field(doc, dkey, where).reshape(-1)
    model = doc.get("distortion_model")
    if model is not None and model not in ("plumb_bob", "rational_polynomial"):
        raise InputError(f"{where}: distortion_model '{model}' is not supported, expected "
                         f"plumb_bob or rational_polynomial (OpenCV's model).")
    if dist.size not in VALID_DIST_COUNTS:
        raise InputError(f"{where}: field '{dkey}' has {dist.size} values, expected 4, 5, 8, 12 "
                         f"or 14 (OpenCV's distortion model).")
    # ROS camera_info: plumb_bob is k1 k2 p1 p2 k3, rational_polynomial adds k4 k5 k6. Fewer
    # values are the model with the last terms 0; more are terms the named model does not have
    # (an edited or mixed-up file), which would be used without a word.
    ros_count = {"plumb_bob": 5, "rational_polynomial": 8}.get(model)
    if ros_count is not None and dist.size > ros_count:
        raise InputError(f"{where}: field '{dkey}' has {dist.size} values but distortion_model "
                         f"'{model}' has at most {ros_count}, expected the two to agree.")
    size = []
    for keys in (("image_width", "width"), ("image_height", "height")):
        k = _first_key(doc, keys)
        if k is None:
            raise InputError(f"{where}: missing field '{keys[0]}' (pixels).")
        v = doc[k]
        if isinstance(v, str):  # a quoted number ("1280"), as other fields accept
            try:
                v = float(v.strip())
            except ValueError:
                pass
        if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                or v <= 0 or v != int(v)):
            raise InputError(f"{where}: field '{k}' is {v!r}, expected a positive whole number.")
        size.append(int(v))
    if dist.size == 0:
        dist = np.zeros(5)
    _check_plausible_intrinsics(K.reshape(3, 3), size[0], size[1], where)
    camera = CameraModel(K.reshape(3, 3), dist, size[0], size[1], source=str(path))
    check_distortion_invertible(camera, where)
    return camera


#: Smallest focal length accepted, as a fraction of the image width: below it the pinhole field
#: of view exceeds 160° (fx < (w/2)/tan 80°), which no lens OpenCV's pinhole model describes
#: (wide-angle lenses calibrated with it have fx of about w/4 and more) — typically a focal
#: length in millimetres written where pixels are expected.
MIN_FOCAL_PER_WIDTH = 0.5 / math.tan(math.radians(80.0))


#: A fold of the distortion model farther than this share of the half-diagonal from the
#: principal point is only warned about: polynomial fits often fold inside the image's edges
#: and corners, outside the area the calibration board covered (a wide-angle plumb_bob fit can
#: fold at 0.74 of it, 90 px from the left and right edges), and no flange is measured there;
#: a fold nearer the centre is a broken model.
FOLD_WARNING_SHARE = 0.5


def check_distortion_invertible(camera: CameraModel, where: str) -> None:
    """InputError when the lens model folds the image: two viewing directions mapped to one
    pixel (the Jacobian of the distortion changes sign) before a ray from the principal point
    leaves the image — no undistortion exists there, which a pose would only report as missing
    edges.  Typical causes: coefficients in another order or model, or a wild value.  A fold in
    the outer part (beyond ``FOLD_WARNING_SHARE`` of the half-diagonal) is a warning.

    Each of 72 rays from the optical axis is followed in 600 steps of the normalised radius, up
    to twice the pinhole radius of the farthest corner (barrel distortion pulls rays inwards),
    at most 3 (72°), until its pixel leaves the image.
    """
    if not camera.has_distortion:
        return
    w, h = camera.width, camera.height
    corners = camera.pinhole_normalize([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]])
    r_max = min(3.0, 2.0 * float(np.max(np.hypot(corners[:, 0], corners[:, 1]))))
    angles = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
    radii = np.linspace(0.0, r_max, 601)[1:]
    xn = (radii[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)[:, None, :])
    px, J = camera._distort_and_jacobian(xn.reshape(-1, 2))
    px = px.reshape(len(angles), len(radii), 2)
    det = (J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]).reshape(len(angles), len(radii))
    inside = ((px[..., 0] >= 0) & (px[..., 0] <= w - 1) & (px[..., 1] >= 0)
              & (px[..., 1] <= h - 1))
    # up to and including the first step outside the image, per ray
    left = np.cumsum(~inside, axis=1)
    visible = (left == 0) | ((left == 1) & ~inside)
    fold = visible & ~(det > 0)
    if not fold.any():
        return
    ray, step = np.argwhere(fold)[np.argmin(np.where(fold, radii[None, :], np.inf)[fold])]
    u, v = px[ray, step]
    centre = camera.K[:2, 2]
    share = math.hypot(u - centre[0], v - centre[1]) / (0.5 * math.hypot(w, h))
    text = (f"{where}: the distortion coefficients fold the image at pixel ({u:.0f}, {v:.0f}) "
            f"(normalised radius {radii[step]:.2f}): beyond it two viewing directions map to the "
            f"same pixel and no undistortion exists")
    if share > FOLD_WARNING_SHARE:
        logger.warning("%s; flanges imaged there cannot be measured.", text)
        return
    raise InputError(f"{text}, expected a lens model that is invertible over the image "
                     f"(coefficients in another order or model, or a wrong value?).")


def _check_plausible_intrinsics(K: np.ndarray, width: int, height: int, where: str) -> None:
    """InputError when ``K`` cannot belong to a ``width``×``height`` image (units, swaps)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (0.0 <= cx <= width and 0.0 <= cy <= height):
        raise InputError(f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) px lies outside "
                         f"the {width}×{height} image, expected it inside (pixels, origin at "
                         f"the top-left pixel).")
    f_min = MIN_FOCAL_PER_WIDTH * width
    for name, f in (("fx", fx), ("fy", fy)):
        if 0.0 < f < f_min:
            raise InputError(f"{where}: focal length {name} = {f:g} px is implausibly small for "
                             f"a {width} px wide image (a field of view over 160°), expected "
                             f"pixels (millimetres by mistake?).")
