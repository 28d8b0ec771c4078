# arsc-rt reference job: every key of the job schema, documented.
#
# This file is a valid, runnable job for the simulated cutting bench (backend.name: sim):
#
#     arsc-rt check configs/reference.yaml
#
# The schema (arsc_rt/config/schema.py) is strict: an unknown or misspelt key is an error,
# and so is a value out of range. Each key below is written out with the value this job
# uses; the comment gives its meaning, unit, default ("default:") and allowed values.
# A section you leave out takes its defaults, except the required ones: measurement,
# model, control and the backend's own section (backend.sim, backend.can or backend.serial).
#
# Units are carried in the key names: _n newtons, _mm millimetres, _mm_min mm/min,
# _v volts, _s seconds, _hz hertz, _rpm rev/min, _pct percent, _us microseconds.
# The controller itself works on nondimensional signals: each measured output is divided
# by its measurement.outputs[*].scale, and the command by actuator.scale_v.
#
# Any key can be overridden on the command line with a dotted path, for example
#     arsc-rt check configs/reference.yaml --set control.pole_case=3 --set model.theta0.0.1=0.2

# ------------------------------------------------------------------------------- job
# What is being cut (descriptive; flutes and spindle_rpm also set the tooth period).
job:
  name: reference            # Name in logs, records and the systemd status line; names the run directory
                             # record.dir/<name>, so it is a plain file name: letters, digits, spaces,
                             # '.', '_', '+', '-', starting with a letter or digit, at most 100
                             # characters (no '/', no '..'). default: "job"
  material: Al2024           # Workpiece material (free text). default: "Al2024"
  tool_diameter_mm: 9.525    # End-mill diameter, mm, > 0. default: 9.525
  flutes: 4                  # Number of teeth of the end mill, 1..16. default: 4
  spindle_rpm: 300.0         # Spindle speed, rev/min, > 0. default: 300.0
  path_length_mm: 1000.0     # Length of the tool path, mm, > 0; the job ends at its end. default: 1000.0

# -------------------------------------------------------------------------- setpoint
# The servo reference of the regulated output, in that output's physical unit (here N).
setpoint:
  kind: constant             # constant | sinusoid | modes. default: constant
                             #   constant: y_r = value (internal model of order 1)
                             #   sinusoid: y_r = value + amplitude*sin(2*pi*frequency_hz*t) (order 2)
                             #   modes:    internal model given by `polynomial` (order = its length)
  value: 150.0               # Constant component of the reference (N for a force_peak output). default: 150.0
  amplitude: 0.0             # Amplitude of the sinusoid (kind: sinusoid), same unit as value. default: 0.0
  frequency_hz: 0.0          # Frequency of the sinusoid, Hz, >= 0; must be > 0 for kind: sinusoid and
                             # below the control Nyquist frequency 0.5/control.period_s. default: 0.0
  polynomial: []             # kind: modes only: coefficients [c1, ..., cp] of the monic internal-model
                             # polynomial mu^p + c1 mu^(p-1) + ... + cp; required (non-empty) for modes.
                             # default: []
  entry_ramp_s: 0.0          # Soft entry, s, >= 0: on entering closed-loop control (the start of the cut,
                             # and re-entry after an air cut) the reference ramps from the measured output
                             # to the set point over this time instead of stepping. 0 = a step. default: 0.0

# ----------------------------------------------------------------------- measurement
# The measured outputs y_m, in order; their count is alpha (here 2).
measurement:
  outputs:                   # Required, at least one entry.
    - kind: force_peak       # force_peak | feed | value. force_peak = per-tooth peak of the channel,
                             # averaged over `window`; feed = feed rate derived from the position
                             # channel (mm/min); value = the channel's last value in the window.
      channel: force_n       # Backend channel to read. sim provides force_n and position_mm;
                             # robot_sim provides angle_rad; can/serial provide their `channels`.
      scale: 150             # Physical value that maps to 1.0 in the controller (here N), > 0. Required.
    - kind: feed
      channel: position_mm
      scale: 900             # mm/min that map to 1.0.
  window: control_period     # Window of the per-tooth peak average: control_period (the last control
                             # period) | revolution (the last spindle revolution) | tooth (the last
                             # tooth pass only). default: control_period

