"""Orchestration: a :class:`~flangecal.calib.session.Session` → a :class:`CalibrationResult`, and
the ``flangecal.result/1`` document.

Steps: the base link (tracker registration of both robots, a known matrix, or nothing when it is
estimated); the flange pose in every image; then either

- ``method="paper"``: eq. (1) per calibrate shot and the §2.2.4 fusion (with a known base link),
  or — tracker-free — the closed-form ``A_i X = Y B_i`` solution (Shah) from the paper's poses;
- ``method="ml"`` (default): the joint maximum-likelihood fit over all edge points
  (:mod:`flangecal.calib.joint`), started from the paper fusion (base link known) or from the
  closed form (tracker-free; after a motion check that names the missing motion);

and finally validation (§3.3) of every ``validate`` shot and the reprojection RMS of every shot
under the final model.

Convention
----------
Transforms ``a2b`` 4×4 in mm; covariances 6×6 over the left perturbation ``[rotvec (rad),
translation (mm)]``; reported 1σ in degrees and mm (conventions.md).
"""

from __future__ import annotations

import logging
import math
import time
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..errors import DegenerateError, DetectionError, InconsistentDataError, InputError
from ..geometry.transforms import (adjoint, invert_transform, log_pose, pose_std,
                                   rotvec_from_matrix, transform_errors)
from .closure import PaperFusion, paper_fusion
from .joint import (MIN_SHOTS_AFTER_EXCLUSION, SHOT_OUTLIER_M2, JointResult, ShotScreening,
                    joint_estimate, screen_shots)
from .session import Session, Shot, read_session
from .validation import model_tflange2cam, reprojection_rms_px, validate_shot

log = logging.getLogger(__name__)

RESULT_FORMAT = "flangecal.result/1"
METHODS = ("ml", "paper")
#: Tracker-free mode: the vision flange must rotate by at least this much about a second axis.
MIN_SECOND_AXIS_DEG = 1.0


@dataclass(frozen=True)
class ShotResult:
    """Per-shot outcome: the single-image pose and the reprojection RMS under the final model."""

    image: str
    role: str
    flange2cam: np.ndarray
    rms_px: float
    rms_px_single: float
    edge_offset_px: float
    missing_holes: tuple = ()
    weight: float | None = None
    cam2vflange_eq1: np.ndarray | None = None
    excluded: bool = False


@dataclass(frozen=True)
class CalibrationResult:
    """Everything ``flangecal calibrate`` reports.

    Parameters
    ----------
    method : str
        ``ml`` or ``paper``.
    cam2vflange, tbase2vbase : ndarray, shape (4, 4)
    cov_cam2vflange, cov_tbase2vbase : ndarray, shape (6, 6)
        Left-perturbation covariances ``[rad, mm]``.
    base_link_mode : str
        ``tracker``, ``matrix`` or ``estimate`` (how the session gives ``tbase2vbase``).
    shots : tuple of ShotResult
    validation : tuple of ShotValidation
    cov_cam2vflange_from_base_link : ndarray, shape (6, 6)
        Part of the hand-eye covariance due to the base link's uncertainty.
    joint : JointResult or None
    fusion : PaperFusion or None
    closed_form : dict or None
        Tracker-free: ``{"cam2vflange", "tbase2vbase"}`` of the closed-form A X = Y B solution
        (Shah, no refinement) from the single-image poses, for comparison.
    base_link : object or None
        The tracker registration (:class:`flangecal.metrology.base_link.BaseLinkResult`).
    screening : ShotScreening or None
        ``ml``: the leave-one-out test of the calibrate shots (:func:`screen_shots`); None when
        it did not run (fewer than ``MIN_SHOTS_AFTER_EXCLUSION + 1`` calibrate shots).
    excluded_shots : tuple of str
        Calibrate images left out of the joint fit as inconsistent with the others.
    skipped : tuple of dict
        With ``skip_failed_shots``: the shots whose image failed detection and were left out,
        ``{"image", "line", "role", "reason"}`` each (``line`` the shots.csv line).
    warnings : tuple of str
    seconds : float
    """

    method: str
    cam2vflange: np.ndarray
    tbase2vbase: np.ndarray
    cov_cam2vflange: np.ndarray
    cov_tbase2vbase: np.ndarray
    base_link_mode: str
    shots: tuple
    validation: tuple
    cov_cam2vflange_from_base_link: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    joint: JointResult | None = None
    fusion: PaperFusion | None = None
    closed_form: dict | None = None
    base_link: Any = None
    screening: ShotScreening | None = None
    excluded_shots: tuple = ()
    skipped: tuple = ()
    warnings: tuple = ()
    seconds: float = 0.0
    session_path: str = ""
    uncertainty: str = ""


# --------------------------------------------------------------------------------------------
def load_image(path: Path):
    """Read an image as 8-bit grey; InputError naming the file when it is not an image."""
    from ..vision.imageio import read_image

    return read_image(path, grayscale=True)


def default_pose_estimator(shot: Shot, session: Session, method: str):
    """The flange pose in one image: :func:`flangecal.vision.flange_pose.estimate_flange_pose`.

    A fit that fails for this image alone (too few edge points, e.g. a blurred image: the pose
    stage's DegenerateError) is raised as a DetectionError of the image, like a flange that is
    not found; DegenerateError stays for data sets that cannot determine the result."""
    from ..vision.flange_pose import estimate_flange_pose

    image = load_image(shot.path)
    session.camera.check_image_size(image.shape, shot.image)
    try:
        return estimate_flange_pose(image, session.camera, session.flange,
                                    method="paper" if method == "paper" else "refined",
                                    image_name=shot.image)
    except (DetectionError, DegenerateError) as exc:
        msg = str(exc)
        if shot.image not in msg:
            msg = f"image '{shot.image}' (shots line {shot.line}): {msg}"
        elif isinstance(exc, DetectionError):
            raise
        raise DetectionError(msg) from None


