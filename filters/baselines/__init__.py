"""Comparison baselines for the product's estimator (not used by the product itself).

Each has the product estimator's push_* API and publishes the same ``Estimate`` record, so
``dynest bench accuracy`` runs them side by side:

- :mod:`.raw`: raw sensors (gyro, rotated accelerometer, held position fix);
- :mod:`.lowpass`: causal Butterworth low-pass of gyro and NED acceleration, cut-off matched
  to a noise level;
- :mod:`.kinematic_ekf`: strapdown kinematic EKF (IMU-driven, no vehicle model) fusing the
  same delayed position fixes.
"""

from dynest.filters.baselines._common import Estimate
from dynest.filters.baselines.kinematic_ekf import (
    KinematicEkf,
    KinematicEkfConfig,
    PositionFusionStatus,
)
from dynest.filters.baselines.lowpass import (
    LowPassBaseline,
    LowPassConfig,
    SosFilter,
    butter_sos,
    cutoff_for_noise,
    cutoff_for_white_noise,
    noise_gain,
)
from dynest.filters.baselines.raw import RawConfig, RawSensors

__all__ = [
    "Estimate",
    "RawSensors",
    "RawConfig",
    "LowPassBaseline",
    "LowPassConfig",
    "SosFilter",
    "butter_sos",
    "noise_gain",
    "cutoff_for_noise",
    "cutoff_for_white_noise",
    "KinematicEkf",
    "KinematicEkfConfig",
    "PositionFusionStatus",
]
