name: mocap_loss
description: >
  Motion capture lost for 5 s at t = 2 s, then back. ATT_POS_MOCAP stops and the FC's mocap
  fusion stops: a companion must notice the gap, coast or hand over, and recover on return.
events:
  - {at_s: 2.0, kind: mocap_dropout, duration_s: 5.0}
