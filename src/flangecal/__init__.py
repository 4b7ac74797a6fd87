"""flangecal: board-free dual-robot hand-eye calibration from the robot's own mounting flange.

Implements Wei, Zhang & Zhang, *Rapid hand-eye calibration of dual robot system* (2011), and a
maximum-likelihood refinement with uncertainties. Frames, units and quaternion order follow
``docs/conventions.md``: transforms are ``a2b`` 4×4 matrices in mm, quaternions ``(w, x, y, z)``.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .calib.handeye import relative_motions, solve_axxb, solve_axyb  # noqa: E402
from .errors import DegenerateError, DetectionError, FlangecalError, InputError  # noqa: E402

__all__ = ["__version__", "FlangecalError", "InputError", "DetectionError", "DegenerateError",
           "solve_axxb", "solve_axyb", "relative_motions"]