def _edge_offset_priors(poses, flange) -> np.ndarray:
    """(N, 2) ``(mean, 1σ)`` per shot for the joint fit's edge offsets: where the single image
    held its offset (lit bores, ``edge_offset_held``: at the rim's blur's prediction, or 0 for
    a linear camera), that value and its
    σ, so that the joint fit does not free what the image could not fit; NaN elsewhere."""
    from ..vision.flange_pose import predicted_offset_std_px

    out = np.full((len(poses), 2), np.nan)
    for j, p in enumerate(poses):
        if getattr(p, "edge_offset_held", False):
            out[j] = (float(p.edge_offset_px), predicted_offset_std_px(flange))
    return out


def tracker_base_link(session: Session, allow_inconsistent: bool = False):
    """``tbase2vbase`` and its covariance from the session's two tracker files; a registration
    with residuals no real arm produces raises InconsistentDataError unless
    ``allow_inconsistent``."""
    from ..metrology.base_link import base_link
    from ..metrology.plausibility import check_readings_agree, check_registration_plausible
    from ..metrology.registration import estimate_base2tracker
    from ..metrology.tracker_io import read_tracker
    from ..robots.kinematics import read_kinematics

    spec = session.base_link.tracker
    results = {}
    for name, path in (("target", spec.target), ("vision", spec.vision)):
        data = read_tracker(path, session.pose_format)
        kin = session.robots[name].kinematics
        if data.q is not None and data.flange2base is None and kin is None:
            raise InputError(f"session file '{session.path}': tracker file '{path}' has joint "
                             f"readings only, so field 'robots.{name}.kinematics' is needed "
                             f"(a kinematics file or a preset such as abb_irb1400).")
        model = read_kinematics(kin) if (kin is not None and data.q is not None) else None
        check_readings_agree(data, model, allow_inconsistent)
        results[name] = estimate_base2tracker(data, model, "points",
                                              spec.smr_in_flange.get(name))
        check_registration_plausible(results[name], allow_inconsistent)
    return base_link(results["target"], results["vision"])


def check_tracker_free_motion(vflange2vbase: Sequence, images: Sequence[str] = ()) -> None:
    """Refuse (DegenerateError naming the missing motion) unless A X = Y B can be solved.

    ``cam2vflange`` and ``tbase2vbase`` are both determined only when the vision robot's flange
    rotates between shots about at least two different axes (the relative rotations
    ``R_iᵀ R_j`` must span two directions by at least ``MIN_SECOND_AXIS_DEG``), with at least three
    shots.
    """
    V = np.asarray(vflange2vbase, dtype=np.float64).reshape(-1, 4, 4)
    n = V.shape[0]
    if n < 3:
        raise DegenerateError(f"tracker-free calibration (tbase2vbase: estimate) needs at least 3 "
                              f"calibrate shots with the vision robot in different orientations, "
                              f"found {n}.")
    R = V[:, :3, :3]
    rel = np.concatenate([rotvec_from_matrix(np.swapaxes(R[i:i + 1], 1, 2) @ R[i + 1:])
                          .reshape(-1, 3) for i in range(n - 1)])
    angles = np.degrees(np.linalg.norm(rel, axis=1))
    if angles.max() < MIN_SECOND_AXIS_DEG:
        raise DegenerateError(f"tracker-free calibration: the vision robot's flange does not "
                              f"rotate between shots (largest relative rotation {angles.max():.3f}°); "
                              f"rotate it about two different axes by several degrees.")
    # Second principal rotation magnitude of the relative rotation vectors (deg).
    sv = np.degrees(np.linalg.svd(rel, compute_uv=False)) / math.sqrt(len(rel))
    principal = np.linalg.svd(rel, full_matrices=False)[2][0]
    axis_vf = np.round(principal, 2).tolist()
    if sv[1] < MIN_SECOND_AXIS_DEG / 2 or np.max(np.linalg.norm(
            np.cross(rel, principal), axis=1)) < math.radians(MIN_SECOND_AXIS_DEG):
        raise DegenerateError(f"tracker-free calibration: all the vision robot's rotations between "
                              f"shots are about one axis ({axis_vf} in the vision flange frame); "
                              f"rotate it about a second axis by at least "
                              f"{MIN_SECOND_AXIS_DEG:g}° (better 10° or more).")


def _closed_form(V, T, F, refine: bool):
    """``(cam2vflange, tbase2vbase)`` from ``A_i X = Y B_i`` on the single-image poses (Shah's
    closed form; with ``refine`` HANDEYE's pose-space least squares after it)."""
    from .handeye import dual_robot_poses, solve_axyb

    A, B = dual_robot_poses(V, T, F)
    # HANDEYE's dual-robot form: A_i X = Y B_i with X = tbase2vbase, Y = cam2vflange.
    tbase2vbase, cam2vflange = solve_axyb(A, B, method="shah", refine=refine,
                                         noise_side=("left", "right"))
    return cam2vflange, tbase2vbase