# -------------------------------------------------------------------------- actuator
# The command u: the feed-drive voltage.
actuator:
  min_v: 0.0                 # Lowest command, V, <= 0: the feed-hold command 0 V (zero feed) must lie
                             # inside [min_v, max_v]. default: 0.0
  max_v: 10.0                # Highest command, V; finite, > 0 and greater than min_v. Output limits
                             # double as anti-windup. default: 10.0
  scale_v: 2.0               # Volts that map to 1.0 in the controller, > 0. default: 2.0
  rate_v_per_s: 0.0          # Largest change of the command per second, V/s, >= 0; 0 = unlimited. default: 0.0
  manual_v: 0.0              # Command applied before automatic control starts (open loop / manual), V,
                             # within [min_v, max_v]. default: 0.0
  feed_per_volt_mm_min: 450.0  # The drive's nominal feed per volt at no load, (mm/min)/V, > 0: converts
                             # the idle and minimum feeds into commands. default: 450.0

# ---------------------------------------------------------------------------- limits
limits:
  feed_min_mm_min: 0.0       # Lowest allowed feed, mm/min, >= 0. default: 0.0
  feed_max_mm_min: 6000.0    # Highest allowed feed, mm/min, > 0 and greater than feed_min_mm_min.
                             # default: 6000.0
  feed_max_tolerance_pct: null  # How far, %, a measured feed may read over feed_max_mm_min before the
                             # feed governor cuts the command, 0..20. null: the feed slope's resolution,
                             # one sample at each end of the control period (2 / samples per period:
                             # 3.3 % at 400 Hz and 0.15 s). default: null

# ----------------------------------------------------------------------------- model
# ARMA model of the plant (docs/arsc.md, section 1):
#   y(t) = -A1 y(t-1) - ... - An y(t-n) + B0 u(t-d) + ... + Bm u(t-d-m) + w(t)
model:
  n: 1                       # Order of the output (A) polynomial, 1..8. default: 2
  m: 0                       # Order of the input (B) polynomial, 0..8. default: 0
  d: 1                       # Plant delay in samples of the control period, 1..8. default: 1
  computational_delay: 1     # Extra delay of the computation, control periods, 0..4: the command
                             # computed at tick t is applied at t+1 (docs/arsc.md, section 2). default: 1
  inputs: 1                  # Number of inputs beta, 1..8. default: 1
  regulated: [0]             # Indices into measurement.outputs of the regulated outputs (r of them),
                             # distinct, each below the number of outputs. default: [0]
  theta0:                    # Required. Initial estimates, one row per output (alpha rows), each row
                             # [-A1 ... -An, B0 ... Bm] flattened: alpha*n + beta*(m+1) values (here 3).
    - [0.4724, 0.1583, 0.0]
    - [-0.4512, 0.5488, 0.4512]
  adapt:                     # Adaptation mask, the shape of theta0: true = estimated on line,
                             # false = held at its theta0 value. null = adapt everything. default: null
    - [false, true, false]
    - [false, false, false]
  directions: null           # Per output, null or a list of direction rows (each of theta0's row length):
                             # that output adapts only along them, theta_i = theta0_i + sum_k w_k d_k (e.g.
                             # the line along which the depth of cut moves the model); it replaces the
                             # output's `adapt` row. null = use `adapt` for every output. default: null
  known: null                # Parameters known a priori, the shape of theta0 (true = known): kept at
                             # theta0 by the learning stage too, e.g. theta01 = 0 when the force does not
                             # respond to the drive voltage within one period. null = none. default: null

