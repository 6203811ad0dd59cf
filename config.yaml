# dynest configuration. Every key has a working default: list only what you change.
# `dynest config` prints the full effective configuration; unknown keys and bad values are
# errors that name the key. Units are SI; frames are world NED and body FRD.

# The companion service (`dynest run`; companion/README.md has every key and the autopilot
# set-up). These defaults work against `dynest sim` on this machine.
service:
  link:
    endpoint: udpin:127.0.0.1:14550   # udpin:/udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyACM0:921600
    component_id: 197          # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
  profile: auto                # auto (from the autopilot's HEARTBEAT), loopback, ardupilot, px4
  streams:
    imu_hz: 1000.0             # requested; the filters run at the rate achieved
  position:
    source: att_pos_mocap      # att_pos_mocap, vision_position_estimate, odometry, local_position_ned
    clock: fc                  # the fix's time field: fc, companion, unix, arrival
    latency_s: 0.0
  publish:
    rate_hz: 50.0
    message: auto              # auto (ODOMETRY LOCAL_FRD / BODY_FRD), odometry, vision, none
  parameters_file: parameters.yaml   # `dynest sim lumped --write parameters.yaml` for the sim
  control:
    socket: dynest.sock        # `dynest ctl identify | abort | status`; /run/dynest under systemd
  record:
    directory: runs/tlogs
  identification:              # in flight, on MAV_CMD_DO_AUTOTUNE_ENABLE (companion/README.md)
    loops: [altitude, roll, pitch, x, y]   # always flown in this (the paper's) order
    max_tilt_deg: 25.0         # the safety envelope: tilt, altitude and lateral excursion
    max_altitude_excursion_m: 0.5
    max_lateral_excursion_m: 1.5
    max_flight_s: 120.0
    retry_failed: 1            # a loop that failed (not a safety abort) is flown again once

# The built-in simulated vehicle (`dynest sim`, benchmarks, tests).
sim:
  seed: 1                      # everything random derives from this: same seed, same flight
  time_scale: 1.0              # 1 = real time, N = N times faster, 0 = as fast as possible
  physics_rate_hz: 1000.0

  vehicle:
    preset: small_1kg          # small_1kg (paper-like 1 kg quad) or heavy_4kg; `dynest sim lumped`
    blade_flapping: true
    motor_mismatch_std: 0.03   # relative per-motor thrust scatter
    wind:
      enabled: true
      mean_ned_m_s: [1.0, 0.5, 0.0]
      gust_std_m_s: [0.7, 0.7, 0.3]
      gust_time_constant_s: 2.0
    battery:
      enabled: true            # voltage sag under load and over the flight lowers thrust gain
      initial_soc: 0.9

  imu:                         # BMI160-class MEMS at 1 kHz, vibration on (see tools/sim/README.md)
    rate_hz: 1000.0
    latency_s: 0.001
    vibration:
      enabled: true
      body_mode_freq_hz: 7.0

  mocap:                       # motion capture: 300 Hz, or 10 Hz for an RTK/UWB-like source
    rate_hz: 300.0
    latency_s: 0.004
    noise_std_m: 0.0003

  fc:
    setpoint_timeout_s: 0.5    # guided setpoints that stop for this long revert to LOITER
    position_source: mocap     # mocap, or external (ODOMETRY / VISION_POSITION_ESTIMATE)

  trajectory:
    name: hover                # hover, figure_eight (10 s, aggressive), ramp_z (0.5 m/s for 2 s)
    start_pos_ned_m: [0.0, 0.0, -1.5]

  mavlink:
    peer: 127.0.0.1:14550      # where the vehicle streams (the companion listens here)
    bind: 127.0.0.1:0          # local address; port 0 = any free port
    system_id: 1
    streams:                   # Hz; 0 = off; null = follow the sensor's own rate
      highres_imu_hz: 1000.0
      attitude_quaternion_hz: 250.0
      servo_output_raw_hz: null
      att_pos_mocap_hz: null

  truth:
    enabled: true
    out_dir: runs/sim          # truth.npz + truth.yaml (true lumped parameters) beside the run
