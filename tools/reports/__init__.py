"""Reports from recorded runs, from their folders alone (PNG figures, markdown, CSV).

- :mod:`tools.reports.runs` — a run folder as :class:`~tools.reports.runs.RunData`, labels;
- :mod:`tools.reports.figures` — the run figures shared by the reports (paths, time series,
  region bars);
- :mod:`tools.reports.ekf` — the EKF figures and figures of merit (paper Figs. 14–16);
- :mod:`tools.reports.run` — ``srpt report``: one or more runs side by side;
- :mod:`tools.reports.experiment` — ``srpt experiment``: the paper's results table and
  figures;
- :mod:`tools.reports.sweep` — ``srpt sweep-report``: figures and tables of a sweep.

matplotlib is imported only inside the functions that draw.
"""
