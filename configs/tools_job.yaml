# A bench job with the shop-floor supervision: the tool table configs/tools/table.yaml, tool 1 at the
# start, a change to tool 2 at x = 500 mm, the wear estimate normalised by the declared depth.
#
#     arsc-rt simulate configs/tools_job.yaml
#     arsc-rt history runs            # the savings and wear history of the record folder
job:
  name: tools_job
  flutes: 4
  spindle_rpm: 300.0
  path_length_mm: 1000.0
setpoint:
  value: 150.0
measurement:
  outputs:
    - {kind: force_peak, channel: force_n, scale: 150}
    - {kind: feed, channel: position_mm, scale: 900}
model:
  n: 1
  m: 0
  d: 1
  theta0:
    - [0.4724, 0.1583, 0.0]
    - [-0.4512, 0.5488, 0.4512]
  adapt:
    - [false, true, false]
    - [false, false, false]
estimator:
  forgetting: [0.9, 1.0]
control:
  period_s: 0.15
  pole_case: 1
  pole_cases:
    1:
      - {r: 0}
      - {r: 0.21, times: 6}
  structure:
    G0: [[g01, 0.5], [0, 0.1]]
    G1: [[g11, 1.0], [0, g13]]
    G2: [[1.0], [g22]]
    Ky: [[g31, g32]]
    Ke: [[1.0, 1.0]]
    Kn: [[k]]
safety:
  hard_force_limit_n: 300.0
backend:
  name: sim
  sim:
    depth_profile: [[0.0, 0.5], [1000.0, 0.5]]
    noise_pct: 1.0
    seed: 1
    cutting: {coefficient: 0.25, wear_per_m: 0.0, initial_cut_length_mm: 0.0}
record:
  figures: false
run:
  settle_s: 5.0
shop:
  tools_file: tools/table.yaml # The tool table, relative to this file.
  tool: 1                      # The tool in the spindle at the start.
  tool_changes:                # Tool changes along the path (a machine reports its tool instead).
    - {x_mm: 500.0, tool: 2}
  engagement_mm: 0.5           # Declared depth of cut (mm), or [[x_mm, depth_mm], ...] along the path.
  history: true                # Append the job to record.dir/history.sqlite.
  teach_in: []                 # Tools (with learned_setpoint) whose cut in this job is their teach-in.
