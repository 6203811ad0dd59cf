"""Decoded samples -> the filters, as the service runs them: one path for ``dynest run`` and
``dynest replay``.

:class:`EstimationPath` builds the :class:`~dynest.filters.estimator.DynamicEstimator` at
the IMU rate *measured on the samples' own stamps* (over ``rate_window_s``), refuses below
``min_imu_hz`` (saying so once), rebuilds it when the rate moves by more than 25 % (a fresh
window confirms the new rate first), turns motor outputs into commands (inverse quad-X
mixer) and feeds attitude samples and position fixes. It holds no clock and no MAVLink:
:class:`~dynest.companion.core.ServiceCore` calls it with what its edge decoder made, the
replay tool with what its log decoders made, identically.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from dataclasses import replace

from dynest.companion.errors import ConfigError
from dynest.companion.samples import (
    AttitudeSample,
    CommandSample,
    ImuSample,
    MotorOutputSample,
    PositionSample,
    make_command_sample,
)
from dynest.filters.config import FilterConfig
from dynest.filters.estimator import DynamicEstimator, Estimate
from dynest.filters.mixer import unmix
from dynest.identification.parameters import VehicleModel

__all__ = ["EstimationPath", "RateMeter"]


class RateMeter:
    """Mean rate of a stamped stream over the last ``window_us`` of its own time."""

    __slots__ = ("_t", "window_us")

    def __init__(self, window_s: float) -> None:
        self._t: deque[int] = deque()
        self.window_us = int(window_s * 1e6)

    def add(self, t_us: int) -> None:
        q = self._t
        q.append(t_us)
        lim = t_us - self.window_us
        while q[0] < lim:
            q.popleft()

    def rate_hz(self) -> float | None:
        q = self._t
        if len(q) < 3 or q[-1] - q[0] < 0.9 * self.window_us:
            return None
        return (len(q) - 1) * 1e6 / (q[-1] - q[0])

    def reset(self) -> None:
        self._t.clear()


class EstimationPath:
    """Samples -> :class:`DynamicEstimator` (module docstring).

    ``model`` may be set later (a parameters file that appears); ``outputs_ready`` gates the
    start of the filters until the motor outputs can be mapped (the service reads the PWM
    parameters first). ``reset_base`` counts the discontinuities of the estimates (filters
    rebuilt or dropped), for ODOMETRY ``reset_counter``.
    """

    def __init__(self, filters: FilterConfig, *, rate_window_s: float, min_imu_hz: float,
                 model: VehicleModel | None = None,
                 log: logging.Logger | None = None) -> None:
        self.filters = filters
        self.model = model
        self.min_imu_hz = float(min_imu_hz)
        self.log = log or logging.getLogger("dynest.estimation")
        self.imu_rate = RateMeter(rate_window_s)
        self.outputs_ready = True
        self.estimator: DynamicEstimator | None = None
        self.rate_hz: float | None = None  # the rate the running filters were built for
        self.rate_error: str | None = None
        self.has_fix = False  # the running filters have fused a fix
        self.reset_base = 0
        self.starts = 0  # filters built (first start, rate changes, reboots)
        self._rate_changing = False
        # for replay: the sample the latest estimate was made on, and (when a list) every
        # fix handed to the filters
        self.last_imu: ImuSample | None = None
        self.fixes: list[PositionSample] | None = None
        self._rejections_before: Counter[str] = Counter()  # of the filters dropped so far

    # -- samples -----------------------------------------------------------------------
    def imu(self, s: ImuSample) -> Estimate | None:
        """Measure the rate, start or rebuild the filters as needed, tick them."""
        self.imu_rate.add(s.t_us)
        self.last_imu = s
        est = self.estimator
        if est is None:
            if not self.ensure():
                return None
            est = self.estimator
        else:
            self._check_rate()
            est = self.estimator  # rebuilt (or dropped: rate too low) by the check
            if est is None:
                return None
        return est.push_imu(s)

    def command(self, s: MotorOutputSample) -> CommandSample:
        """The motor outputs as collective / differential commands (pushed to the filters
        when they run); returned for the identification."""
        t, r, p, y = unmix(s.outputs)
        c = make_command_sample(s.t_us, t, r, p, y)
        if self.estimator is not None:
            self.estimator.push_command(c)
        return c

    def attitude(self, s: AttitudeSample) -> None:
        if self.estimator is not None:
            self.estimator.push_attitude(s)

    def position(self, s: PositionSample) -> None:
        if self.estimator is not None:
            self.estimator.push_position(s)
            self.has_fix = True
            if self.fixes is not None:
                self.fixes.append(s)

    # -- life cycle --------------------------------------------------------------------
    @property
    def reset_counter(self) -> int:
        est = self.estimator
        return self.reset_base + (est.reset_counter if est else 0)

    def rejections(self) -> Counter[str]:
        """The filters' rejection counters, summed over every filter this path built."""
        out = Counter(self._rejections_before)
        if self.estimator is not None:
            out.update(self.estimator.rejections)
        return out

    def drop(self) -> None:
        """Stop the filters (a new model, a rate too low); the next IMU sample may rebuild."""
        if self.estimator is not None:
            self.reset_base += 1 + self.estimator.reset_counter
            self._rejections_before.update(self.estimator.rejections)
        self.estimator = None
        self.rate_hz = None

    def reset(self) -> None:
        """The FC rebooted: filters dropped, the rate measured again on the new boot's clock."""
        self.drop()
        self.imu_rate.reset()
        self._rate_changing = False

    def ensure(self) -> bool:
        """Build the filters at the measured rate if they can run; False if not (yet)."""
        if self.model is None or not self.outputs_ready:
            return False
        r = self.imu_rate.rate_hz()
        if r is None:
            return False
        mn = self.min_imu_hz
        log = self.log
        if r < mn:
            msg = (f"IMU at {r:.0f} Hz, below service.streams.min_imu_hz {mn:g}: not "
                   "estimating (raise the autopilot's IMU stream rate)")
            if self.rate_error is None:
                log.error(msg)
            self.rate_error = msg
            return False
        if self.rate_error is not None:
            log.info("IMU at %.0f Hz: estimating", r)
        self.rate_error = None
        try:
            cfg = replace(self.filters, imu_rate_hz=round(r, 1))
            self.estimator = DynamicEstimator(self.model, cfg)
        except (ValueError, ConfigError) as exc:
            msg = f"filters cannot run at {r:.0f} Hz: {exc}"
            if self.rate_error != msg:
                log.error(msg)
            self.rate_error = msg
            return False
        self.rate_hz = r
        self.has_fix = False
        self.starts += 1
        log.info("filters started at the achieved IMU rate %.1f Hz", r)
        return True

    def _check_rate(self) -> None:
        """A rate off by more than 25 % starts a fresh measurement window (the old filters
        run on meanwhile); the filters are rebuilt at the rate that window measures."""
        r = self.imu_rate.rate_hz()
        cfg = self.rate_hz
        if r is None or cfg is None:
            return
        if self._rate_changing:
            self._rate_changing = False
            if abs(r - cfg) > 0.1 * cfg:
                self.log.warning("IMU rate changed: %.0f Hz -> %.0f Hz: filters rebuilt", cfg, r)
                self.drop()
                self.ensure()
        elif abs(r - cfg) > 0.25 * cfg:
            self._rate_changing = True
            self.imu_rate.reset()
