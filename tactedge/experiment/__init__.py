"""The study's Table II as a resumable grid: methods × settings × seeds.

* :mod:`~tactedge.experiment.plan` — the profiles, the cells in run order, the
  encoder cache key;
* :mod:`~tactedge.experiment.cells` — one cell: pretrain (or reuse), fine-tune,
  score, record (torch only here, where a cell trains);
* :mod:`~tactedge.experiment.grid` — every unfinished cell over ``jobs`` processes;
* :mod:`~tactedge.experiment.report` and :mod:`~tactedge.experiment.table` —
  Table II's statistics, Markdown, JSON and plots from the finished cells.

Everything but a cell's training runs without torch (the robot-side install
plans a grid and refuses before writing anything).
"""