def _paper_covariance(fusion: PaperFusion, poses, T, V, Y, Y_cov, session: Session) -> np.ndarray:
    """First-order covariance of the fused eq. (1) (the weighted mean of the per-shot values).

    Per shot ``X_i = inv(V_i) Y T_i inv(F_i)``: a left error ``c`` of ``F_i`` moves ``X_i`` by
    ``−Ad(X_i) c``, of ``T_i`` by ``Ad(inv(V_i) Y) c``, of ``Y`` by ``Ad(inv(V_i)) c``, of ``V_i``
    by ``−Ad(inv(V_i)) c``. Image and target-reading errors are independent per shot; the base
    link is common; the vision reading is common to shots taken from one vision pose.
    """
    k = fusion.weights / fusion.weights.sum()
    c6s = [getattr(p, "cov6", None) for p in poses]
    if any(c is None or not np.all(np.isfinite(c)) for c in c6s):
        return _empirical_paper_covariance(fusion, V, Y_cov)
    sig_t = np.diag(session.robots["target"].noise.sigma6() ** 2)
    sig_v = np.diag(session.robots["vision"].noise.sigma6() ** 2)
    cov = np.zeros((6, 6))
    common_Y = np.zeros((6, 6))
    v_groups: dict[bytes, np.ndarray] = {}
    for i, p in enumerate(poses):
        Xi = fusion.per_shot[i]
        Vi_inv = invert_transform(V[i])
        a_f = adjoint(Xi)
        a_t = adjoint(Vi_inv @ Y)
        a_v = adjoint(Vi_inv)
        c6 = np.asarray(p.cov6, dtype=np.float64)
        cov += k[i] ** 2 * (a_f @ c6 @ a_f.T + a_t @ sig_t @ a_t.T)
        common_Y += k[i] * a_v
        key = np.round(V[i], 9).tobytes()
        v_groups[key] = v_groups.get(key, np.zeros((6, 6))) + k[i] * a_v
    if Y_cov is not None:
        cov += common_Y @ Y_cov @ common_Y.T
    for G in v_groups.values():
        cov += G @ sig_v @ G.T
    return 0.5 * (cov + cov.T)


def _empirical_paper_covariance(fusion: PaperFusion, V, Y_cov) -> np.ndarray:
    """Covariance of the fused eq. (1) from the scatter of the per-shot values (used when the
    single-image poses carry no covariance, as the paper's closed-form poses do not).

    The weighted mean of N values with weights ``w`` (Σw = 1) and a common unknown scatter ``S``
    (estimated from the weighted spread, ``S = Σ w_i e_i e_iᵀ / (1 − Σ w_i²)``) has covariance
    ``Σ w_i² · S``; the base link's covariance, common to all shots and invisible in the scatter,
    is added through ``Ad(inv(V))``. NaN with a single shot.
    """
    n = len(fusion.per_shot)
    if n < 2:
        return np.full((6, 6), np.nan)
    w = fusion.weights / fusion.weights.sum()
    E = np.stack([log_pose(Xi, fusion.cam2vflange) for Xi in fusion.per_shot])
    s2 = float(np.sum(w ** 2))
    S = (E * w[:, None]).T @ E / max(1.0 - s2, 1e-12)
    cov = s2 * S
    if Y_cov is not None:
        A = sum(wi * adjoint(invert_transform(Vi)) for wi, Vi in zip(w, V))
        cov = cov + A @ np.asarray(Y_cov) @ A.T
    return 0.5 * (cov + cov.T)