# ------------------------------------------------------------------------- estimator
# Recursive least squares with a dead zone (docs/arsc.md, section 1).
estimator:
  forgetting: [0.9, 1.0]     # Forgetting factor: one number for every output, or one per output;
                             # each in (0, 1]; 1 = no forgetting. default: 1.0
  reset_period: 0            # Reset the covariance to I/k0 every this many control steps, >= 0;
                             # 0 = never. default: 0
  k0: 1.0                    # Covariance reset value: P = I/k0, > 0. default: 1.0
  dead_zone: 0.0             # Dead zone delta on the normalised prediction error (no update while
                             # e^2/s <= delta^2), nondimensional, >= 0. default: 0.0

# --------------------------------------------------------------------------- control
control:
  period_s: 0.15             # Control period, s, > 0; must be a whole number of sample periods
                             # (1/timing.sample_rate_hz). default: 0.15
  poles: null                # Desired closed-loop poles, as a list of pole specs (see pole_cases);
                             # when given it is used instead of pole_case. default: null
  pole_case: 1               # Key of pole_cases to use when poles is null, >= 1. default: null
                             # (one of poles / pole_case is required)
  pole_cases:                # Named pole sets: case number -> list of pole specs. Each spec is
                             #   r:     magnitude, >= 0 and < 1 (inside the unit circle). Required.
                             #   deg:   angle in degrees; 0 (default) = one real pole at +r,
                             #          180 = a real pole at -r, otherwise the conjugate pair r∠±deg.
                             #   times: how many times the pole (or pair) repeats, 1..32. default: 1
                             # Every case must give exactly M = alpha*N + p*r + s poles, where
                             # N = max(n, d + computational_delay + m), p = internal-model order,
                             # r = number of regulated outputs, s = rows of G0 (here 2*2 + 1*1 + 2 = 7).
                             # A case may instead be a mapping with the other settings its design
                             # needs (dotted keys, as with --set), applied when the case is selected
                             # and under any --set; its poles then count against that design's M:
                             #   5: {poles: [{r: 0}, {r: 0.25, times: 6}], set: {control.structure.G0: [[g01, 0.4], [0, 0.1]]}}
                             # (configs/end_milling_al2024.yaml uses one for CASE 3). default: {}
    1:
      - {r: 0}
      - {r: 0.21, times: 6}
    2:
      - {r: 0}
      - {r: 0.3, times: 6}
    3:
      - {r: 0}
      - {r: 0.2, deg: 68.8, times: 3}
    4:
      - {r: 0}
      - {r: 0.3, deg: 51.8, times: 3}
  structure:                 # Required. Gain structure of the stabilising compensator and the feedback
                             # law (docs/arsc.md, section 4); each entry is a fixed number or the name of
                             # a free gain that the pole assignment solves for (each name used once):
                             #   eps(t+1) = G0 eps(t) + G1 y_m(t) + G2 eta(t)
                             #   u(t)     = Ky y_m(t) + Ke eps(t) + Kn eta(t)
    G0: [[g01, 0.5], [0, 0.1]]   # s x s (s = compensator order, here 2). default: []
    G1: [[g11, 1.0], [0, g13]]   # s x alpha. default: []
    G2: [[1.0], [g22]]           # s x p*r. default: []
    Ky: [[g31, g32]]             # beta x alpha. Required.
    Ke: [[1.0, 1.0]]             # beta x s. default: []
    Kn: [[k]]                    # beta x p*r. Required.
  initial_gains: {}          # Starting values of named free gains, name -> number; every name must
                             # appear in structure. default: {}
  acceptance:                # When a newly solved gain set is accepted (otherwise the last good
                             # gains are kept and the rejection is counted).
    max_residual: 1.0e-06    # Largest residual of the characteristic-polynomial coefficients, > 0.
                             # default: 1.0e-06
    max_condition: 1.0e+08   # Largest condition number of the linear system, > 0. default: 1.0e+08
    max_gain: 1.0e+04        # Largest absolute value of any free gain, > 0. default: 1.0e+04
    max_spectral_radius: 0.999  # Largest closed-loop pole magnitude, > 0. default: 0.999
    max_compensator_radius: 1.0  # Largest spectral radius of the compensator's own G0, > 0: above 1
                             # it is unstable by itself and a saturated drive makes it a limit
                             # cycle. default: 1.0
    robust_gain_margin: 0.25 # The loop must stay stable with the true process gain this fraction
                             # above or below the estimate, in [0, 1); 0 = not checked. default: 0.25
  gain_update_every: 1       # Solve for new gains after every this many estimator updates, >= 1. default: 1
  manual_steps: 0            # Control steps of open-loop (manual_v) input before switching to
                             # automatic, >= 0. default: 0

