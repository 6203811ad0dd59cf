"""tools/sim/sensors: pure sensor models (no I/O, no wall clock).

- :mod:`.imu`: :class:`ImuConfig`, :class:`Imu` (white noise, bias walk, latency, vibration)
- :mod:`.vibration`: :class:`VibrationConfig`, :class:`VibrationModel` (rotor lines, body mode)
- :mod:`.mocap`: :class:`MocapConfig`, :class:`Mocap` (rate, latency, noise, dropouts)
- :mod:`.attitude_estimator`: :class:`AttitudeEstimatorConfig`, :class:`AttitudeEstimator`
  (the flight controller's Mahony filter, fed by the simulated IMU)
"""

from dynest.tools.sim.sensors.attitude_estimator import (
    AttitudeEstimator,
    AttitudeEstimatorConfig,
)
from dynest.tools.sim.sensors.imu import GRAVITY_M_S2, Imu, ImuConfig
from dynest.tools.sim.sensors.mocap import Mocap, MocapConfig
from dynest.tools.sim.sensors.vibration import VibrationConfig, VibrationModel

__all__ = [
    "GRAVITY_M_S2",
    "AttitudeEstimator",
    "AttitudeEstimatorConfig",
    "Imu",
    "ImuConfig",
    "Mocap",
    "MocapConfig",
    "VibrationConfig",
    "VibrationModel",
]
