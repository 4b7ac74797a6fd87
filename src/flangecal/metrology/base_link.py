"""The base link ``tbase2vbase`` (the paper's H3) from the two robots' ``base2tracker``.

Convention
----------
``tbase2vbase = inv(vbase2tracker) @ tbase2tracker`` maps target-base coordinates into the
vision base (mm). Covariances are 6×6 over the left perturbation ``[rotvec (rad), translation
(mm)]`` in the destination frame. The two robots' estimates are independent (separate sweeps);
the tracker frame cancels, so its own pose needs no uncertainty.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry.transforms import adjoint, invert_transform, pose_std
from .registration import TrackerResult

FORMAT = "flangecal.base_link/1"


def compose_base_link(tbase2tracker, tbase_cov, vbase2tracker, vbase_cov):
    """``tbase2vbase`` and its covariance from the two base poses in the tracker frame.

    With ``tbase2tracker' = exp(δt) tbase2tracker`` and ``vbase2tracker' = exp(δv)
    vbase2tracker``: ``tbase2vbase' = exp(Ad(tracker2vbase) (δt − δv)) tbase2vbase``, so
    ``cov = Ad (Σt + Σv) Adᵀ``.

    Returns
    -------
    tbase2vbase : ndarray, shape (4, 4)
    cov : ndarray, shape (6, 6)
    """
    tracker2vbase = invert_transform(vbase2tracker)
    tbase2vbase = tracker2vbase @ np.asarray(tbase2tracker, dtype=np.float64)
    Ad = adjoint(tracker2vbase)
    cov = Ad @ (np.asarray(tbase_cov) + np.asarray(vbase_cov)) @ Ad.T
    return tbase2vbase, 0.5 * (cov + cov.T)


@dataclass(frozen=True, eq=False)
class BaseLinkResult:
    """``tbase2vbase`` with its covariance and both robots' tracker results."""

    tbase2vbase: np.ndarray
    cov: np.ndarray
    target: TrackerResult
    vision: TrackerResult

    @property
    def std(self) -> dict:
        s = pose_std(self.tbase2vbase, self.cov)
        s["source"] = "linearised covariance"
        return s

    @property
    def warnings(self) -> list[str]:
        return list(self.target.warnings) + list(self.vision.warnings)

    def to_document(self) -> dict:
        return {"format": FORMAT, "tbase2vbase": self.tbase2vbase.tolist(), "std": self.std,
                "cov": self.cov.tolist(),
                "cov_convention": "left perturbation [rotvec rad, translation mm] in vbase",
                "target": self.target.to_document(), "vision": self.vision.to_document(),
                "warnings": self.warnings}


def base_link(target: TrackerResult, vision: TrackerResult) -> BaseLinkResult:
    """``tbase2vbase`` from the target and the vision robot's tracker results.

    Raises InputError when both results come from the same measurements (one tracker file given
    for both robots), which would give a meaningless identity ``tbase2vbase``.
    """
    if target.residuals.shape == vision.residuals.shape and \
            np.array_equal(target.base2tracker, vision.base2tracker) and \
            np.array_equal(target.residuals, vision.residuals):
        raise InputError(f"the target robot's {target.source} and the vision robot's "
                         f"{vision.source} hold the same measurements, expected each robot's own "
                         f"tracker sweeps (the same file given twice?).")
    T, cov = compose_base_link(target.base2tracker, target.cov, vision.base2tracker, vision.cov)
    return BaseLinkResult(T, cov, target, vision)
