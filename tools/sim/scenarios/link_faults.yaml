name: link_faults
description: >
  Two seconds each of duplicated, reordered, delayed (50 ms) and garbage datagrams, on both
  directions; seeded from sim.seed.
events:
  - {at_s: 1.0, kind: link_fault, duration_s: 2.0, direction: both, duplicate: 0.2}
  - {at_s: 3.0, kind: link_fault, duration_s: 2.0, direction: both, reorder: 0.2}
  - {at_s: 5.0, kind: link_fault, duration_s: 2.0, direction: both, delay_s: 0.05}
  - {at_s: 7.0, kind: link_fault, duration_s: 2.0, direction: both, garbage: 0.1}