def calibrate(session: Session | str | Path, method: str = "ml",
              pose_estimator: Callable | None = None,
              allow_inconsistent: bool = False,
              reading_noise: str = "estimate",
              skip_failed_shots: bool = False) -> CalibrationResult:
    """Calibrate ``cam2vflange`` (and ``tbase2vbase``) from a session, and validate.

    Parameters
    ----------
    session : Session or path
        A parsed session or the path of a ``session.yaml``.
    method : {"ml", "paper"}
        The joint maximum-likelihood estimate (default) or the paper's chain and fusion.
    pose_estimator : callable, optional
        ``f(shot, session, method) -> FlangePose``-like object (attributes ``flange2cam``,
        ``cov6``, ``observation``, ``edge_offset_px``, ``rms_px``, ``missing_holes``); default
        reads the image and calls :func:`flangecal.vision.flange_pose.estimate_flange_pose`.
    allow_inconsistent : bool
        Return a result (with warnings) even when a shot contradicts the chain by more than
        ``SHOT_GROSS_SIGMA`` (``ml``) or the paper's chain (with a known base link) reprojects
        a calibrate shot worse than ``PAPER_GROSS_RMS_PX``; by default that raises
        InconsistentDataError.
    reading_noise : {"estimate", "declared"}
        ``ml``: scale each moving robot's declared reading noise by the factor the shots support
        (default; :func:`flangecal.calib.joint.noise_components`, with 9 or more calibrate
        shots), or use the session's ``robots.*.noise`` as given.
    skip_failed_shots : bool
        Leave out shots whose image fails detection (:class:`DetectionError`), with a warning
        each, listed in ``skipped``; the calibration then stands or falls with the remaining
        shots (the motion and degeneracy checks apply to them). By default a failed image stops
        the run: a metrology tool does not drop data silently.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    InputError, DetectionError, DegenerateError, InconsistentDataError
        One sentence naming the file / image / field and what was expected.
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise InputError(f"method '{method}' is unknown, expected 'ml' or 'paper'.")
    if not isinstance(session, Session):
        session = read_session(session)
    estimator = pose_estimator or default_pose_estimator
    warnings: list[str] = []
    mode = session.base_link.mode

    # -- base link ----------------------------------------------------------------------------
    link_result = None
    Y0, Y_cov = None, None
    if mode == "tracker":
        link_result = tracker_base_link(session, allow_inconsistent)
        Y0, Y_cov = link_result.tbase2vbase, link_result.cov
        warnings += list(getattr(link_result, "warnings", []))
    elif mode == "matrix":
        Y0, Y_cov = session.base_link.matrix, session.base_link.cov

    # -- flange poses ---------------------------------------------------------------------------
    poses, kept, skipped = [], [], []
    for s in session.shots:
        try:
            poses.append(estimator(s, session, method))
            kept.append(s)
        except DetectionError as exc:
            if not skip_failed_shots:
                raise
            reason = _detection_reason(str(exc), s.image)
            skipped.append({"image": s.image, "line": s.line, "role": s.role, "reason": reason})
            warnings.append(f"image '{s.image}' (shots line {s.line}, {s.role} shot) left out: "
                            f"{reason}")
    if skipped:
        session = replace(session, shots=tuple(kept))
        if not any(s.role == "calibrate" for s in kept):
            raise DegenerateError(f"no calibrate shot is left: all "
                                  f"{sum(k['role'] == 'calibrate' for k in skipped)} failed "
                                  f"detection (first: image '{skipped[0]['image']}', shots line "
                                  f"{skipped[0]['line']}: {skipped[0]['reason']})")
    cal = [i for i, s in enumerate(session.shots) if s.role == "calibrate"]
    from ..vision.flange_pose import pose_notes

    for i, p in enumerate(poses):
        if getattr(p, "missing_holes", ()):
            warnings.append(f"image '{session.shots[i].image}': holes not found: "
                            f"{', '.join(p.missing_holes)}.")
        warnings.extend(pose_notes(p, image=session.shots[i].image))
    F = np.stack([np.asarray(poses[i].flange2cam, dtype=np.float64) for i in cal])
    T = np.stack([session.shots[i].tflange2tbase for i in cal])
    V = np.stack([session.shots[i].vflange2vbase for i in cal])

    # -- start / paper result -----------------------------------------------------------------
    fusion = None
    closed = None
    if mode == "estimate":
        check_tracker_free_motion(V, [session.shots[i].image for i in cal])
        X_cf, Y_cf = _closed_form(V, T, F, refine=False)
        closed = {"cam2vflange": X_cf, "tbase2vbase": Y_cf}
        X_start, Y_start = _closed_form(V, T, F, refine=True)
    else:
        fusion = paper_fusion(F, T, V, Y0, session.camera, session.flange.outer_radius)
        X_start, Y_start = fusion.cam2vflange, Y0

    joint = None
    screening = None
    used = cal
    excluded_shots: tuple = ()
    excluded_idx: set = set()
    cov_X_base = np.zeros((6, 6))
    if method == "paper":
        X, Y = X_start, Y_start
        if mode == "estimate":
            from .handeye import dual_robot_poses, solve_axyb

            A, B = dual_robot_poses(V, T, F)
            # HANDEYE's form: A_i X = Y B_i with X = tbase2vbase, Y = cam2vflange.
            Y, X = solve_axyb(A, B, method="shah", refine=False)
            closed = {"cam2vflange": X, "tbase2vbase": Y}
            # Shah's closed form has no covariance of its own: take the one of the pose-space
            # least-squares solution next to it (same data, linearised).
            info = solve_axyb(A, B, method="shah", refine=True, return_info=True,
                              noise_side=("left", "right"))[2]
            cov12 = np.asarray(info.get("covariance", np.full((12, 12), np.nan)))
            cov_Y, cov_X = cov12[:6, :6], cov12[6:, 6:]
            uncertainty = ("closed-form A X = Y B (Shah) from the paper's poses; covariance of "
                           "the pose-space least-squares A X = Y B solution (linearised)")
        else:
            cov_X = _paper_covariance(fusion, [poses[i] for i in cal], T, V, Y, Y_cov, session)
            cov_Y = np.zeros((6, 6)) if Y_cov is None else np.asarray(Y_cov)
            if Y_cov is not None:
                no_y = _paper_covariance(fusion, [poses[i] for i in cal], T, V, Y, None, session)
                cov_X_base = cov_X - no_y
            if np.all(np.isfinite(cov_X)) and all(
                    getattr(poses[i], "cov6", None) is not None
                    and np.all(np.isfinite(poses[i].cov6)) for i in cal):
                uncertainty = ("linearised propagation of the single-image covariances, the "
                               "reading noise and the base link's covariance through eq. (1) "
                               "and the fusion")
            else:
                uncertainty = ("scatter of the per-shot eq. (1) values around the fused value "
                               "(the paper's poses carry no covariance), plus the base link's "
                               "covariance")
    else:
        base_mode = {"estimate": "free", "tracker": "prior",
                     "matrix": "prior" if Y_cov is not None else "fixed"}[mode]
        obs = [poses[i].observation for i in cal]
        if any(o is None for o in obs):
            raise InputError("the ml method needs the edge observations of every calibrate shot; "
                             "the pose estimator returned none.")
        cov6 = None
        if all(getattr(poses[i], "cov6", None) is not None for i in cal):
            cov6 = np.stack([np.asarray(poses[i].cov6, dtype=np.float64) for i in cal])
        keep = np.ones(len(cal), dtype=bool)
        if cov6 is not None and np.all(np.isfinite(cov6)) \
                and len(cal) > MIN_SHOTS_AFTER_EXCLUSION:
            screening = screen_shots(F, cov6, T, V, X_start, Y_start, base_link=base_mode,
                                     tbase2vbase_cov=Y_cov,
                                     target_noise=session.robots["target"].noise,
                                     vision_noise=session.robots["vision"].noise)
            warnings += _screening_messages(screening, [session.shots[i] for i in cal],
                                            allow_inconsistent)
            keep = screening.keep
            if not keep.all():
                X_start = screening.cam2vflange
                if mode == "estimate":
                    Y_start = screening.tbase2vbase
                    check_tracker_free_motion(V[keep])
        used = [i for i, k in zip(cal, keep) if k]
        excluded_idx = {i for i, k in zip(cal, keep) if not k}
        excluded_shots = tuple(session.shots[i].image for i in sorted(excluded_idx))
        joint = joint_estimate(
            [o for o, k in zip(obs, keep) if k], T[keep], V[keep], X_start, Y_start,
            base_link=base_mode, tbase2vbase_cov=Y_cov,
            edge_offsets0=[float(poses[i].edge_offset_px) for i in used],
            edge_offset_priors=_edge_offset_priors([poses[i] for i in used], session.flange),
            target_noise=session.robots["target"].noise,
            vision_noise=session.robots["vision"].noise,
            measured_tflange2cam=F[keep], measured_cov6=None if cov6 is None else cov6[keep],
            reading_noise=reading_noise)
        X, Y = joint.cam2vflange, joint.tbase2vbase
        cov_X, cov_Y = joint.cov_cam2vflange, joint.cov_tbase2vbase
        cov_X_base = joint.cov_cam2vflange_from_base_link
        uncertainty = ("linearised covariance (JᵀJ)⁻¹ of the joint edge-point fit, readings' "
                       "noise and base-link prior included")
        a_t, a_v = joint.reading_noise_scale
        if (a_t, a_v) != (1.0, 1.0) or tuple(joint.image_sigma_scales) != (1.0, 1.0):
            tn, vn = joint.target_noise, joint.vision_noise
            uncertainty += (f"; reading noise estimated from the shots: target "
                            f"{tn.rotation_deg:.2g}° / {tn.translation_mm:.2g} mm ({a_t:.2g}× "
                            f"declared), vision {vn.rotation_deg:.2g}° / "
                            f"{vn.translation_mm:.2g} mm ({a_v:.2g}× declared); single-image σ "
                            f"× {joint.image_sigma_scales[0]:.2f} (rotation) / "
                            f"{joint.image_sigma_scales[1]:.2f} (translation)")
        if joint.noise_level_inflation is not None:
            uncertainty += ("; with the uncertainty of these estimated noise levels (posterior "
                            "means of the variances)")
        if joint.image_pose_sigma is not None:
            r_deg, t_mm = joint.image_pose_sigma
            uncertainty += (f"; per-image pose error {r_deg:.4f}° / {t_mm:.4f} mm (1σ, estimated "
                            f"from the shots' consistency with the chain)")
        if joint.cov_scale > 1.0:
            uncertainty += f", scaled by the variance factor {joint.cov_scale:.2f}"
        if joint.variance_factor > 4.0:
            ratio = math.sqrt(joint.variance_factor)
            warnings.append(f"the joint fit's edge residuals are {ratio:.1f}× "
                            f"the single-image noise: the robot readings, the base link or the "
                            f"flange model disagree with the images.")

    # -- validation and per-shot RMS ------------------------------------------------------------
    validations = []
    shots_out = []
    cal_index = {i: j for j, i in enumerate(cal)}
    joint_index = {i: j for j, i in enumerate(used)}
    for i, (s, p) in enumerate(zip(session.shots, poses)):
        model_pose = model_tflange2cam(X, Y, s.tflange2tbase, s.vflange2vbase)
        delta = float(p.edge_offset_px) if np.isfinite(p.edge_offset_px) else 0.0
        if joint is not None and i in joint_index:
            delta = float(joint.edge_offsets_px[joint_index[i]])
        rms = reprojection_rms_px(p.observation, model_pose, delta) \
            if p.observation is not None else float("nan")
        weight = None
        eq1 = None
        if fusion is not None and i in cal_index:
            weight = float(fusion.weights[cal_index[i]])
            eq1 = fusion.per_shot[cal_index[i]]
        shots_out.append(ShotResult(s.image, s.role, np.asarray(p.flange2cam), rms,
                                    float(getattr(p, "rms_px", float("nan"))), delta,
                                    tuple(getattr(p, "missing_holes", ())), weight, eq1,
                                    excluded=i in excluded_idx))
        if s.role == "validate":
            validations.append(validate_shot(s.image, p.flange2cam, s.tflange2tbase,
                                             s.vflange2vbase, X, Y))
    if joint is not None:
        warnings += _consistency_warnings(joint, [session.shots[i] for i in used],
                                          [poses[i] for i in used])
        _refuse_gross_inconsistency(joint, [session.shots[i] for i in used], session,
                                    allow_inconsistent, warnings)
    elif fusion is not None:
        if not np.all(np.isfinite(cov_X)):
            warnings.append(f"the paper method's uncertainty is unknown: its poses carry no "
                            f"covariance and {len(cal)} calibrate shot(s) give no scatter to "
                            f"state it by; use more shots, or --method ml.")
        cal_shots = [session.shots[i] for i in cal]
        _refuse_gross_reprojection(cal_shots, [shots_out[i].rms_px for i in cal], fusion.per_shot,
                                   session, allow_inconsistent, warnings,
                                   _paper_gross_bound_px(session, cal_shots,
                                                         [poses[i].flange2cam for i in cal]))
    return CalibrationResult(
        method=method, cam2vflange=X, tbase2vbase=Y, cov_cam2vflange=np.asarray(cov_X),
        cov_tbase2vbase=np.asarray(cov_Y), base_link_mode=mode, shots=tuple(shots_out),
        validation=tuple(validations), cov_cam2vflange_from_base_link=cov_X_base, joint=joint,
        fusion=fusion, closed_form=closed, base_link=link_result, screening=screening,
        excluded_shots=excluded_shots, skipped=tuple(skipped), warnings=tuple(warnings),
        seconds=time.perf_counter() - t0, session_path=str(session.path), uncertainty=uncertainty)


def _detection_reason(message: str, image: str) -> str:
    """A DetectionError's sentence without its leading ``image '…' (shots line N):``."""
    prefix = re.compile(r"^image '" + re.escape(image) + r"'( \(shots line \d+\))?: ")
    return prefix.sub("", message, count=1)


