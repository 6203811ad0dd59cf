format: dynest-classifier/1
kind: soiptd
model_file: soiptd.onnx
beta: -0.8
j_max: 1.1
input:
  name: cycle
  shape:
  - 2
  - 200
  dtype: float32
  rows:
  - process output (centred, / half peak-to-peak)
  - relay output / h
output:
  name: probabilities
  classes: 6
features:
  steady_cycles: 2
  period_tolerance: 0.08
  amplitude_tolerance: 0.15
  skip_cycles: 4
  rate_hz: 1000.0
  length: 200
  saturation_fraction: 0.05
  per_cycle: true
relay:
  beta: -0.8
  h: 0.1
  peak_confirm_samples: 5
  peak_noise_band: null
  holdoff_s: 0.02
  bias_compensation: true
  bias_gain: 1.0
  output_limit: 0.0
  error_envelope: 0.0
  peak_noise_band_fraction_of_amplitude: 0.1
sample_rate_hz: 1000.0
training_ranges:
  box:
    T1_s:
    - 0.015
    - 0.3
    T2_s:
    - 0.2
    - 2.0
    tau_s:
    - 0.0005
    - 0.025
    kind: soiptd
  gain:
  - 10.0
  - 500.0
  h:
  - 0.04
  - 0.1
  bias_max_h: 0.5
  noise_max: 0.02
  sample_time_jitter: 0.02
classes:
- class: 0
  model_unit_gain:
    T_prop_s: 0.04780839725493315
    T_drag_s: 1.984085580970653
    tau_s: 0.0010460842922301945
  model_normalised:
    T_prop: 1.3056112530620438
    T_drag: 54.183880035554424
    tau: 0.028567772650990853
  w_d_rad_s: 27.309245405153654
  mag_d: 0.0004108592425359178
  controller:
    kc_n: 1.1746055980618932
    td_n: 2.312965590701836
    kc: 2858.900266699508
    td_s: 0.08469533143033478
    beta: -0.93546875
    phase_margin_deg: 7.187500000000002
- class: 1
  model_unit_gain:
    T_prop_s: 0.015544837479573068
    T_drag_s: 0.7149282394700771
    tau_s: 0.008749806219854002
  model_normalised:
    T_prop: 0.6640963924053065
    T_drag: 30.54269723209708
    tau: 0.3738035056645792
  w_d_rad_s: 42.72134676724492
  mag_d: 0.000638086293811314
  controller:
    kc_n: 0.42983703459727163
    td_n: 2.651258194044639
    kc: 673.6346459188749
    td_s: 0.06205933086541638
    beta: -0.8676562499999999
    phase_margin_deg: 11.596875000000004
- class: 2
  model_unit_gain:
    T_prop_s: 0.11419811298450278
    T_drag_s: 0.5180529735531614
    tau_s: 0.00637042673669911
  model_normalised:
    T_prop: 1.5147666536734374
    T_drag: 6.871649177611083
    tau: 0.08449973242317076
  w_d_rad_s: 13.264375514497322
  mag_d: 0.00598143814404894
  controller:
    kc_n: 0.7457738976544048
    td_n: 2.514386483737642
    kc: 124.68136921158187
    td_s: 0.189559356261404
    beta: -0.9209375
    phase_margin_deg: 7.7062500000000025
- class: 3
  model_unit_gain:
    T_prop_s: 0.15182071974391909
    T_drag_s: 1.9818657469765661
    tau_s: 0.0005076061812759933
  model_normalised:
    T_prop: 1.4728536198496536
    T_drag: 19.226612444032945
    tau: 0.004924424036531095
  w_d_rad_s: 9.701268854040235
  mag_d: 0.003007464687870608
  controller:
    kc_n: 1.7901465140058397
    td_n: 2.2159159939259214
    kc: 595.2344249379456
    td_s: 0.2284150689219453
    beta: -0.95
    phase_margin_deg: 6.409375000000002
