"""Measurement-noise variances of the IMU channels the filters fuse, per axis.

The accelerometer's and gyro's noise differ per axis on a multirotor (rotor lines and the
heave of the frame load the z accelerometer most), and the filters weight each axis by its
own variance. The variances come from the vehicle model's measured
:class:`~dynest.identification.parameters.ImuNoise` (a hover's IMU samples,
:func:`dynest.identification.imu_noise.measure_imu_noise`) when it has one and
``FilterConfig.use_measured_imu_noise`` is on, else from the configured
``gyro_std_rad_s`` / ``accel_std_m_s2`` (the same on every axis).
"""

from __future__ import annotations

from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel

__all__ = ["gyro_variances", "accel_variances", "position_variance_terms"]


def gyro_variances(vehicle: VehicleModel, cfg: FilterConfig) -> tuple[float, float]:
    """Gyro x, y variances ((rad/s)^2) for the RDEKF's gyro update."""
    n = vehicle.imu_noise
    if n is not None and cfg.use_measured_imu_noise:
        return (n.gyro_std_rad_s[0] ** 2, n.gyro_std_rad_s[1] ** 2)
    r = cfg.gyro_std_rad_s**2
    return (r, r)


def accel_variances(vehicle: VehicleModel, cfg: FilterConfig) -> tuple[float, float, float]:
    """Accelerometer x, y, z variances ((m/s^2)^2) for the TDEKF's accelerometer update."""
    n = vehicle.imu_noise
    if n is not None and cfg.use_measured_imu_noise:
        a = n.accel_std_m_s2
        return (a[0] ** 2, a[1] ** 2, a[2] ** 2)
    r = cfg.accel_std_m_s2**2
    return (r, r, r)


def position_variance_terms(vehicle: VehicleModel, cfg: FilterConfig) -> tuple[float, float]:
    """``(r0, j2)``: a fix that states no std gets the variance ``r0 + j2 max_i v_i^2``
    (m^2; ``v`` the filter's NED velocity): the measured position noise and stamp jitter
    (``VehicleModel.position_noise``, from a hover) when present and
    ``FilterConfig.use_measured_position_noise`` is on, else ``position_std_m^2`` and 0."""
    n = vehicle.position_noise
    if n is not None and cfg.use_measured_position_noise:
        return n.std_m**2, n.stamp_jitter_std_s**2
    return cfg.position_std_m**2, 0.0
