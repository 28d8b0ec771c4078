# SOURCE of configs/end_milling_al2024.yaml: the seeds' end-milling job (000 §3) as a machinist
# writes it, with no model. `make presets` runs `arsc-rt tune` on it: learning cuts on the
# simulated bench, then the automatic robust design of each pole case.
# Al2024, a 3/8" four-flute end mill at 300 rpm, peak-force set point 150 N, depth of cut
# 0.2 → 1.0 → 0.2 mm along a 1000 mm path.
job:
  name: end_milling_al2024
  material: Al2024
  tool_diameter_mm: 9.525
  flutes: 4
  spindle_rpm: 300
  path_length_mm: 1000

setpoint: {kind: constant, value: 150.0}

measurement:
  outputs:
    - {kind: force_peak, channel: force_n, scale: 150.0}
    - {kind: feed, channel: position_mm, scale: 900.0}
  window: control_period

actuator: {min_v: 0.0, max_v: 10.0, scale_v: 2.0, rate_v_per_s: 0.0, feed_per_volt_mm_min: 450.0}
limits: {feed_min_mm_min: 0.0, feed_max_mm_min: 5000.0}

model:
  # Only the shape matters here: `arsc-rt tune` learns n, m, d and every parameter from the
  # learning cuts (commission.depths_mm) and writes them into the generated preset.
  n: 1
  m: 0
  d: 1
  computational_delay: 1
  inputs: 1
  regulated: [0]
  theta0:
    - [0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0]

estimator: {dead_zone: 0.0, reset_period: 0, k0: 1.0, forgetting: [0.9, 1.0]}

control:
  period_s: 0.15
  pole_case: 1
  pole_cases:
    # The seeds' four cases (000 Fig. 7) with one pole moved to z = 0 (the fixed mode of a
    # rank-1 B0 with d_total = 2); `arsc-rt tune` adds z = 0 poles for the fixed modes of the
    # learned structure and, where a case has no robust design, moves it to the nearest one.
    1: [{r: 0.0}, {r: 0.21, times: 6}]
    2: [{r: 0.0}, {r: 0.3, times: 6}]
    3: [{r: 0.0}, {r: 0.2, deg: 68.8, times: 3}]
    4: [{r: 0.0}, {r: 0.3, deg: 51.8, times: 3}]
  structure:         # 000 eq. 10-11; the fixed entries are chosen by the automatic design
    G0: [[g01, 0.5], [0.0, 0.1]]
    G1: [[g11, 1.0], [0.0, g13]]
    G2: [[1.0], [g22]]
    Ky: [[g31, g32]]
    Ke: [[1.0, 1.0]]
    Kn: [[k]]
  acceptance: {max_residual: 1.0e-6, max_condition: 1.0e8, max_gain: 1.0e4, max_spectral_radius: 0.999,
               max_compensator_radius: 1.0, robust_gain_margin: 0.25}
  gain_update_every: 1

timing: {sample_rate_hz: 400, estimator_budget_s: 0.140, gain_budget_s: 0.050, sampler: process}

safety:
  hard_force_limit_n: 300.0
  stale_samples: 8
  idle_feed_mm_min: 600.0
  air_cut_force_n: 10.0
  engaged_force_n: 40.0
  breakage_drop_pct: 70.0

backend:
  name: sim
  sim:
    plant: cutting
    depth_profile: [[0, 0.2], [500, 1.0], [1000, 0.2]]
    noise_pct: 1.0
    seed: 1
    servo: {time_constant_s: 0.25, gain: 450.0, force_reaction_v_per_n: 0.013333333}
    cutting: {time_constant_s: 0.20, coefficient: 0.25}

record: {dir: runs, flush_rows: 20, raw_samples: false, figures: true}
run: {settle_s: 10.0}

commission:
  # Two learning cuts, at the job's starting depth and its deepest (the programmed depths of the
  # part): the difference of the two fits is the force row's adaptation direction.
  depths_mm: [0.2, 1.0]
  material_factor: 1.5        # the process gain may be 1.5× off the learned one, either way
  parameter_uncertainty: 0.25