- class: 4
  model_unit_gain:
    T_prop_s: 0.01944761106833493
    T_drag_s: 0.5650710313735201
    tau_s: 0.004996812007448344
  model_normalised:
    T_prop: 0.9017131310835977
    T_drag: 26.20023442437549
    tau: 0.23168352065661363
  w_d_rad_s: 46.366267194215375
  mag_d: 0.0006108960489132137
  controller:
    kc_n: 0.5024129086356584
    td_n: 2.650232787398002
    kc: 822.4196400180566
    td_s: 0.05715864027390678
    beta: -0.891875
    phase_margin_deg: 10.040625000000002
- class: 5
  model_unit_gain:
    T_prop_s: 0.030939879099213696
    T_drag_s: 0.9254660196486022
    tau_s: 0.0015209163552125167
  model_normalised:
    T_prop: 1.2424998483394232
    T_drag: 37.165348493100645
    tau: 0.0610777545260843
  w_d_rad_s: 40.15852306194047
  mag_d: 0.00041993775612806327
  controller:
    kc_n: 0.968903206104554
    td_n: 2.4342756843607427
    kc: 2307.2543298752103
    td_s: 0.060616663630933786
    beta: -0.93546875
    phase_margin_deg: 6.928125000000002
keyset:
  classes: 6
  coverage:
    verify_round: 1
    samples: 600
    within: 600
    within_fraction: 1.0
    j_nearest_mean: 1.0092186744135654
    j_nearest_max: 1.0528075331927151
    j_nearest_p95: 1.0316659443700806
    beta_worst_case:
      '-0.8': 1.3302675180692696
      '-0.73': 1.5182039091695836
      '-0.65': 1.7477281682868953
      '-0.55': 2.0640965132889453
      '-0.45': 2.4692514433824084
      '-0.3': 3.2806208671623156
  build_s: 60.487387829
  j_keys:
  - - 1.0
    - 1000000000.0
    - 1000000000.0
    - 1.413941618693204
    - 1000000000.0
    - 1.0917833214110024
  - - 1000000000.0
    - 1.0
    - 1000000000.0
    - 1000000000.0
    - 1.0293056721556981
    - 1000000000.0
  - - 1000000000.0
    - 1000000000.0
    - 1.0
    - 1000000000.0
    - 1000000000.0
    - 1.0976321982383108
  - - 1.413941618693204
    - 1000000000.0
    - 1000000000.0
    - 1.0
    - 1000000000.0
    - 1000000000.0
  - - 1000000000.0
    - 1.0293056721556981
    - 1000000000.0
    - 1000000000.0
    - 1.0
    - 1000000000.0
  - - 1.0917833214110024
    - 1000000000.0
    - 1.0976321982383108
    - 1000000000.0
    - 1000000000.0
    - 1.0
seed:
  data: 0
  net: 0
  keyset: 0
network:
  hidden:
  - 256
  - 128
  dropout: 0.1
  epochs: 60
  batch: 256
  lr: 0.003
  lr_decay: 0.7
  lr_step: 15
  weight_decay: 1.0e-05
  temperature: 0.03
  seed: 0
versions:
  python: 3.11.7
  numpy: 2.4.6
  torch: 2.13.0+cpu
  onnx: 1.23.2
  onnxruntime: 1.32.0
  dynest: 0.1.0
metrics:
  train:
    samples: 19200
    accuracy: 0.85828125
    j_accuracy: 0.9703645833333333
    j_mean: .nan
    j_unstable_fraction: 0.005208333333333333
  held_out:
    samples: 4800
    accuracy: 0.796875
    j_accuracy: 0.9283333333333333
    j_mean: .nan
    j_unstable_fraction: 0.013333333333333334
  held_out_per_run:
    samples: 1600
    accuracy: 0.8525
    j_accuracy: 0.968125
    j_mean: .nan
    j_unstable_fraction: 0.0025
  max_abs_diff_vs_torch: 2.8014183044433594e-06
  inference_ms_per_cycle: 0.017924785001923738
  cycles:
    train: 19200
    held_out: 4800
    failed_runs: 0
  seconds:
    keyset: 0.0
    data: 142.6
    train: 17.4
    total: 160.8
