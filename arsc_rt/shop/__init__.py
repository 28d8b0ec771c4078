"""Shop-floor supervision around the control law: the per-tool table, graded overload
reactions, wear tracking from the estimator's process gain, and the savings history.

- :mod:`arsc_rt.shop.supervisor`: the per-period part, run by the input task (tool changes,
  reactions, the on-line wear estimate, the per-tool savings figures);
- :mod:`arsc_rt.shop.history`: the history database (SQLite in the record folder), the
  ``arsc-rt history`` table and plot.
"""
