"""Measurement models, one file each.

Every model has a compiled residual over all sigma points, ``residual(x, X, z, params) -> Y``
with ``Y[i] = z (-) h(x (+) X[i])``, and a Python side that turns a measurement into
``(z, R, params)`` (or declines it, with a reason). :func:`fusion.update.unscented_update` is
the one update they all go through.
"""