# ---------------------------------------------------------------------------- timing
timing:
  sample_rate_hz: 400.0      # Sampler rate, Hz, > 0 (400 Hz = the seeds' 2.5 ms interrupt). default: 400.0
  estimator_budget_s: 0.140  # Time allowed to the estimator per control period, s, > 0. default: 0.140
  gain_budget_s: 0.050       # Time allowed to the gain computation per update, s, > 0. default: 0.050
  gain_wait_s: null          # How long the input task waits for the gains of the estimate it has just
                             # made before it computes the period's input (the papers' order:
                             # estimate, gains, input), s, >= 0 and below estimator_budget_s; a solve
                             # not back by then acts from the next period. null = gain_budget_s (at
                             # most half estimator_budget_s); 0 = never wait. default: null
  sampler: process           # Where the sampler runs: process (its own process, owning the backend,
                             # ring buffer in shared memory; wake-up lateness independent of the GIL,
                             # see bench/bench_sampler.py) | thread (needed for python-can's
                             # in-process virtual bus). default: process
  ring_samples: 8192         # Capacity of the sample ring buffer, rows, >= 64 and at least 4 control
                             # periods of samples. default: 8192
  realtime:                  # Real-time scheduling (LimitRTPRIO/LimitMEMLOCK in the unit, see systemd/).
    sched_fifo: true         # Run the threads under SCHED_FIFO. default: true
    sampler_priority: 80     # SCHED_FIFO priority of the sampler, 1..99. default: 80
    estimator_priority: 60   # SCHED_FIFO priority of the estimator, 1..99. default: 60
    gain_priority: 40        # SCHED_FIFO priority of the gain computation, 1..99. default: 40
    mlockall: false          # Lock all memory (mlockall) to avoid page faults. default: false
    spin_us: 0.0             # Busy-wait this long before each sampler deadline, us, >= 0; 0 = sleep only.
                             # default: 0.0
    switch_interval_s: 1.0e-04  # sys.setswitchinterval while the sampler is a thread (the GIL
                             # hand-over period), s, > 0. default: 1.0e-04
    sampler_cpu: -1          # CPU to pin the sampler to, -1..8191; -1 = no pinning. default: -1
    gc_freeze: true          # Collect once and gc.freeze() the set-up heap before the backend goes live,
                             # in each process: a full garbage collection holds the GIL, and it then
                             # walks only what the run allocated (10-15 ms for the daemon's set-up
                             # heap otherwise). default: true

# ---------------------------------------------------------------------------- safety
safety:
  hard_force_limit_n: 300.0  # |force| above this on force_channel is a fault (feed hold), checked on every
                             # sample in the sampler, N, finite; when the regulated output is the force,
                             # at least 20 % above the largest set point (value, + amplitude for a
                             # sinusoid, in every pole case's settings too). default: 300.0
  force_channel: force_n     # Channel checked against the hard limit (every sample); with a force_peak
                             # output it must be one of the backend's channels. default: force_n
  stale_samples: 8           # Consecutive bad samples (non-finite, or stale: no new sequence number or a
                             # bit-for-bit repeat) tolerated before a sensor fault, >= 1. default: 8
  idle_feed_mm_min: 600.0    # Feed commanded during an air cut (open loop), mm/min, >= 0. default: 600.0
  air_cut_force_n: 10.0      # Measured peak below this while cutting is expected = air cut, N, >= 0.
                             # default: 10.0
  breakage_drop_pct: 70.0    # Relative force drop within one control period that signals tool breakage,
                             # %, in (0, 100]. default: 70.0
  engaged_force_n: 40.0      # Force above which the tool counts as engaged (for breakage detection), N,
                             # >= 0. default: 40.0
  degraded: hold_gains       # When the gain solver keeps failing: hold_gains (keep the last good gains)
                             # | fixed_law (switch to the fallback PI law). default: hold_gains
  degraded_after: 20         # Consecutive rejected gain updates that count as degraded health, >= 1.
                             # default: 20
  fallback_kp: 0.3           # Proportional gain of the fallback PI law u = u0 + kp e + ki sum(e)
                             # (nondimensional). default: 0.3
  fallback_ki: 0.3           # Integral gain of the fallback PI law (nondimensional). default: 0.3

