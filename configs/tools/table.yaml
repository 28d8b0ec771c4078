# arsc-rt tool table: what applies while each tool is in the spindle (see arsc_rt/config/tools.py).
#
# A job names its table and its first tool in its shop: section (configs/tools_job.yaml);
# the values of a tool apply from the tool change on. Every key is optional except the
# tool number; an absent value is the job's own (setpoint.value, limits.*, safety.idle_feed_mm_min,
# setpoint.entry_ramp_s). Validated as strictly as a job: an unknown key, a NaN, a string for
# a number is one error line naming the key (exit 2).
tools:
  1:
    description: 4-flute end mill 9.525 mm, roughing
    setpoint_n: 150.0          # Force set point, N, > 0 (at most hard_force_limit_n / 1.2). Or, instead,
                               # a learned one: learned_setpoint: {factor: 1.0, skip_s: 1.0} (set point =
                               # factor x the reference force of the tool's teach-in cut, a job with
                               # shop.teach_in: [1] at programmed_feed_mm_min; kept in table.learned.json).
    feed_min_mm_min: 1200.0    # Feed floor, mm/min: the command never asks for less; the overload
                               # reaction watches the force while the command sits on it.
    feed_max_mm_min: 6000.0    # Highest feed, mm/min.
    idle_feed_mm_min: 600.0    # Feed of an air cut (open loop), mm/min.
    entry_ramp_s: 0.0          # Soft entry: the reference ramps to the set point over this time, s.
    overload:                  # Graded overload reaction.
      reaction: alarm          # alarm | feed_hold | feed_hold_stop
      margin_pct: 10.0         # Force above the set point by this much, %,
      time_s: 0.45             # for longer than this, s, with the command on the feed floor.
    wear:                      # Wear limits on the cutting coefficient (process gain per depth).
      reference_coefficient: 0.25  # The fresh tool's, N/(mm·mm/min); absent = its first job's estimate.
      warning: 1.3             # wear_warning at this multiple of the reference, > 1.
      limit: 1.5               # wear_limit at this multiple, > warning.
      min_periods: 100         # Wear estimates (control periods at the set point) of the tool in this job
                               # before its wear is judged: their running median resists a hard spot.
    learned_model: null        # A fragment of `arsc-rt learn --out`, relative to this file: the model
                               # of a job that starts with this tool, and the model that takes over
                               # at a change to this tool in the middle of a job (same structure).
  2:
    description: 4-flute end mill 9.525 mm, finishing
    setpoint_n: 100.0
    feed_min_mm_min: 900.0
    feed_max_mm_min: 3000.0
    idle_feed_mm_min: 400.0
    overload: {reaction: feed_hold, margin_pct: 10.0, time_s: 0.45}
    wear: {warning: 1.3, limit: 1.5}
