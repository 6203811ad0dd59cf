"""dynest.filters: the paper's dynamic EKFs (RDEKF, TDEKF), pure: numbers in, numbers out.

Layout (one module per concept, one per measurement source)::

    config.py         FilterConfig (validated, frozen)
    layout.py         state layouts (named indices), declared once
    mixer.py          inverse quad-X mixer: motor outputs -> CommandSample
    delay.py          input delay as a timestamped command buffer
    discretise.py     exact ZOH transition and Van Loan process noise
    update.py         scalar sequential Joseph-form update
    status.py         AidSourceStatus per source, one helper fills it
    quat.py           plain-float quaternion helpers
    orientation.py    Mahony complementary filter (alternative orientation source)
    resonator.py      the identified airframe mode as a measurement disturbance
    rotational/       RDEKF: model, predict, gyro, attitude, filter
    translational/    TDEKF: model, predict, accel, position (delayed), filter
    estimator.py      DynamicEstimator orchestrating both; Estimate
    timing.py         tick-cost measurement
    baselines/        comparison filters (not used by the product)
"""

from dynest.filters.config import FilterConfig
from dynest.filters.estimator import DynamicEstimator, Estimate
from dynest.filters.mixer import commands_from_motor_outputs, unmix
from dynest.filters.status import AidSourceStatus

__all__ = [
    "AidSourceStatus",
    "DynamicEstimator",
    "Estimate",
    "FilterConfig",
    "commands_from_motor_outputs",
    "unmix",
]
