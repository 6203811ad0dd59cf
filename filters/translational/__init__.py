"""TDEKF: the translational dynamic EKF (paper Section III; eqs. siso_altitude, siso_outer)."""

from dynest.filters.translational.filter import TranslationalFilter
from dynest.filters.translational.model import TranslationalModel

__all__ = ["TranslationalFilter", "TranslationalModel"]
