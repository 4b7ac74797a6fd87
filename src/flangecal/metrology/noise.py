"""Measurement noise models: laser tracker (distance dependent) and joint readings.

Convention
----------
A laser tracker's accuracy is quoted as ``a + b·d`` (e.g. MPE 15 µm + 6 µm/m); here it is the
1σ per coordinate, ``sigma(d) = a + b·d`` with ``a`` in mm, ``b`` in mm per metre, ``d`` the
distance of the point from the tracker origin. Joint readings have 1σ ``joint_deg`` degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class TrackerNoise:
    """1σ per coordinate ``a_mm + b_mm_per_m · d`` and 1σ joint-reading noise ``joint_deg``."""

    a_mm: float = 0.010
    b_mm_per_m: float = 0.003
    joint_deg: float = 0.0005

    def __post_init__(self) -> None:
        if not (np.isfinite(self.a_mm) and np.isfinite(self.b_mm_per_m) and self.a_mm >= 0
                and self.b_mm_per_m >= 0 and self.a_mm + self.b_mm_per_m > 0):
            raise InputError(f"tracker noise ({self.a_mm}, {self.b_mm_per_m}) must be two "
                             f"non-negative numbers A (mm) and B (mm/m), not both zero.")
        if not (np.isfinite(self.joint_deg) and self.joint_deg >= 0):
            raise InputError(f"joint noise {self.joint_deg} must be a non-negative number of "
                             f"degrees.")

    def sigma(self, points_tracker) -> np.ndarray:
        """1σ per coordinate (mm) of points (N, 3) in the tracker frame; shape (N,)."""
        P = np.asarray(points_tracker, dtype=np.float64).reshape(-1, 3)
        d_m = np.linalg.norm(P, axis=1) / 1000.0
        return self.a_mm + self.b_mm_per_m * d_m