# --------------------------------------------------------------------------- backend
# The hardware, chosen by name; the named backend needs its own section below.
backend:
  name: sim                  # sim (simulated cutting bench) | robot_sim (simulated robot joint, needs
                             # sim.plant: robot) | can (SocketCAN / python-can) | serial (pyserial)
                             # | linuxcnc (a LinuxCNC HAL component). default: sim
  sim:                       # Simulated bench (backend.name sim or robot_sim).
    plant: cutting           # cutting (for sim) | robot (for robot_sim). default: cutting
    depth_profile:           # Depth of cut along the path: [x_mm, depth_mm] points, x strictly
                             # increasing, depth >= 0; linear in between, zero outside.
                             # default: [[0, 0.2], [500, 1.0], [1000, 0.2]]
      - [0.0, 0.2]
      - [500.0, 1.0]
      - [1000.0, 0.2]
    noise_pct: 1.0           # Gaussian sensor noise, standard deviation in % of the set point
                             # (robot: of the reference amplitude), >= 0. default: 1.0
    seed: 1                  # Seed of the noise: a given seed gives the same run every time. default: 1
    runout_pct: 0.0          # Tool runout: tooth k's force is scaled by 1 + runout*cos(2*pi*k/flutes), %,
                             # >= 0. default: 0.0
    engagement: 0.5          # Fraction of each tooth period during which the tooth cuts (radial
                             # engagement), in (0, 1]. default: 0.5
    servo:                   # Feed drive: Tv dv/dt + v = Kv (V - Kr F).
      time_constant_s: 0.25  # Tv, s, > 0. default: 0.25
      gain: 450.0            # Kv, feed per volt at zero cutting force, (mm/min)/V, > 0. default: 450.0
      force_reaction_v_per_n: 0.013333333333333334  # Kr, volts of drive input cancelled per newton of
                             # cutting force, V/N, >= 0. default: 2/150
    cutting:                 # Cutting process: Tf dF/dt + F = Kc depth(x) v.
      time_constant_s: 0.20  # Tf, s, > 0. default: 0.20
      coefficient: 0.25      # Kc, steady peak force per (depth x feed), N/(mm * mm/min), > 0. default: 0.25
      wear_per_m: 0.0        # Tool wear: Kc rises by this fraction of itself per metre of cut (path travelled
                             # with a depth of cut > 0), >= 0; 0 = no wear. default: 0.0
      initial_cut_length_mm: 0.0  # Length the tool has already cut at the start of the job, mm, >= 0 (carries
                             # the wear from one job to the next). default: 0.0
    robot:                   # Single-joint robot arm of paper 001 section 5 (plant: robot only).
      M_kg: 100.0            # Mass M at arm length l, kg, > 0. default: 100.0
      Mc_kg: 125.0           # Counter-mass Mc at length lc, kg, > 0. default: 125.0
      m_kg: 10.0             # Mass m at length L, kg, > 0. default: 10.0
      L0_m: 0.8              # Nominal length L0 (L = L0 + dL cos 2*theta_r), m, > 0. default: 0.8
      lc0_m: 0.4             # Nominal length lc0 (lc = lc0 + dL cos 2*theta_r), m, > 0. default: 0.4
      l0_m: 0.5              # Nominal length l0 (l = l0 + dL cos 2*theta_r), m, > 0. default: 0.5
      dL_m: 0.2              # Length variation dL as the arm extends and retracts, m. default: 0.2
      Fv: 100.0              # Viscous friction coefficient Fv, > 0. default: 100.0
      kt: 1200.0             # Torque constant kt, > 0. default: 1200.0
      wa: 0.2                # Bound of the random perturbation of a1 (uniform in [0, wa] per plant
                             # step), >= 0. default: 0.2
      period_s: 0.05         # The plant's own discrete period T, s, > 0. default: 0.05
    faults: []               # Deterministic fault injection, a list of
                             #   {kind: nan | stale | spike | disconnect | breakage,
                             #    at_s: start time, s, >= 0 (required),
                             #    duration_s: s, >= 0; 0 = until the end (default 0),
                             #    value: spike newtons / breakage coefficient factor (default 0)}
                             # e.g. faults: [{kind: spike, at_s: 5.0, duration_s: 0.1, value: 400}]
                             # default: []
  # can:                     # CAN bus through python-can (backend.name: can).
  #   interface: socketcan   # python-can interface name (socketcan, virtual, pcan, ...). default: virtual
  #   channel: can0          # Interface channel. default: arsc0
  #   bitrate: 500000        # Bit rate, bit/s, > 0. default: 500000
  #   dbc_file: /etc/arsc-rt/hil_can.dbc  # Optional DBC file describing the frames (see configs/hil_can.dbc);
  #                          # must exist. A relative path is taken from the working directory
  #                          # (/var/lib/arsc-rt under systemd), so give an absolute one. default: null
  #   command_signal: command_v  # With dbc_file: the DBC signal that carries the actuator command (its
  #                          # message is the command frame). default: command_v
  #   timeout_s: 0.05        # Receive timeout, s, > 0. default: 0.05
  #   channels: [force_n, position_mm]  # Channel names the backend provides. default: [force_n, position_mm]
  #   signals:               # Channel name -> field of a CAN frame: little-endian integer at a byte
  #                          # offset, value = raw*scale + offset. default: {}
  #                          # (the frames of configs/hil_can.dbc, written out by hand:)
  #     force_n:
  #       arbitration_id: 0x100  # Frame id, 0..0x1FFFFFFF. Required.
  #       start_byte: 0      # Byte offset in the frame, 0..63. default: 0
  #       length: 4          # Field length in bytes: 1 | 2 | 4. default: 2
  #       signed: true       # Two's-complement field. default: true
  #       scale: 0.001       # Physical units per raw count. default: 1.0
  #       offset: 0.0        # Physical offset. default: 0.0
  #     position_mm: {arbitration_id: 0x100, start_byte: 4, length: 4, signed: true, scale: 0.001}
  #   command: {arbitration_id: 0x200, start_byte: 0, length: 2, signed: true, scale: 0.001}
  #                          # The actuator frame without a DBC file (same fields as a signal, volts).
  #                          # default: null
  #   value_range: [-1.0e+6, 1.0e+6]  # Physical range of every channel; values outside are rejected
  #                          # and counted. default: [-1.0e+6, 1.0e+6]
  #   safe_command_v: 0.0    # Feed-hold command written on activate, deactivate and every fault, V:
  #                          # the command that stops the feed, so 0.0 (anything else is refused).
  #                          # default: 0.0
  # serial:                  # Serial link through pyserial (backend.name: serial).
  #   port: /dev/ttyUSB0     # Device path. default: /dev/ttyUSB0
  #   baudrate: 921600       # Baud rate, > 0. default: 921600
  #   timeout_s: 0.05        # Read timeout, s, > 0. default: 0.05
  #   reconnect_attempts: 3  # Reconnection attempts after a lost link, >= 0. default: 3
  #   reconnect_delay_s: 0.2 # Wait between attempts, s, >= 0. default: 0.2
  #   channels: [force_n, position_mm]  # Channel names, in the order of the fields of a line.
  #                          # default: [force_n, position_mm]
  #   value_range: [-1.0e+6, 1.0e+6]  # Physical range of every channel; values outside are rejected
  #                          # and counted. default: [-1.0e+6, 1.0e+6]
  #   safe_command_v: 0.0    # Feed-hold command written on activate, deactivate and every fault, V:
  #                          # the command that stops the feed, so 0.0 (anything else is refused).
  #                          # default: 0.0
  # linuxcnc:                # LinuxCNC: arsc-rt as the userspace HAL component on motion.adaptive-feed
  #                          # (backend.name: linuxcnc; configs/linuxcnc/arsc.hal wires it).
  #   component: arsc        # HAL component name (pins arsc.force, arsc.adaptive-feed, ...). default: arsc
  #   force_scale_n: 1.0     # Newtons per unit of the force pin, > 0. default: 1.0
  #   units_mm: 1.0          # Millimetres per machine unit (25.4 for inches), > 0. default: 1.0
  #   manual_adaptive_feed: 1.0  # adaptive-feed while the program has control off (enable pin low),
  #                          # 0..1; 1 = the programmed F. default: 1.0
  #   setpoint_pin: true     # Take the set point from the setpoint pin (M67/M68; <= 0 = the job's).
  #                          # default: true
  #   wait_for_enable_s: 0.0 # If > 0, activation waits this long for the enable pin (M62/M64),
  #                          # heartbeat running, adaptive-feed 0. default: 0.0
  #   watchdog: true         # Arm LinuxCNC's watchdog (pulse active until watchdog-ok) and watch it.
  #                          # default: true
  #   watchdog_trip: rearm   # After a trip (the daemon stalled, HAL held the feed): rearm | fault.
  #                          # default: rearm
  #   arm_timeout_s: 2.0     # watchdog-ok must come up this soon after activation, s. default: 2.0
  #   sched_fifo_priority: 70  # SCHED_FIFO of the activating thread (0 = leave it; never lowered).
  #                          # default: 70
  #   python_dir: /usr/lib/python3/dist-packages  # Where LinuxCNC's _hal extension is (loaded by
  #                          # path). default: /usr/lib/python3/dist-packages
  #   channels: [force_n, position_mm, feed_mm_min]  # Names of the force, position and feed channels.
  #                          # default: [force_n, position_mm, feed_mm_min]
  #   value_range: [-1.0e+6, 1.0e+6]  # Physical range of every channel; values outside read NaN.
  #                          # default: [-1.0e+6, 1.0e+6]
  #   safe_command_v: 0.0    # Feed-hold command: adaptive-feed 0 (anything else is refused).
  #                          # default: 0.0

