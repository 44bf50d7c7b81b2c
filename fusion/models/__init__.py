"""Measurement models, one file each.

Every model has a compiled residual over all sigma points, ``residual(x, X, z, params) -> Y``
with ``Y[i] = z (-) h(x (+) X[i])``, and a Python side that turns an input into one return type
(:mod:`fusion.models.measurement`): a ``Measurement`` (residual, z, R, params; its dimension is
R's) or a ``Rejection`` with its reason. :func:`fusion.update.unscented_update` is the one update
they all go through (by :class:`fusion.updaters.shared.SharedUpdate`).
"""
