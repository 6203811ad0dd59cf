"""Decoded samples (from a DataFlash or ULog decoder) through the service's estimation path.

:class:`SampleRunner` is the sample-level counterpart of ``ServiceCore``'s handlers for logs
that are not MAVLink: the flight controller's clock (:class:`~dynest.companion.clock.FcClock`:
a stamp jumping back for good is a reboot, the filters restart; a stray one is held) and
:class:`~dynest.companion.estimation.EstimationPath` (the filters built at the measured IMU
rate, commands from the motor outputs, attitude, fixes), one estimate row per IMU tick.
"""

from __future__ import annotations

from collections import Counter

from dynest.companion.clock import HELD, REBOOT, FcClock
from dynest.companion.decode_dataflash import ReferenceSample
from dynest.companion.estimation import EstimationPath
from dynest.companion.samples import AttitudeSample, ImuSample, MotorOutputSample, PositionSample
from dynest.companion.settings import ServiceSettings
from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel
from dynest.tools.replay.rows import EstimateRows

__all__ = ["SampleRunner"]


class SampleRunner:
    """``imu`` / ``outputs`` / ``attitude`` / ``position`` / ``reference`` per sample, in
    the log's order."""

    def __init__(self, settings: ServiceSettings, filters: FilterConfig,
                 model: VehicleModel) -> None:
        st = settings.streams
        self.path = EstimationPath(filters, rate_window_s=st.rate_window_s,
                                   min_imu_hz=st.min_imu_hz, model=model)
        self.path.fixes = []
        self.clock = FcClock()
        self.rows = EstimateRows()
        self.counters: Counter[str] = Counter()
        self.references: list[ReferenceSample] = []
        self._reset_base = 0

    def imu(self, s: ImuSample) -> None:
        seen = self.clock.observe(s.t_us, 0.0)
        if seen:
            if seen == HELD:
                self.counters["imu_time_discontinuity_held"] += 1
                return
            if seen == REBOOT:
                self.counters["fc_reboot"] += 1
                self.path.reset()
        path = self.path
        e = path.imu(s)
        if e is not None:
            self.rows.add(e, path.estimator, path.reset_counter, s)

    def outputs(self, s: MotorOutputSample) -> None:
        self.path.command(s)

    def attitude(self, s: AttitudeSample) -> None:
        self.path.attitude(s)

    def position(self, s: PositionSample) -> None:
        self.counters["position_fixes"] += 1
        self.path.position(s)

    def reference(self, s: ReferenceSample) -> None:
        self.references.append(s)