# ---------------------------------------------------------------------------- record
record:
  dir: runs                  # Directory of the run records (relative to the working directory; under
                             # systemd that is /var/lib/arsc-rt); must take files (check writes and
                             # removes a probe file). default: runs
  flush_rows: 20             # Write the record to disk every this many rows, >= 1. default: 20
  raw_samples: false         # Also record every raw sample (large). default: false
  figures: true              # Draw the summary figures at the end of a run. default: true

# --------------------------------------------------------------------------- service
service:
  watchdog_s: 5.0            # Seconds between WATCHDOG=1 pings when NOTIFY_SOCKET/WATCHDOG_USEC do not
                             # say (under systemd the pings follow WatchdogSec/2), > 0. default: 5.0
  status_every_s: 1.0        # Seconds between STATUS= updates to systemd, > 0. default: 1.0

# ------------------------------------------------------------------------------- run
run:
  duration_s: 0.0            # Duration of the run, s, >= 0; 0 = until the path is finished. default: 0.0
  settle_s: 10.0             # Closed-loop time after which the error statistics are measured, s, >= 0.
                             # default: 10.0
  max_time_s: 600.0          # Upper bound of simulated time (guards against a job that never ends),
                             # s, > 0. default: 600.0

# ------------------------------------------------------------------------ commission
commission:                  # The learning cut and the automatic robust design (`arsc-rt learn`,
                             # `arsc-rt design --auto`, `arsc-rt tune`).
  depths_mm: null            # Depths of cut of the learning cuts, mm, each > 0. On the simulated
                             # bench each is a constant-depth cut; on a machine the operator sets each
                             # one up. Two or more give the adaptation direction from data; null = one
                             # cut on the job's own path. default: null
  depth_range_mm: null       # Declared [min, max] depth of the job, mm, for the robust design.
                             # default: null (the learning depths)
  material_factor: 1.5       # The process gain may be this factor above or below the learned one,
                             # in [1, 10]. default: 1.5
  parameter_uncertainty: 0.25  # Relative error of the other parameters the design must tolerate,
                             # in [0, 1). default: 0.25
  steps: 180                 # Control periods of excitation per learning cut, 40..5000. default: 180
  seed: 7                    # Seed of the excitation sequence. default: 7
  force_fraction: 0.75       # The excitation keeps the force under this fraction of
                             # safety.hard_force_limit_n, in (0, 1). default: 0.75
  noise_n: null              # Force noise per control period (N rms) the design assumes; `learn`
                             # writes the learning cut's residual here. null = 1 % of the set point.
                             # default: null
  learned_thetas: null       # The models fitted to the first and the deepest learning cut (written
                             # by `learn`): the plant family the design's simulations run on.
                             # default: null
  simulation_model: null     # The learning cuts' model with the best hold-out error, when the design
                             # uses another structure (written by `tune`): the plant of the design's
                             # simulation checks, so they see what the design model leaves out.
                             # As a mapping: {n: 2, m: 1, d: 1, thetas: [θ at the first cut,
                             # θ at the deepest cut]}. default: null

