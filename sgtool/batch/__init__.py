"""`sgtool batch`: many sequences, one Ray task each, into one folder of run folders.

- :mod:`sgtool.batch.plan` — sequence lists, run names, the per-sequence job description;
- :mod:`sgtool.batch.job` — one sequence's work (slam, eval, exports), Ray-free, resumable;
- :mod:`sgtool.batch.scheduler` — the Ray side: connect, submit, wait, report progress;
- :mod:`sgtool.batch.summary` — ``DIR/summary.csv`` and ``DIR/summary.md``.

Nothing here imports torch or ray at module level; the job and the scheduler import them inside
the functions that need them.
"""
