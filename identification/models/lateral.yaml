format: dynest-classifier/1
kind: soiptd
box_kind: lateral
model_file: lateral.onnx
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
  classes: 9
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
    - 0.03
    - 0.4
    T2_s:
    - 0.2
    - 6.0
    tau_s:
    - 0.0005
    - 0.15
    kind: lateral
  gain:
  - 2.0
  - 60.0
  h:
  - 0.05
  - 0.2
  bias_max_h: 0.5
  noise_max: 0.02
  sample_time_jitter: 0.02
classes:
- class: 0
  model_unit_gain:
    T_prop_s: 0.30003369674927766
    T_drag_s: 0.5899566488861407
    tau_s: 0.10213638235155478
  model_lateral:
    T_i_s: 0.30003369674927766
    T_s: 0.5899566488861407
    tau_s: 0.10213638235155478
  model_normalised:
    T_prop: 1.2422217909736364
    T_drag: 2.4425823263063564
    tau: 0.42287263458390845
  w_d_rad_s: 4.140274257300158
  mag_d: 0.05738384699807307
  controller:
    kc_n: 0.3983349442225192
    td_n: 2.3891426321628058
    kc: 6.94158661471224
    td_s: 0.5770493652564813
    beta: -0.8143749999999998
    phase_margin_deg: 13.153125000000003
- class: 1
  model_unit_gain:
    T_prop_s: 0.2861617976279691
    T_drag_s: 0.4330843880411495
    tau_s: 0.0005287477651160802
  model_lateral:
    T_i_s: 0.2861617976279691
    T_s: 0.4330843880411495
    tau_s: 0.0005287477651160802
  model_normalised:
    T_prop: 2.4618732442682667
    T_drag: 3.725860252020561
    tau: 0.004548860073902095
  w_d_rad_s: 8.603081419934602
  mag_d: 0.011339326112302777
  controller:
    kc_n: 1.6031120931949616
    td_n: 2.3457139193350818
    kc: 141.37631084228545
    td_s: 0.27265973723086223
    beta: -0.95
    phase_margin_deg: 6.409375000000002
- class: 2
  model_unit_gain:
    T_prop_s: 0.25156980159904374
    T_drag_s: 0.2766125480135554
    tau_s: 0.004065354670156223
  model_lateral:
    T_i_s: 0.25156980159904374
    T_s: 0.2766125480135554
    tau_s: 0.004065354670156223
  model_normalised:
    T_prop: 2.670038746534332
    T_drag: 2.93583020012442
    tau: 0.0431476847329305
  w_d_rad_s: 10.613510562725988
  mag_d: 0.010654972411126961
  controller:
    kc_n: 0.9417442429326728
    td_n: 2.5521058622605346
    kc: 88.38542293635707
    td_s: 0.24045822041421216
    beta: -0.93546875
    phase_margin_deg: 7.187500000000002
- class: 3
  model_unit_gain:
    T_prop_s: 0.03105684763941175
    T_drag_s: 5.039108881873993
    tau_s: 0.005870173149957089
  model_lateral:
    T_i_s: 0.03105684763941175
    T_s: 5.039108881873993
    tau_s: 0.005870173149957089
  model_normalised:
    T_prop: 0.9423387434576949
    T_drag: 152.89856803965023
    tau: 0.1781150377602985
  w_d_rad_s: 30.34238227906455
  mag_d: 0.00015686872169610764
  controller:
    kc_n: 0.5702555335854654
    td_n: 2.65097433658763
    kc: 3635.2405209891826
    td_s: 0.08736869479153364
    beta: -0.90640625
    phase_margin_deg: 9.262500000000003
- class: 4
  model_unit_gain:
    T_prop_s: 0.38160843686002727
    T_drag_s: 1.2901493701818247
    tau_s: 0.0032483761571979967
  model_lateral:
    T_i_s: 0.38160843686002727
    T_s: 1.2901493701818247
    tau_s: 0.0032483761571979967
  model_normalised:
    T_prop: 1.833949178699516
    T_drag: 6.200251748397589
    tau: 0.015611176824650484
  w_d_rad_s: 4.805840231913432
  mag_d: 0.015861126575916176
  controller:
    kc_n: 1.4476696187173554
    td_n: 2.4105058406010813
    kc: 91.27155071793725
    td_s: 0.5015784387907846
    beta: -0.95
    phase_margin_deg: 6.409375000000002
- class: 5
  model_unit_gain:
    T_prop_s: 0.321330954008986
    T_drag_s: 0.5645537448353742
    tau_s: 0.01257989936050722
  model_lateral:
    T_i_s: 0.321330954008986
    T_s: 0.5645537448353742
    tau_s: 0.01257989936050722
  model_normalised:
    T_prop: 2.0525574041564894
    T_drag: 3.6061853193692497
    tau: 0.08035629700097457
  w_d_rad_s: 6.3876740741854885
  mag_d: 0.018322249701290642
  controller:
    kc_n: 0.7672637000418266
    td_n: 2.5314115721876305
    kc: 41.876063941415424
    td_s: 0.39629629545718775
    beta: -0.9257812499999999
    phase_margin_deg: 7.187500000000002
