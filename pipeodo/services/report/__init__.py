"""Field report of a run: :mod:`pipeodo.services.report.plots` (matplotlib PNGs) and
:mod:`pipeodo.services.report.html`.

Core module: it works on a summary dict and plain arrays, and imports neither ``fusion``,
``mapping`` nor ``drivers``; matplotlib is imported lazily by the plotting functions.
"""