#: A shot is flagged when the joint model reprojects it this many times worse than its own fit.
SHOT_RMS_RATIO_WARN = 3.0
#: ... and the model RMS exceeds this (px).
SHOT_RMS_WARN_PX = 0.5
#: A shot whose single-image pose is this far from the chain (Mahalanobis², 99.9 % of χ²(6)).
SHOT_DISCREPANCY_WARN = 22.5
#: A fitted reading error beyond this many σ of the reading noise is flagged.
READING_SIGMA_WARN = 5.0


#: A shot this many σ (√Mahalanobis²) from the chain is a gross error, not noise: no result.
SHOT_GROSS_SIGMA = 30.0


def _inconsistent(msg: str, allow: bool, warnings: list[str]) -> None:
    """Data that contradict each other beyond noise (``msg``, one sentence without its end):
    InconsistentDataError, or with ``allow`` (``--allow-inconsistent``) a warning."""
    if not allow:
        raise InconsistentDataError(msg + ", or pass --allow-inconsistent to get a result anyway.")
    warnings.append(msg + "; the result was written because --allow-inconsistent was given.")


def _refuse_gross_inconsistency(joint: JointResult, shots: Sequence[Shot], session: Session,
                                allow: bool, warnings: list[str]) -> None:
    """Raise InconsistentDataError when the worst shot is a gross error (a mistyped reading, a
    wrong pose_format, a wrong base link): the fitted transforms would be wrong by millimetres."""
    m = np.asarray(joint.shot_discrepancy, dtype=np.float64)
    if m.size == 0 or not np.any(np.isfinite(m)):
        return
    j = int(np.nanargmax(m))
    z = math.sqrt(max(float(m[j]), 0.0))
    if z <= SHOT_GROSS_SIGMA:
        return
    s = shots[j]
    msg = (f"image '{s.image}' (shots line {s.line}) disagrees with the calibrated chain by "
           f"{z:.0f}σ of the readings' and the image's noise, far beyond noise: check its robot "
           f"readings (pose_format '{session.pose_format}'), the base link and the image")
    _inconsistent(msg, allow, warnings)


