"""Validation (§3.3): predict the target flange from an image and the result, compare with the
robot's reading — the paper's normal angle plus the full rotation and position error — and the
reprojection RMS of every shot under the final model.

Convention
----------
The prediction inverts the model ``tflange2cam = inv(cam2vflange) @ inv(vflange2vbase) @
tbase2vbase @ tflange2tbase``::

    tflange2tbase_pred = inv(tbase2vbase) @ vflange2vbase @ cam2vflange @ tflange2cam

Angles in degrees (geodesic for rotations), positions in mm, residuals in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.transforms import angle_between_deg, invert_transform, rotation_angle_deg
from ..vision.observation import FlangeObservation, edge_residuals


def normal_angle_deg(normal_pred, normal_read) -> float:
    """The paper's metric: angle (deg) between the predicted and the read flange normal.

    Parameters
    ----------
    normal_pred, normal_read : array_like, shape (3,)
        Flange normals in the target base (need not be exactly unit: the paper prints 4 digits).
    """
    return angle_between_deg(normal_pred, normal_read)


def model_tflange2cam(cam2vflange, tbase2vbase, tflange2tbase, vflange2vbase) -> np.ndarray:
    """The flange pose the model predicts in the camera:
    ``inv(cam2vflange) @ inv(vflange2vbase) @ tbase2vbase @ tflange2tbase`` (4, 4)."""
    return (invert_transform(cam2vflange) @ invert_transform(vflange2vbase)
            @ np.asarray(tbase2vbase, dtype=np.float64)
            @ np.asarray(tflange2tbase, dtype=np.float64))


def predict_tflange2tbase(tflange2cam, vflange2vbase, cam2vflange, tbase2vbase) -> np.ndarray:
    """The target flange pose in its base predicted from vision and the calibration (4, 4)."""
    return (invert_transform(tbase2vbase) @ np.asarray(vflange2vbase, dtype=np.float64)
            @ np.asarray(cam2vflange, dtype=np.float64) @ np.asarray(tflange2cam, dtype=np.float64))


@dataclass(frozen=True)
class ShotValidation:
    """Errors of one validation shot (prediction vs. the target robot's reading).

    Parameters
    ----------
    image : str
    normal_error_deg : float
        The paper's metric: angle between predicted and read flange normal (z axis) in tbase.
    rotation_error_deg : float
        Geodesic angle between predicted and read flange rotation.
    position_error_mm : float
        Distance between predicted and read flange origin.
    tflange2tbase_pred : ndarray, shape (4, 4)
    """

    image: str
    normal_error_deg: float
    rotation_error_deg: float
    position_error_mm: float
    tflange2tbase_pred: np.ndarray


def validate_shot(image: str, tflange2cam, tflange2tbase, vflange2vbase, cam2vflange,
                  tbase2vbase) -> ShotValidation:
    """Compare the vision-predicted target flange with the reading of one validation shot.

    Parameters
    ----------
    image : str
        Name for the report.
    tflange2cam : ndarray, shape (4, 4)
        The flange pose measured in this image alone.
    tflange2tbase, vflange2vbase : ndarray, shape (4, 4)
        The robots' readings.
    cam2vflange, tbase2vbase : ndarray, shape (4, 4)
        The calibration under test.
    """
    pred = predict_tflange2tbase(tflange2cam, vflange2vbase, cam2vflange, tbase2vbase)
    read = np.asarray(tflange2tbase, dtype=np.float64)
    return ShotValidation(
        image=image,
        normal_error_deg=normal_angle_deg(pred[:3, 2], read[:3, 2]),
        rotation_error_deg=rotation_angle_deg(pred, read),
        position_error_mm=float(np.linalg.norm(pred[:3, 3] - read[:3, 3])),
        tflange2tbase_pred=pred)


def reprojection_rms_px(observation: FlangeObservation, tflange2cam,
                        edge_offset_px: float = 0.0) -> float:
    """RMS (px) of the inlier edge residuals of one shot for a given flange pose."""
    r = edge_residuals(tflange2cam, observation, edge_offset_px)
    return float(np.sqrt(np.mean(r * r))) if r.size else float("nan")
