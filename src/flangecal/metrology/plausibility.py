"""Refusing a tracker registration whose residuals no real robot cell can produce.

A registration fit always returns a ``base2tracker``; the chi-square warning of
:mod:`flangecal.metrology.registration` says when its residuals exceed the tracker's noise
model, which a real arm's nominal kinematic model does by design (its DH errors: 0.1–1 mm
uncalibrated, docs/tracker.md). Residuals of tens of millimetres are no kinematic error but a
wrong model or wrong units — a DH table in radians, ``coupling: none`` on an ABB parallelogram
arm, positions in metres, mixed-up columns — and the fitted base would be as wrong: such a fit is
an :class:`~flangecal.errors.InconsistentDataError` (exit 5), as a gross shot is in ``calibrate``,
unless the user insists.
"""

from __future__ import annotations

from ..errors import InconsistentDataError

#: Largest RMS residual (mm) of a tracker registration accepted without ``--allow-inconsistent``:
#: ten times the worst kinematic error of an uncalibrated industrial arm (about 1 mm).
MAX_REGISTRATION_RMS_MM = 10.0
#: Largest disagreement between a tracker file's joint readings (through the kinematic model)
#: and its f_ flange poses accepted without ``--allow-inconsistent``: a nominal model differs
#: from a controller's (possibly calibrated) one by about a millimetre and a few hundredths of
#: a degree; ten times that is a wrong model, an offset joint column or mixed-up rows.
MAX_READING_MISMATCH_MM = 10.0
MAX_READING_MISMATCH_DEG = 1.0


def check_registration_plausible(result, allow_inconsistent: bool = False) -> None:
    """Raise InconsistentDataError when ``result`` (a registration TrackerResult) leaves an RMS
    residual over :data:`MAX_REGISTRATION_RMS_MM`, unless ``allow_inconsistent``.

    Parameters
    ----------
    result : flangecal.metrology.registration.TrackerResult
        The fit (its ``rms_mm``, ``chi2_per_dof`` and ``source`` — the file — are used).
    allow_inconsistent : bool
        Return silently instead (the fit's own warnings still say how bad it is).
    """
    rms = float(result.rms_mm)
    if allow_inconsistent or not rms > MAX_REGISTRATION_RMS_MM:
        return
    raise InconsistentDataError(
        f"{result.source}: the registration leaves residuals of {rms:.3g} mm RMS "
        f"({float(result.chi2_per_dof) ** 0.5:.0f}× the noise model), far beyond a real arm's "
        f"kinematic errors (at most a few mm): check the kinematic model (mm and degrees, "
        f"coupling), the joint and f_ columns and the units of x y z, or pass "
        f"--allow-inconsistent to get a result anyway.")


def check_readings_agree(data, model, allow_inconsistent: bool = False) -> None:
    """Raise InconsistentDataError when a tracker file holds both joint readings and f_ flange
    poses that disagree through ``model`` beyond ``MAX_READING_MISMATCH_MM`` /
    ``MAX_READING_MISMATCH_DEG`` (the file contradicts itself: the joint readings, which the
    fit uses, or the model are wrong), unless ``allow_inconsistent``."""
    from .registration import flange_pose_mismatch

    mismatch = flange_pose_mismatch(data, model)
    if allow_inconsistent or mismatch is None:
        return
    dpos, dang, where = mismatch
    if not (dpos.max() > MAX_READING_MISMATCH_MM or dang.max() > MAX_READING_MISMATCH_DEG):
        return
    raise InconsistentDataError(
        f"{data.source}: the joint readings q1..q{data.q.shape[1]} through the kinematic model "
        f"'{model.name}' and the f_ flange poses of the same rows disagree by up to "
        f"{dpos.max():.3g} mm / {dang.max():.3g}° ({where}), far beyond a model's error: check "
        f"the kinematic model (mm and degrees, coupling), the joint columns (degrees, zero "
        f"offsets) and that the f_ poses are tool0 in the base frame, or pass "
        f"--allow-inconsistent to get a result anyway.")