- class: 6
  model_unit_gain:
    T_prop_s: 0.2076180464706486
    T_drag_s: 0.20837949475717882
    tau_s: 0.10200661908457694
  model_lateral:
    T_i_s: 0.2076180464706486
    T_s: 0.20837949475717882
    tau_s: 0.10200661908457694
  model_normalised:
    T_prop: 1.3223462406549145
    T_drag: 1.327196003458596
    tau: 0.6496933747398378
  w_d_rad_s: 6.369129577769423
  mag_d: 0.05698960487632599
  controller:
    kc_n: 0.37274313951517735
    td_n: 2.1600610131155173
    kc: 6.540546128089025
    td_s: 0.3391454023254473
    beta: -0.7126562499999999
    phase_margin_deg: 17.821875000000002
- class: 7
  model_unit_gain:
    T_prop_s: 0.0708584397341054
    T_drag_s: 3.2935592147046036
    tau_s: 0.0006095981438566378
  model_lateral:
    T_i_s: 0.0708584397341054
    T_s: 3.2935592147046036
    tau_s: 0.0006095981438566378
  model_normalised:
    T_prop: 1.3456554143859678
    T_drag: 62.54718289732323
    tau: 0.011576730252013886
  w_d_rad_s: 18.990757056400163
  mag_d: 0.0005020886288008128
  controller:
    kc_n: 1.6915077900254112
    td_n: 2.243771281259909
    kc: 3368.9426388034403
    td_s: 0.11815070218613138
    beta: -0.95
    phase_margin_deg: 6.409375000000002
- class: 8
  model_unit_gain:
    T_prop_s: 0.03755194471127307
    T_drag_s: 0.9275120960848321
    tau_s: 0.014341007877745969
  model_lateral:
    T_i_s: 0.03755194471127307
    T_s: 0.9275120960848321
    tau_s: 0.014341007877745969
  model_normalised:
    T_prop: 0.7977276288330636
    T_drag: 19.70342763371239
    tau: 0.3046504860760575
  w_d_rad_s: 21.243310698462608
  mag_d: 0.0018652486346400201
  controller:
    kc_n: 0.4743492680058209
    td_n: 2.574951166943058
    kc: 254.30886756679865
    td_s: 0.1212123290711654
    beta: -0.8821874999999999
    phase_margin_deg: 10.040625000000002
keyset:
  classes: 9
  coverage:
    verify_round: 1
    samples: 600
    within: 600
    within_fraction: 1.0
    j_nearest_mean: 1.0061095950027712
    j_nearest_max: 1.0302311661245787
    j_nearest_p95: 1.0161374721004282
    beta_worst_case:
      '-0.8': 1.34394098921353
      '-0.73': 1.5467939689842547
      '-0.65': 1.799365351777114
      '-0.55': 2.1456066091612027
      '-0.45': 2.5977801239293035
      '-0.3': 3.5560950757786802
  build_s: 61.655719045000296
  j_keys:
  - - 1.0
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
    - 1.015246663949002
    - 1000000000.0
    - 1.072238153175509
  - - 1000000000.0
    - 1.0
    - 1000000000.0
    - 1000000000.0
    - 1.0162737129616906
    - 1000000000.0
    - 1000000000.0
    - 1.0160738333064867
    - 1000000000.0
  - - 1000000000.0
    - 1000000000.0
    - 1.0
    - 1000000000.0
    - 2.254625516826438
    - 1.0558899315070145
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
  - - 1000000000.0
    - 1000000000.0
    - 1000000000.0
    - 1.0
    - 1000000000.0
    - 1.197678740673351
    - 1000000000.0
    - 1000000000.0
    - 1.093637496819455
  - - 1000000000.0
    - 1.0162737129616906
    - 2.254625516826438
    - 1000000000.0
    - 1.0
    - 1000000000.0
    - 1000000000.0
    - 1.0740801306206655
    - 1000000000.0
  - - 1000000000.0
    - 1000000000.0
    - 1.0558899315070145
    - 1.197678740673351
    - 1000000000.0
    - 1.0
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
  - - 1.015246663949002
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
    - 1.0
    - 1000000000.0
    - 1000000000.0
  - - 1000000000.0
    - 1.0160738333064867
    - 1000000000.0
    - 1000000000.0
    - 1.0740801306206655
    - 1000000000.0
    - 1000000000.0
    - 1.0
    - 1000000000.0
  - - 1.072238153175509
    - 1000000000.0
    - 1000000000.0
    - 1.093637496819455
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
    - 1000000000.0
    - 1.0
seed:
  data: 0
  net: 0
  keyset: 0
data:
  processes: 8000
  holdout_fraction: 0.2
  cycles_per_run: 3
  peak_band: 0.1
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
    accuracy: 0.8566145833333333
    j_accuracy: 0.99109375
    j_mean: .nan
    j_unstable_fraction: 0.0017708333333333332
  held_out:
    samples: 4800
    accuracy: 0.8039583333333333
    j_accuracy: 0.9579166666666666
    j_mean: .nan
    j_unstable_fraction: 0.016458333333333332
  held_out_per_run:
    samples: 1600
    accuracy: 0.8475
    j_accuracy: 0.97875
    j_mean: .nan
    j_unstable_fraction: 0.004375
  max_abs_diff_vs_torch: 1.9669532775878906e-06
  inference_ms_per_cycle: 0.015773269997225725
  cycles:
    train: 19200
    held_out: 4800
    failed_runs: 0
  seconds:
    keyset: 0.0
    data: 333.0
    train: 24.1
    total: 358.5
