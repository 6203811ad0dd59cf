name: fc_reboot
description: >
  The flight controller reboots at t = 3 s while hovering: 1 s of silence, then HEARTBEAT
  again with boot time from 0, sequence numbers from 0 and the default streams (anything
  requested with SET_MESSAGE_INTERVAL is lost). stay_flying keeps the vehicle in the air
  (armed, LOITER), which no real autopilot does; set it false to see the vehicle fall.
events:
  - {at_s: 3.0, kind: reboot, down_s: 1.0, stay_flying: true}
