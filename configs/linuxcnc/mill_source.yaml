# SOURCE of configs/linuxcnc_mill.yaml: the seeds' end-milling job on a LinuxCNC machine, as a
# machinist writes it, with no model. `python bench/bench_linuxcnc.py commission` runs the learning
# cut under LinuxCNC (`arsc-rt learn` as the HAL component, the test mill of arsc_mill.ini) and
# then `arsc-rt design --auto` on the fragment it wrote.
# Al2024, a 3/8" four-flute end mill at 300 rpm, peak-force set point 150 N, depth of cut
# 0.2 -> 1.0 -> 0.2 mm along a 1000 mm pass (job.ngc), programmed F3600 (FMAX).
job:
  name: linuxcnc_mill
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

# The command is motion.adaptive-feed itself, in [0, 1]; 1 = the programmed F (F3600 in job.ngc).
actuator: {min_v: 0.0, max_v: 1.0, scale_v: 0.25, rate_v_per_s: 0.0, feed_per_volt_mm_min: 3600.0}
limits: {feed_min_mm_min: 0.0, feed_max_mm_min: 3600.0}

model:
  # Only the shape matters here: the learning cut chooses n, m, d and fits every parameter.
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
    # The seed job's four cases (000 Fig. 7); `arsc-rt tune` designs each one.
    1: [{r: 0.0}, {r: 0.21, times: 6}]
    2: [{r: 0.0}, {r: 0.3, times: 6}]
    3: [{r: 0.0}, {r: 0.2, deg: 68.8, times: 3}]
    4: [{r: 0.0}, {r: 0.3, deg: 51.8, times: 3}]
  structure:
    G0: [[g01, 0.5], [0.0, 0.1]]
    G1: [[g11, 1.0], [0.0, g13]]
    G2: [[1.0], [g22]]
    Ky: [[g31, g32]]
    Ke: [[1.0, 1.0]]
    Kn: [[k]]
  acceptance: {max_residual: 1.0e-6, max_condition: 1.0e8, max_gain: 1.0e4, max_spectral_radius: 0.999,
               max_compensator_radius: 1.0, robust_gain_margin: 0.25}
  gain_update_every: 1

# The sampler in its own process (its wake-ups, and so the heartbeat, do not wait for the GIL):
# that process owns the HAL component, and LinuxCNC's SIGTERM to it at shutdown is an orderly stop.
# The sampler above other realtime arsc-rt daemons a shared host may run (80), under LinuxCNC's
# servo thread (90 where it is realtime).
timing: {sample_rate_hz: 400, estimator_budget_s: 0.140, gain_budget_s: 0.050, sampler: process,
         realtime: {sampler_priority: 85}}

safety:
  hard_force_limit_n: 300.0
  stale_samples: 8
  idle_feed_mm_min: 600.0
  air_cut_force_n: 10.0
  engaged_force_n: 40.0
  breakage_drop_pct: 70.0

backend:
  name: linuxcnc
  linuxcnc:
    component: arsc
    force_scale_n: 1.0
    units_mm: 1.0
    manual_adaptive_feed: 1.0
    # The daemon starts sampling when the program switches control on (M64 P0 in job.ngc).
    wait_for_enable_s: 60.0
    channels: [force_n, position_mm, feed_mm_min]
    # Force in N, position in mm, feed in mm/min (rapids run at 6000 mm/min).
    value_range: [-20000.0, 20000.0]

record: {dir: runs, flush_rows: 20, raw_samples: false, figures: false}
run: {settle_s: 10.0, max_time_s: 3600.0}

commission:
  # One learning cut at the job's starting depth, 0.2 mm (learn.ngc: a long pass at constant
  # depth; the operator sets it up); the design covers the job's depths 0.2 to 1.0 mm around it.
  depths_mm: [0.2]
  depth_range_mm: [0.2, 1.0]
  material_factor: 1.5
  parameter_uncertainty: 0.25
  steps: 180
