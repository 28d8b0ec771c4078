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
job:
  name: end_milling_al2024_hil_serial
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
    # CASE 3 carries its own design, the same as in configs/end_milling_al2024.yaml (see there).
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

# The sampler runs as a thread here, as in the acceptance runs; a pty works across processes,
# so --set timing.sampler=process can run it in a process of its own instead.
timing: {sample_rate_hz: 400, estimator_budget_s: 0.140, gain_budget_s: 0.050, sampler: thread}

safety:
  hard_force_limit_n: 300.0
  stale_samples: 8
  idle_feed_mm_min: 600.0
  air_cut_force_n: 10.0
  engaged_force_n: 40.0
  breakage_drop_pct: 70.0

backend:
  name: serial
  serial:
    port: /dev/pts/N           # placeholder: --set backend.serial.port=/dev/pts/N (daq-sim prints it)
    baudrate: 921600           # a pty ignores it; 22-byte frames at 400 Hz need 88 kbit/s on a real line
    # How long a read waits for a new frame before it repeats the last one (a stale sample).
    # Each stale read blocks this long, so a frozen DAQ reaches feed hold after
    # (safety.stale_samples + 1) x timeout_s: 90 ms here, 450 ms with the 0.05 s default.
    # Four sample periods still ride out a late or lost frame without a stale sample.
    timeout_s: 0.01
    # A lost link is retried within about one stale_samples budget (2 x 5 ms), so feed hold
    # follows a dead DAQ at once instead of after seconds of reconnecting.
    reconnect_attempts: 2
    reconnect_delay_s: 0.005
    channels: [force_n, position_mm]
    # Physical range of both channels (force in N, position in mm): wider than anything the
    # bench produces (hard_force_limit_n 300, path 1000 mm), narrow enough to reject junk.
    value_range: [-5000.0, 5000.0]
  # The plant the DAQ emulator (arsc-rt daq-sim) runs; the daemon itself ignores it.
  # The same bench as configs/end_milling_al2024.yaml.
  sim:
    plant: cutting
    depth_profile: [[0, 0.2], [500, 1.0], [1000, 0.2]]
    noise_pct: 1.0
    seed: 1
    servo: {time_constant_s: 0.25, gain: 450.0, force_reaction_v_per_n: 0.013333333}
    cutting: {time_constant_s: 0.20, coefficient: 0.25}

record: {dir: runs, flush_rows: 20, raw_samples: false, figures: true}
run: {settle_s: 10.0}
