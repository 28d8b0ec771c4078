# The single-joint robot arm of 001 §5: track θr = (π/4) sin(πt/6) while the arm extends and
# retracts (its inertia, hence the input gain, varies by 2× over each cycle). The internal model
# is the reference's sinusoid, with the seeds' initial estimates (φ1, φ2, θ0) = (−1.89, 0.88, 0.35)
# (eq. 64) and fixed gains γ21 = γ22 = 0.5, γ4 = 1. The seeds update the gains and reset the
# covariance every 1 s (--set control.gain_update_every=20 --set estimator.reset_period=20);
# this preset updates the gains every step and resets every 5 steps, which tracks the varying
# input gain better. Pick the seeds' pole cases with --set control.pole_case=N (1..4).
job:
  name: robot_arm_tracking
  material: none
  path_length_mm: 1.0

setpoint: {kind: sinusoid, value: 0.0, amplitude: 0.7853981634, frequency_hz: 0.0833333333}

measurement:
  outputs:
    - {kind: value, channel: angle_rad, scale: 1.0}

# The seeds' input is nondimensional; 8.7 V per unit makes the paper's θ0 = 0.35 the plant's
# mean input gain (b1 = 0.028…0.056 rad/V per step² over the cycle).
actuator: {min_v: -10.0, max_v: 10.0, scale_v: 8.7, feed_per_volt_mm_min: 1.0}
limits: {feed_min_mm_min: 0.0, feed_max_mm_min: 1.0e6}

model:
  n: 2
  m: 0
  d: 1
  computational_delay: 1
  inputs: 1
  regulated: [0]
  theta0:                    # [-φ1, -φ2, θ0]
    - [1.89, -0.88, 0.35]
  # In closed loop a single sinusoid excites only two directions of the three parameters, so
  # adapting all three lets the estimate drift along the third (CASE 3 then goes unstable).
  # The arm's extension moves the model along one line: from θr = 0 (cos 2θr = 1, arm fully
  # extended) to θr = ±π/4 (cos 2θr = 0), Δ[-φ1, -φ2, θ0] = [0.1542, 0.0458, 0.2392] (001 eq. 44
  # with this actuator scale). The estimate adapts along that line, plus −φ2 on its own, because
  # the seeds' θ0 does not lie on it.
  directions:
    - [[0.154184, 0.045816, 0.23916], [0.0, 1.0, 0.0]]

estimator: {dead_zone: 0.0, reset_period: 5, k0: 1.0, forgetting: 1.0}

control:
  period_s: 0.05
  pole_case: 1
  pole_cases:
    1: [{r: 0.5, times: 5}]
    2: [{r: 0.75, times: 5}]
    3: [{r: 0.45}, {r: 0.5, deg: 40.5, times: 2}]
    4: [{r: 0.35}, {r: 0.4, deg: 53.5, times: 2}]
  structure:                 # 001 eq. 53-54
    G0: [[g0]]
    G1: [[g1]]
    G2: [[0.5, 0.5]]
    Ky: [[g3]]
    Ke: [[1.0]]
    Kn: [[k11, k12]]
  # The seeds' robot cases put the compensator's own pole γ0 outside the unit circle
  # (−1.39 … −2.59, 001 Fig. 4); the arm's input never saturates on this sinusoid, so the
  # compensator-stability check is relaxed to admit the seeds' designs, and so is the ±25 %
  # process-gain margin, which the seeds' case 3 and 4 designs do not have (the cutting presets
  # keep both checks).
  acceptance: {max_residual: 1.0e-6, max_condition: 1.0e8, max_gain: 1.0e4, max_spectral_radius: 0.999,
               max_compensator_radius: 3.0, robust_gain_margin: 0.0}
  gain_update_every: 1

timing: {sample_rate_hz: 400, estimator_budget_s: 0.040, gain_budget_s: 0.010, sampler: process}

safety:
  force_channel: none
  air_cut_force_n: 0.0
  engaged_force_n: 0.0

backend:
  name: robot_sim
  sim:
    plant: robot
    noise_pct: 0.0
    seed: 1
    robot: {wa: 0.2, period_s: 0.05}

record: {dir: runs, flush_rows: 20}
run: {duration_s: 36.0, settle_s: 12.0}