#: The paper's chain (eq. (1) and the fusion, with a known base link; its poses carry no
#: covariance to judge a shot by) reprojecting a calibrate shot's edges worse than this (px
#: RMS, for a focal length of ``PAPER_GROSS_FOCAL_PX``, scaled with it) is a gross error:
#: simulated paper cells (1600 px) give 0.3–4.4 px (the paper method's one-image pose errors),
#: a 100 mm typo in one reading 128–131 px, swapped robots or images 500–800 px. Tracker-free,
#: the closed form spreads a typo over all shots (53 px worst against up to 13 px without it),
#: too close for a bound: there only ``ml`` screens the shots.
PAPER_GROSS_RMS_PX = 20.0
PAPER_GROSS_FOCAL_PX = 1600.0
#: ... or, when the declared reading noise is coarse, this many times the image displacement
#: that noise alone gives a shot (both robots' translation and rotation σ at their reach).
PAPER_GROSS_READING_SIGMAS = 10.0


def _paper_gross_bound_px(session: Session, shots: Sequence[Shot], flange2cams) -> float:
    """The reprojection RMS (px) beyond which a calibrate shot of the paper chain is a gross
    error: ``PAPER_GROSS_RMS_PX`` at ``PAPER_GROSS_FOCAL_PX`` scaled by the camera's focal
    length, or ``PAPER_GROSS_READING_SIGMAS`` times the declared reading noise's displacement
    at the flange's distance, whichever is larger."""
    def median_distance(transforms) -> float:
        return float(np.median([np.linalg.norm(np.asarray(T)[:3, 3]) for T in transforms]))

    focal = float(np.sqrt(session.camera.K[0, 0] * session.camera.K[1, 1]))
    distance = median_distance(flange2cams)
    var_mm = 0.0
    for name, readings in (("target", [s.tflange2tbase for s in shots]),
                           ("vision", [s.vflange2vbase for s in shots])):
        noise = session.robots[name].noise
        reach = median_distance(readings)
        var_mm += noise.translation_mm ** 2 + (math.radians(noise.rotation_deg) * reach) ** 2
    reading_px = focal * math.sqrt(var_mm) / max(distance, 1.0)
    return max(PAPER_GROSS_RMS_PX * focal / PAPER_GROSS_FOCAL_PX,
               PAPER_GROSS_READING_SIGMAS * reading_px)


def _refuse_gross_reprojection(shots: Sequence[Shot], rms_px: Sequence[float], per_shot,
                               session: Session, allow: bool, warnings: list[str],
                               bound: float) -> None:
    """The paper chain's gross-error check: InconsistentDataError (unless ``allow``) when it
    reprojects a calibrate shot's edges worse than ``bound`` px (:func:`_paper_gross_bound_px`).
    The message names the shot whose own eq. (1) value ``per_shot`` is farthest from the
    others' (the fusion spreads one bad shot's error over the rest, so the worst reprojected
    shot need not be it)."""
    rms = np.array([float(r) if r is not None else np.nan for r in rms_px], dtype=np.float64)
    if rms.size == 0 or not np.any(np.isfinite(rms)):
        return
    j = int(np.nanargmax(rms))
    if not rms[j] > bound:
        return
    worst = shots[j]
    n_over = int(np.count_nonzero(rms > bound))
    msg = (f"the paper chain fused from the calibrate shots reprojects the flange of image "
           f"'{worst.image}' (shots line {worst.line}) with RMS {rms[j]:.0f} px"
           f"{f' ({n_over - 1} other shot(s) beyond the bound too)' if n_over > 1 else ''}, "
           f"beyond the {bound:.0f} px no consistent data reach")
    if len(per_shot) >= 3:
        # each shot's median distance to the others' eq. (1) values (1° ~ 10 mm)
        dist = np.array([[transform_errors(a, b) for b in per_shot] for a in per_shot])
        score = dist[..., 0] + dist[..., 1] / 10.0
        np.fill_diagonal(score, np.nan)
        k = int(np.nanargmax(np.nanmedian(score, axis=1)))
        rot = float(np.median(np.delete(dist[k, :, 0], k)))
        mm = float(np.median(np.delete(dist[k, :, 1], k)))
        s = shots[k]
        msg += (f"; the shot whose own eq. (1) hand-eye value is farthest from the others' is "
                f"'{s.image}' (shots line {s.line}: {rot:.2f}° / {mm:.1f} mm from them): check "
                f"its robot readings (pose_format '{session.pose_format}') and image, and the "
                f"base link")
    else:
        msg += (f": check the shots' robot readings (pose_format '{session.pose_format}'), the "
                f"images and the base link")
    _inconsistent(msg, allow, warnings)


