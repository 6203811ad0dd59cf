"""RDEKF: the rotational dynamic EKF (paper Section III; model eq. siso_attitude)."""

from dynest.filters.rotational.filter import RotationalFilter
from dynest.filters.rotational.model import RotationalModel

__all__ = ["RotationalFilter", "RotationalModel"]
