"""Field report of a run: :mod:`pipeodo.report.plots` (matplotlib PNGs) and :mod:`pipeodo.report.html`.

Core module: it works on a summary dict and plain arrays, and imports neither ``fusion``,
``mapping`` nor ``drivers``; matplotlib is imported lazily by the plotting functions.
"""