def _describe_discrepancy(e) -> str:
    """``spin … °, tilt … °, position … mm`` of a flange-frame discrepancy ``[rotvec, mm]``."""
    return (f"spin about the normal {math.degrees(abs(float(e[2]))):.3f}°, tilt "
            f"{math.degrees(float(np.hypot(e[0], e[1]))):.3f}°, position "
            f"{float(np.linalg.norm(e[3:])):.3f} mm")


def _screening_messages(screening: ShotScreening, shots: Sequence[Shot],
                        allow: bool) -> list[str]:
    """Warnings for the shots the leave-one-out test excluded; InconsistentDataError when more
    shots disagree than can be left out (unless ``allow``)."""
    out = []
    n_kept = int(np.count_nonzero(screening.keep))
    for j in screening.excluded:
        s = shots[j]
        z = math.sqrt(max(float(screening.discrepancy_m2[j]), 0.0))
        out.append(f"image '{s.image}' (shots line {s.line}) was left out of the calibration: its "
                   f"flange pose disagrees with the chain fitted to the other {n_kept} shots by "
                   f"{z:.1f}σ ({_describe_discrepancy(screening.discrepancy[j])}); check its "
                   f"image and its robot readings.")
    if screening.unresolved:
        bad = [j for j in np.argsort(-screening.discrepancy_m2)
               if screening.keep[j] and screening.discrepancy_m2[j] > SHOT_OUTLIER_M2]
        names = ", ".join(f"'{shots[j].image}' (line {shots[j].line}, "
                          f"{math.sqrt(float(screening.discrepancy_m2[j])):.0f}σ)" for j in bad)
        msg = (f"the calibrate shots cannot be reconciled: after leaving out "
               f"{len(screening.excluded)} of {len(shots)} shots, {names} still disagree with "
               f"the others beyond noise; check the robot readings (pose_format), the base link "
               f"and the images")
        _inconsistent(msg, allow, out)
    return out


def _consistency_warnings(joint: JointResult, shots: Sequence[Shot], poses) -> list[str]:
    """Shots that the joint model does not explain: a wrong reading, a moved camera, a bad image."""
    out = []
    if joint.image_pose_capped:
        out.append("the shots disagree with the chain far beyond their noise (per-image pose "
                   "error at its limit): a wrong robot reading, a camera that moved on its "
                   "flange, or a wrong base link.")
    for j, (s, p) in enumerate(zip(shots, poses)):
        single = float(getattr(p, "rms_px", float("nan")))
        rms = float(joint.rms_px[j])
        if np.isfinite(single) and rms > SHOT_RMS_WARN_PX and rms > SHOT_RMS_RATIO_WARN * single:
            out.append(f"image '{s.image}' (shots line {s.line}): the calibrated chain reprojects "
                       f"its flange with RMS {rms:.2f} px against {single:.2f} px for the image "
                       f"alone; its robot readings or its flange pose disagree with the other "
                       f"shots.")
        m = float(joint.shot_discrepancy[j])
        if np.isfinite(m) and m > SHOT_DISCREPANCY_WARN:
            out.append(f"image '{s.image}' (shots line {s.line}): its flange pose disagrees with "
                       f"the calibrated chain by {math.sqrt(m):.1f}σ (readings' noise and the "
                       f"image's own uncertainty); check this shot's robot readings and image.")
        for k, robot in ((0, "target"), (6, "vision")):
            z = float(np.max(np.abs(joint.reading_errors_sigma[j, k:k + 6])))
            if z > READING_SIGMA_WARN:
                out.append(f"image '{s.image}' (shots line {s.line}): the {robot} robot's reading "
                           f"needed a correction of {z:.1f}σ of its noise "
                           f"(robots.{robot}.noise); check the reading or the noise level.")
    return out


# --------------------------------------------------------------------------------------------
def _std(a2b, cov) -> dict:
    s = pose_std(a2b, cov)
    return {"rotation_deg": s["rotation_deg"], "translation_mm": s["translation_mm"],
            "rotation_deg_xyz": s["rotation_deg_xyz"],
            "translation_mm_xyz": s["translation_mm_xyz"]}


def _cam2vflange_source(result: CalibrationResult) -> str:
    """How ``cam2vflange``'s 1σ was obtained: the paper method's fusion without single-image
    covariances states the scatter of its per-shot values."""
    return ("scatter of the per-shot values" if result.uncertainty.startswith("scatter")
            else "linearised covariance")


def _tbase2vbase_source(result: CalibrationResult) -> str:
    """How ``tbase2vbase``'s 1σ was obtained: the tracker registration's, the session's own
    (a known matrix; the ml fit may refine it within it) or the fit's."""
    if result.base_link_mode == "matrix" and result.method == "paper":
        return "as given in the session (tbase2vbase.std or cov)"
    if result.base_link_mode == "tracker" and result.method == "paper":
        return "linearised covariance of the tracker registration"
    return "linearised covariance"


