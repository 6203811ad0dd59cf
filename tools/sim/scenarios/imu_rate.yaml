name: imu_rate
description: >
  The IMU (and the FC loop) runs at 1000 Hz, then 400 Hz from t = 2 s, 200 Hz from t = 4 s,
  back to 1000 Hz at t = 6 s. HIGHRES_IMU follows (never the same sample twice).
events:
  - {at_s: 2.0, kind: imu_rate, rate_hz: 400}
  - {at_s: 4.0, kind: imu_rate, rate_hz: 200}
  - {at_s: 6.0, kind: imu_rate, rate_hz: 1000}
