# The seeds' end-milling simulation (000 §3) on the simulated bench: Al2024, a 3/8" four-flute
# end mill at 300 rpm, peak-force set point 150 N, depth of cut 0.2 → 1.0 → 0.2 mm along a
# 1000 mm path. The default model is the physically structured one of ARSC_NOTES §7 (n = 1,
# θ01 = 0): θ0 is the seeds' discrete plant (000 eq. 27–28) at the 0.2 mm starting depth, and in
# closed loop only the process gain g (force per feed, which the depth of cut changes) is adapted,
# with forgetting 0.9. `arsc-rt learn` fits θ0 from an open-loop excitation instead (README).
# configs/end_milling_al2024_seeds.yaml is the seeds-faithful variant (ARV(2), all adapted).
# Pick the seeds' pole cases with --set control.pole_case=N (N = 1..4); CASE 3 brings a model
# and fixed gains of its own (see control.pole_cases). Every reference key is documented in
# configs/reference.yaml.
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
  n: 1
  m: 0
  d: 1
  computational_delay: 1
  inputs: 1
  regulated: [0]
  # rows: [-A1[i,0], -A1[i,1], B0[i]] for i = force, feed (nondimensional)
  theta0:
    - [0.4724, 0.1583, 0.0]
    - [-0.4512, 0.5488, 0.4512]
  adapt:
    - [false, true, false]
    - [false, false, false]
  known:             # θ01 = 0: the force does not respond to the drive voltage within one period
    - [false, false, true]
    - [false, false, false]

estimator: {dead_zone: 0.0, reset_period: 0, k0: 1.0, forgetting: [0.9, 1.0]}

control:
  period_s: 0.15
  pole_case: 1
  pole_cases:
    # One pole at 0: with B0 of rank 1 < α and d_total = 2, z = 0 is a fixed mode (ARSC_NOTES §5).
    1: [{r: 0.0}, {r: 0.21, times: 6}]
    2: [{r: 0.0}, {r: 0.3, times: 6}]
    # CASE 3 needs its own design. With the seeds' fixed gains (eq. 32) these poles make the
    # compensator itself unstable (γ01 = Σp − trace Φ − 1 − γ03 ≈ −1.6), and a saturated feed
    # drive then locks the loop into a 0 V / 10 V oscillation; the n = 1, m = 0 model is also
    # too far from the sampled bench for these fast, lightly damped poles (the frozen-time
    # oracle fails with it too). So this case uses
    #  - the bench's exact control-rate model (n = 1, m = 1: the averaged force and feed of a
    #    window respond to the drive voltage held over it; arsc_rt.sim.truth.lifted_theta) at
    #    the 0.2 mm starting depth, adapted along the line on which the depth of cut moves its
    #    force row (θ(1.0 mm) − θ(0.2 mm)), the feed row held;
    #  - fixed gains chosen for a stable compensator, little noise gain, tracking of a depth
    #    ramp and robustness to a ±25 % depth error at these poles (ARSC_NOTES §5 allows any
    #    fixed entries: they only have to leave the gain equations regular);
    #  - a soft entry: its high gains at the shallow 0.2 mm start would otherwise chatter the
    #    drive between 0 and 10 V for a few seconds and overshoot to ~195 N.
    # It has 9 closed-loop states, 3 of them fixed modes at z = 0.
    3:
      poles: [{r: 0.0, times: 3}, {r: 0.2, deg: 68.8, times: 3}]
      set:
        model.m: 1
        model.theta0: [[0.444363, 0.117779, 0.012749, 0.024875], [-0.281506, 0.508784, 0.249409, 0.193412]]
        model.adapt: [[false, false, false, false], [false, false, false, false]]
        model.known: null
        model.directions: [[[-0.106855, 0.421286, 0.049768, 0.094477]], null]
        control.structure.G0: [[g01, 1.3875], [0.0, -0.89]]
        control.structure.G1: [[g11, 3.8568], [0.0, g13]]
        control.structure.G2: [[1.7877], [g22]]
        control.structure.Ke: [[1.0017, -2.2592]]
        setpoint.entry_ramp_s: 3.0
    4: [{r: 0.0}, {r: 0.3, deg: 51.8, times: 3}]
  structure:         # 000 eq. 10-11 with the fixed gains of eq. 32
    G0: [[g01, 0.5], [0.0, 0.1]]
    G1: [[g11, 1.0], [0.0, g13]]
    G2: [[1.0], [g22]]
    Ky: [[g31, g32]]
    Ke: [[1.0, 1.0]]
    Kn: [[k]]
  acceptance: {max_residual: 1.0e-6, max_condition: 1.0e8, max_gain: 1.0e4, max_spectral_radius: 0.999}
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
