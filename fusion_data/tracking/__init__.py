"""From a detection to the target's 3D position at the rate of the detector's velocity (the paper's III-B).

- :mod:`fusion_data.tracking.observation`: Algorithm 1, the observation function h (eq. 10-13): the
  accumulated LiDAR cloud and one Gaussian YOLO box give the target's position in the sensor frame and its
  covariance, corrected for the detection's delay.
- :mod:`fusion_data.tracking.vekf`: the velocity-based EKF (eq. 6-9): predicts the target's position in the
  sensor frame from the detector's body velocity and angular rate, updates with Algorithm 1's estimate, and
  gives the world-frame position (eq. 6).

numpy and numba only (no torch): the ``fusion detect`` loop calls these once per camera frame.
"""

from fusion_data.tracking.observation import (
    Detection,
    Miss,
    Observation,
    ObservationConfig,
    delay_correction,
    observe,
    pixel_sigmas,
)
from fusion_data.tracking.vekf import VEKF, VEKFConfig

__all__ = [
    "VEKF",
    "Detection",
    "Miss",
    "Observation",
    "ObservationConfig",
    "VEKFConfig",
    "delay_correction",
    "observe",
    "pixel_sigmas",
]
