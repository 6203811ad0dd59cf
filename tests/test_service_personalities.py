"""The daemon against the loopback vehicle's ArduPilot and PX4 personalities, over UDP.

Where the autopilots differ in what a companion depends on: how streams are granted, the
PWM parameters, which odometry they fuse.
"""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from _service_harness import sim_config
from _service_udp import UdpRig

pytestmark = pytest.mark.udp


def _fly(personality: str, seconds: float = 6.0, service: dict | None = None):
    sim = sim_config()
    sim = dataclasses.replace(sim, mavlink=dataclasses.replace(sim.mavlink,
                                                               personality=personality))

    async def main():
        async with UdpRig(sim, service={"profile": "auto", **(service or {})}) as rig:
            await rig.run(seconds)
            return rig

    return asyncio.run(main())


def test_ardupilot_rates_stepped_down_pwm_read_odometry_fused():
    rig = _fly("ardupilot")
    core = rig.core
    assert core.fc.profile.name == "ardupilot"
    # ArduPilot refuses rates above SCHED_LOOP_RATE / 2 (400 / 2): the ladder finds 200 Hz
    assert core.streams.results["HIGHRES_IMU"] == "accepted at 200 Hz"
    assert core.estimator_rate_hz == pytest.approx(200.0, rel=0.02)
    assert core.decoder.outputs.source == "parameters"
    assert rig.ep.event_counts.get("external_position_dropped", 0) == 0
    odo = rig.fused()
    assert len(odo) >= 150
    assert {(e.detail["frame_id"], e.detail["child_frame_id"]) for e in odo} == {(20, 12)}
    assert rig.ep.stats.rx_by_name.get("SET_GPS_GLOBAL_ORIGIN", 0) >= 1  # no GPS: origin


def test_ardupilot_pwm_range_from_its_parameters_changes_the_commands():
    sim_rig = _fly("ardupilot", 3.0)
    lo = sim_rig.ep.params.get("MOT_PWM_MIN")
    assert sim_rig.core.decoder.outputs.pwm_min[0] == lo


def test_px4_profile_bytewise_parameters_and_the_imu_cap():
    rig = _fly("px4")
    core = rig.core
    assert core.fc.profile.name == "px4"
    # accepted at 1 kHz, but PX4 streams the IMU at its loop (IMU_GYRO_RATEMAX 400 Hz):
    # the filters run at the achieved rate
    assert core.estimator_rate_hz == pytest.approx(400.0, rel=0.03)
    # PX4's motor outputs: ACTUATOR_OUTPUT_STATUS (float PWM, u64 time), the profile's choice
    assert core.streams.results["ACTUATOR_OUTPUT_STATUS"].startswith("accepted")
    assert core.rx_counts["ACTUATOR_OUTPUT_STATUS"] > 1000
    assert core.rx_counts.get("SERVO_OUTPUT_RAW", 0) < 100  # its default 10 Hz, unused
    assert not any(k.startswith("command") for k in core.estimator.rejections)
    assert core.decoder.outputs.source == "parameters"
    odo = rig.fused()
    assert len(odo) >= 150
    assert {e.detail["estimator_type"] for e in odo} == {2}  # VISION: EKF2 fuses it


def test_px4_drops_mocap_typed_odometry_and_the_vehicle_says_why():
    rig = _fly("px4", 5.0, {"publish": {"message": "odometry"}})
    assert rig.ep.event_counts.get("external_position_dropped", 0) == 0
    # the same vehicle, a service told to call its odometry MOCAP: dropped, with the reason
    from dynest.companion import profiles

    mocap_type = 6  # MAV_ESTIMATOR_TYPE_MOCAP
    bad = dataclasses.replace(profiles.PROFILES["px4"], estimator_type=mocap_type)
    rig2 = _fly_with_profile("px4", bad)
    dropped = [e for e in rig2.ep.events if e.kind == "external_position_dropped"]
    assert dropped and "estimator" in dropped[-1].detail["reason"].lower()
    assert not rig2.fused()


def _fly_with_profile(personality, profile, seconds: float = 5.0):
    import dynest.companion.core as core_mod

    orig = core_mod.profile_for
    core_mod.profile_for = lambda configured, autopilot: profile
    try:
        return _fly(personality, seconds)
    finally:
        core_mod.profile_for = orig

