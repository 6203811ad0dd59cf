"""The log decoders (DataFlash, ULog) against hand-made records: units, frames, motor mapping,
and every rejection counted with its reason.
"""

from __future__ import annotations

import math
from collections import Counter
from types import SimpleNamespace as NS

import numpy as np
import pytest

from dynest.companion import decode_ulog as du
from dynest.companion.decode_dataflash import DataFlashDecoder, geodetic_to_ned
from dynest.companion.profiles import PROFILES, OutputMap
from dynest.filters.quat import euler_from_quat


def test_dataflash_imu_attitude_outputs():
    om = PROFILES["ardupilot"].output_map(
        {"MOT_PWM_MIN": 1100, "MOT_PWM_MAX": 1900, "SERVO5_FUNCTION": 33,
         "SERVO6_FUNCTION": 34, "SERVO7_FUNCTION": 35, "SERVO8_FUNCTION": 36}, 1000, 2000)
    dec = DataFlashDecoder(om)
    s = dec.imu(NS(TimeUS=1000, I=0, GyrX=0.1, GyrY=-0.2, GyrZ=0.3, AccX=1.0, AccY=2.0,
                   AccZ=-9.8))
    assert (s.t_us, s.gyro_frd_rad_s, s.accel_frd_m_s2) == (1000, (0.1, -0.2, 0.3),
                                                            (1.0, 2.0, -9.8))
    assert dec.imu(NS(TimeUS=1, I=1, GyrX=0, GyrY=0, GyrZ=0, AccX=0, AccY=0, AccZ=0)) is None
    assert dec.imu(NS(TimeUS=2, I=0, GyrX=math.nan, GyrY=0, GyrZ=0, AccX=0, AccY=0,
                      AccZ=0)) is None
    a = dec.attitude(NS(TimeUS=5, Roll=10.0, Pitch=-5.0, Yaw=90.0))
    assert np.allclose(euler_from_quat(a.q_ned_from_body),
                       np.radians([10.0, -5.0, 90.0]))
    # motors on outputs 5..8, 1100..1900 us
    m = dec.rcou(NS(TimeUS=7, C1=0, C2=0, C3=0, C4=0, C5=1100, C6=1500, C7=1900, C8=1300))
    assert m.outputs == pytest.approx((0.0, 0.5, 1.0, 0.25))
    assert dec.rcou(NS(TimeUS=8, C5=1500)) is None  # a motor channel missing
    assert dec.rejected == Counter({"imu_other_instance": 1, "imu_non_finite": 1,
                                    "actuator_channel_missing": 1})


def test_dataflash_gps_about_the_origin_and_batch_imu():
    dec = DataFlashDecoder(OutputMap.uniform(1000, 2000), latency_s=0.1, gps_std_m=2.0)
    dec.orgn(NS(Type=0, Lat=47.0, Lng=8.0, Alt=400.0))
    assert dec.gps(NS(TimeUS=1_000_000, I=0, Status=2, Lat=47.0, Lng=8.0, Alt=400.0)) is None
    p = dec.gps(NS(TimeUS=1_000_000, I=0, Status=3, Lat=47.0 + 1e-5, Lng=8.0, Alt=401.0))
    assert p.t_us == 900_000 and p.std_m == 2.0
    assert p.pos_ned_m == pytest.approx((1.113, 0.0, -1.0), abs=1e-3)
    dec.gpa(NS(HAcc=0.5, VAcc=1.0))
    p = dec.gps(NS(TimeUS=2_000_000, I=0, Status=3, Lat=47.0, Lng=8.0 + 1e-5, Alt=400.0))
    assert p.std_m == pytest.approx(math.sqrt((2 * 0.25 + 1.0) / 3))
    assert p.pos_ned_m[1] == pytest.approx(geodetic_to_ned(47, 8 + 1e-5, 400,
                                                           (47, 8, 400))[1])
    assert dec.gyr(NS(TimeUS=10, SampleUS=10, I=0, GyrX=0, GyrY=0, GyrZ=0)) is None
    dec.acc(NS(TimeUS=11, SampleUS=11, I=0, AccX=0.0, AccY=0.0, AccZ=-9.8))
    s = dec.gyr(NS(TimeUS=12, SampleUS=12, I=0, GyrX=0.1, GyrY=0.0, GyrZ=0.0))
    assert s.t_us == 12 and s.accel_frd_m_s2 == (0.0, 0.0, -9.8)
    assert dec.rejected["gps_no_3d_fix"] == 1 and dec.rejected["imu_no_accel"] == 1


def test_ulog_topics():
    rej: Counter = Counter()
    sc = {"timestamp": np.array([100, 200, 300]),
          **{f"gyro_rad[{i}]": np.array([0.1, np.nan, 0.1]) for i in range(3)},
          **{f"accelerometer_m_s2[{i}]": np.array([0.0, 0.0, -9.8]) for i in range(3)}}
    t, s = du.imu_samples(sc, rej)
    assert t.tolist() == [100, 300] and rej["imu_non_finite"] == 1
    assert type(s[0].gyro_frd_rad_s[0]) is float  # plain floats: the filters' hot path
    om = PROFILES["px4"].output_map({"PWM_MAIN_FUNC1": 104, "PWM_MAIN_FUNC2": 103,
                                     "PWM_MAIN_FUNC3": 102, "PWM_MAIN_FUNC4": 101},
                                    1000, 2000)
    ao = {"timestamp": np.array([10]), **{f"output[{i}]": np.array([1000.0 + 250 * i])
                                          for i in range(16)}}
    _, m = du.output_samples(ao, om, rej)
    assert m[0].outputs == pytest.approx((0.75, 0.5, 0.25, 0.0))  # motor 1 on output 4
    t, s = du.attitude_samples({"timestamp": np.array([5])}, rej)
    assert s == [] and rej["attitude_fields_missing"] == 1
    lp = {"timestamp": np.array([1, 2]), "ref_lat": np.array([47.0, 47.0]),
          "ref_lon": np.array([8.0, 8.0]), "ref_alt": np.array([400.0, 400.0])}
    gps = {"timestamp": np.array([1000, 2000]), "latitude_deg": np.array([47.0, 47.0]),
           "longitude_deg": np.array([8.0, 8.0]), "altitude_msl_m": np.array([400.0, 402.0]),
           "fix_type": np.array([3, 2]), "eph": np.array([1.0, 1.0]),
           "epv": np.array([1.0, 1.0])}
    t, s = du.gps_samples(gps, rej, origin=du.ekf_origin(lp))
    assert len(s) == 1 and s[0].pos_ned_m == pytest.approx((0, 0, 0)) and s[0].std_m == 1.0
    assert rej["gps_no_3d_fix"] == 1