# ------------------------------------------------------------------------------ shop
# Shop-floor supervision (optional; see configs/tools/table.yaml and configs/tools_job.yaml):
# the per-tool table, graded overload reactions, wear tracking and the savings history.
# shop:
#   tools_file: tools/table.yaml  # The tool table (tools: keyed by tool number), relative to this file. Required.
#   tool: 1                  # The tool in the spindle at the start of the job, 0..99999. Required.
#   tool_changes:            # Tool changes along the path, x_mm strictly increasing (a backend that reports
#                            # its tool changes it instead). default: []
#     - {x_mm: 500.0, tool: 2}  # x_mm: position along the path (the integral of the measured feed), mm, >= 0.
#   engagement_mm: 0.5       # Declared depth of cut, mm, > 0, or [[x_mm, depth_mm], ...] along the path:
#                            # the wear estimate is the process gain divided by it. default: null (no estimate)
#   history: true            # Append the job's savings and wear figures to record.dir/history.sqlite.
#                            # default: true
#   teach_in: []             # Tools (with learned_setpoint in the table) whose cut in this job is their
#                            # teach-in: control off at the programmed feed, the reference force stored
#                            # beside the table (docs/shop.md). default: []

# --------------------------------------------------------------------------- metrics
metrics:                     # Prometheus metrics of `arsc-rt run` (needs the extra: pip install
                             # 'arsc-rt[metrics]'; the daemon runs without it while disabled).
  enabled: false             # Serve the metrics. default: false
  address: 127.0.0.1         # IP address the HTTP endpoint listens on; 0.0.0.0 = every interface.
                             # default: 127.0.0.1
  port: 9732                 # TCP port, 0..65535; 0 = any free port (the `metrics_serving` event
                             # names it). default: 9732
  textfile: null             # Also write the metrics to this .prom file (in an existing directory)
                             # for node_exporter's textfile collector, every textfile_every_s and at
                             # stop (written aside, then renamed over it). default: null
  textfile_every_s: 10.0     # Seconds between two writes of the text file, 0.1..3600. default: 10.0
  labels:                    # Labels on every metric, to tell the daemons of a fleet apart.
    machine: null            # The machine; null = the host name. default: null
    job: null                # The job; null = job.name. default: null
