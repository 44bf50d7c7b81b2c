"""The core: types, Lie groups, configuration, camera model, errors, TOML, geodesy, trajectories.

Imports nothing of pipeodo beyond the core."""
