# Hardware-in-the-loop over a serial DAQ: the cutting job of configs/end_milling_al2024.yaml
# (same job, model, gains, poles and safety limits) with backend.name serial, so the daemon
# talks the framed protocol of hal/protocol.py to a DAQ. On the bench the DAQ is
# `arsc-rt daq-sim`, which runs the plant described by backend.sim below behind a
# pseudo-terminal, in another process:
#
#     arsc-rt daq-sim configs/hil_serial.yaml --serial        # prints "port: /dev/pts/N" first
#     arsc-rt run configs/hil_serial.yaml --set backend.serial.port=/dev/pts/N \
#         --duration-s 20 --out runs/hil_serial
#
# backend.serial.port below is a placeholder; give the real port with --set as above
# (--set backend.port=/dev/pts/N is the short spelling).
# The acceptance tests run exactly this pair: tests/hil/test_hil_serial.py.
# Sections setpoint, measurement, actuator, limits, model, estimator, control, safety, run, commission: copied from configs/end_milling_al2024.yaml by `make presets`.
job: {name: end_milling_al2024_hil_serial, material: Al2024, tool_diameter_mm: 9.525, flutes: 4, spindle_rpm: 300,
  path_length_mm: 1000}
setpoint: {kind: constant, value: 150.0, entry_ramp_s: 0.0}
measurement:
  outputs:
  - {kind: force_peak, channel: force_n, scale: 150.0}
  - {kind: feed, channel: position_mm, scale: 900.0}
  window: control_period
actuator: {min_v: 0.0, max_v: 10.0, scale_v: 2.0, rate_v_per_s: 0.0, feed_per_volt_mm_min: 450.0}
limits: {feed_min_mm_min: 0.0, feed_max_mm_min: 5000.0}
model:
  n: 1
  m: 1
  d: 1
  computational_delay: 1
  inputs: 1
  regulated: [0]
  theta0:
  - [0.444137, 0.118954, 0.0125964, 0.024221]
  - [-0.278672, 0.507417, 0.249653, 0.193612]
  adapt: null
  known: null
  directions:
  - - [-0.108796, 0.423557, 0.0511301, 0.0939801]
  - - [0.0221505, -0.148152, -0.00958513, -0.0233889]
estimator:
  dead_zone: 0.0
  reset_period: 38
  k0: 22.9547
  forgetting: [0.7, 0.9]
control:
  period_s: 0.15
  pole_case: 1
  pole_cases:
    1:
      poles:
      - {r: 0.0, times: 3}
      - {r: 0.21, times: 6}
      set:
        control.structure.G0: &id001
        - [g01, 0.849366]
        - [0.0, 0.04614]
        control.structure.G1: &id002
        - [g11, 1.662525]
        - [0.0, g13]
        control.structure.G2: &id003
        - [0.575574]
        - [g22]
        control.structure.Ky: &id004
        - [g31, g32]
        control.structure.Ke: &id005
        - [1.342, 0.705772]
        control.structure.Kn: &id006
        - [k]
        setpoint.entry_ramp_s: 0.0
        control.acceptance.max_condition: 1960.0
    2:
      poles:
      - {r: 0.0, times: 3}
      - {r: 0.3, times: 6}
      set:
        control.structure.G0:
        - [g01, -0.891467]
        - [0.0, 0.080509]
        control.structure.G1:
        - [g11, 0.459271]
        - [0.0, g13]
        control.structure.G2:
        - [-0.004054]
        - [g22]
        control.structure.Ky:
        - [g31, g32]
        control.structure.Ke:
        - [-0.453218, 0.454231]
        control.structure.Kn:
        - [k]
        setpoint.entry_ramp_s: 0.0
        control.acceptance.max_condition: 3120.0
    3:
      poles:
      - {r: 0.0, times: 3}
      - {r: 0.2, deg: 48.16, times: 3}
      set:
        control.structure.G0:
        - [g01, 3.133192]
        - [0.0, -0.270014]
        control.structure.G1:
        - [g11, -2.856496]
        - [0.0, g13]
        control.structure.G2:
        - [-2.019095]
        - [g22]
        control.structure.Ky:
        - [g31, g32]
        control.structure.Ke:
        - [-1.400994, 0.645933]
        control.structure.Kn:
        - [k]
        setpoint.entry_ramp_s: 2.0
        control.acceptance.max_condition: 2340.0
    4:
      poles:
      - {r: 0.0, times: 3}
      - {r: 0.3, deg: 36.26, times: 3}
      set:
        control.structure.G0:
        - [g01, 0.5]
        - [0.0, 0.1]
        control.structure.G1:
        - [g11, 1.0]
        - [0.0, g13]
        control.structure.G2:
        - [1.0]
        - [g22]
        control.structure.Ky:
        - [g31, g32]
        control.structure.Ke:
        - [1.0, 1.0]
        control.structure.Kn:
        - [k]
        setpoint.entry_ramp_s: 0.0
        control.acceptance.max_condition: 2800.0
  structure:
    G0: *id001
    G1: *id002
    G2: *id003
    Ky: *id004
    Ke: *id005
    Kn: *id006
  acceptance: {max_residual: 1.0e-06, max_condition: 100000000.0, max_gain: 10000.0, max_spectral_radius: 0.999,
    max_compensator_radius: 1.0, robust_gain_margin: 0.25}
  gain_update_every: 1
timing: {sample_rate_hz: 400, estimator_budget_s: 0.14, gain_budget_s: 0.05, sampler: thread}
safety: {hard_force_limit_n: 300.0, stale_samples: 8, idle_feed_mm_min: 600.0, air_cut_force_n: 10.0, engaged_force_n: 40.0,
  breakage_drop_pct: 70.0}
backend:
  name: serial
  serial:
    port: /dev/pts/N
    baudrate: 921600
    timeout_s: 0.01
    reconnect_attempts: 2
    reconnect_delay_s: 0.005
    channels: [force_n, position_mm]
    value_range: [-5000.0, 5000.0]
  sim:
    plant: cutting
    depth_profile:
    - [0, 0.2]
    - [500, 1.0]
    - [1000, 0.2]
    noise_pct: 1.0
    seed: 1
    servo: {time_constant_s: 0.25, gain: 450.0, force_reaction_v_per_n: 0.013333333}
    cutting: {time_constant_s: 0.2, coefficient: 0.25}
record: {dir: runs, flush_rows: 20, raw_samples: false, figures: true}
run: {settle_s: 10.0}
commission:
  depths_mm: [0.2, 1.0]
  material_factor: 1.5
  parameter_uncertainty: 0.25
  noise_n: 0.993805
  learned_thetas:
  - - [0.444137, 0.118954, 0.0125964, 0.024221]
    - [-0.278672, 0.507417, 0.249653, 0.193612]
  - - [0.335341, 0.542511, 0.0637265, 0.118201]
    - [-0.256522, 0.359264, 0.240068, 0.170224]