def _finite_or_none(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _inflation_document(joint: JointResult) -> dict | None:
    """Posterior mean over estimate of each estimated variance (``joint.noise_level_inflation``):
    readings, the images' rotation and translation, the per-image pose error."""
    infl = joint.noise_level_inflation
    if infl is None:
        return None
    c_r, c_t = joint.image_sigma_scales
    image = np.asarray(infl["image"])
    return {"target_reading": infl["target"], "vision_reading": infl["vision"],
            "image_rotation": float(image[0, 0]) / c_r ** 2,
            "image_translation": float(image[3, 3]) / c_t ** 2,
            "image_pose_rotation": infl["rotation"], "image_pose_translation": infl["translation"]}


def result_document(result: CalibrationResult) -> dict:
    """The ``flangecal.result/1`` document (formats.md), plus documented extra keys.

    Required keys: ``format``, ``cam2vflange``, ``tbase2vbase`` (4×4 lists, mm), ``std``
    (``{"cam2vflange": {"rotation_deg", "translation_mm"}, "tbase2vbase": {...}}``), ``cov``
    (6×6 each, ``[rad, mm]`` left perturbation), ``method``, ``shots`` (``image``, ``role``,
    ``flange2cam``, ``rms_px``), ``validation`` (``image``, ``normal_error_deg``,
    ``rotation_error_deg``, ``position_error_mm``). Extras: ``base_link`` (how it was obtained),
    ``uncertainty``, ``cov_convention``, ``cov_cam2vflange_from_base_link``, per-shot
    ``rms_px_single``, ``edge_offset_px``, ``weight``, ``missing_holes``, ``excluded`` (a shot left
    out by the screening), ``closed_form``, ``joint`` (fit statistics, the reading noise used and
    its factor on the declaration, the single-image σ scale), ``screening`` (left-out images and
    every calibrate shot's leave-one-out σ), ``warnings``, ``seconds``, ``session``.
    """
    doc: dict = {
        "format": RESULT_FORMAT,
        "method": result.method,
        "cam2vflange": np.asarray(result.cam2vflange).tolist(),
        "tbase2vbase": np.asarray(result.tbase2vbase).tolist(),
        "std": {"cam2vflange": _std(result.cam2vflange, result.cov_cam2vflange)
                | {"source": _cam2vflange_source(result)},
                "tbase2vbase": _std(result.tbase2vbase, result.cov_tbase2vbase)
                | {"source": _tbase2vbase_source(result)}},
        "cov": {"cam2vflange": np.asarray(result.cov_cam2vflange).tolist(),
                "tbase2vbase": np.asarray(result.cov_tbase2vbase).tolist()},
        "cov_convention": "left perturbation [rotation vector rad, translation mm] in the "
                          "destination frame: a2b_true = exp(delta) @ a2b",
        "uncertainty": result.uncertainty,
        "base_link": result.base_link_mode,
        "cov_cam2vflange_from_base_link":
            np.asarray(result.cov_cam2vflange_from_base_link).tolist(),
        "shots": [],
        "validation": [],
        "warnings": list(result.warnings),
        "seconds": round(float(result.seconds), 3),
        "session": result.session_path,
    }
    for s in result.shots:
        d = {"image": s.image, "role": s.role, "flange2cam": np.asarray(s.flange2cam).tolist(),
             "rms_px": _finite_or_none(s.rms_px), "rms_px_single": _finite_or_none(s.rms_px_single),
             "edge_offset_px": _finite_or_none(s.edge_offset_px),
             "missing_holes": list(s.missing_holes)}
        if s.excluded:
            d["excluded"] = True
        if s.weight is not None:
            d["weight"] = s.weight
        if s.cam2vflange_eq1 is not None:
            d["cam2vflange_eq1"] = np.asarray(s.cam2vflange_eq1).tolist()
        doc["shots"].append(d)
    for v in result.validation:
        doc["validation"].append({"image": v.image, "normal_error_deg": v.normal_error_deg,
                                  "rotation_error_deg": v.rotation_error_deg,
                                  "position_error_mm": v.position_error_mm})
    if result.closed_form is not None:
        doc["closed_form"] = {k: np.asarray(v).tolist() for k, v in result.closed_form.items()}
    if result.joint is not None:
        j = result.joint
        doc["joint"] = {"n_points": j.n_points, "evaluations": j.nfev,
                        "image_pose_sigma": (None if j.image_pose_sigma is None else
                                             {"rotation_deg": j.image_pose_sigma[0],
                                              "translation_mm": j.image_pose_sigma[1]}),
                        "shot_discrepancy": [_finite_or_none(m) for m in j.shot_discrepancy],
                        "seconds": round(j.seconds, 3), "variance_factor": j.variance_factor,
                        "cov_scale": j.cov_scale, "message": j.message,
                        "reading_noise_scale": {"target": j.reading_noise_scale[0],
                                                "vision": j.reading_noise_scale[1]},
                        "reading_noise_used": {
                            k: (None if nz is None else {"rotation_deg": nz.rotation_deg,
                                                         "translation_mm": nz.translation_mm})
                            for k, nz in (("target", j.target_noise),
                                          ("vision", j.vision_noise))},
                        "image_sigma_scale": j.image_sigma_scale,
                        "image_sigma_scales": {"rotation": j.image_sigma_scales[0],
                                               "translation": j.image_sigma_scales[1]},
                        "noise_level_inflation": _inflation_document(j)}
    # shots left out because their image failed detection (skip_failed_shots)
    doc["skipped"] = [dict(k) for k in result.skipped]
    if result.screening is not None:
        sc = result.screening
        doc["screening"] = {
            "excluded": list(result.excluded_shots),
            "outlier_threshold_sigma": math.sqrt(SHOT_OUTLIER_M2),
            "leave_one_out_sigma": [math.sqrt(max(float(m), 0.0))
                                    for m in sc.discrepancy_m2]}
    if result.fusion is not None:
        doc["fused_normal_cam"] = np.asarray(result.fusion.fused_normal_cam).tolist()
    return doc
