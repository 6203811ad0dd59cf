name: gust_motor_loss
description: >
  A 4 m/s northerly gust for 2 s at t = 2 s, then motor 1 loses 30 % of its thrust at
  t = 5 s for good. The FC holds position; the companion sees the disturbance and the
  changed mixer balance in SERVO_OUTPUT_RAW.
events:
  - {at_s: 2.0, kind: gust, velocity_ned_m_s: [4.0, 0.0, 0.0], duration_s: 2.0}
  - {at_s: 5.0, kind: motor_loss, motor: 1, thrust_fraction: 0.7}
