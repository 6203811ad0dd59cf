name: heartbeat_loss
description: >
  At t = 2 s only the autopilot's HEARTBEAT stops for 3 s (streams go on); at t = 7 s the
  whole link is cut for 2 s (nothing in or out, like a pulled cable), then returns.
events:
  - {at_s: 2.0, kind: heartbeat_loss, scope: heartbeat, duration_s: 3.0}
  - {at_s: 7.0, kind: heartbeat_loss, scope: all, duration_s: 2.0}
