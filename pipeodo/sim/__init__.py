"""Pipe-world simulator: scenarios, pipe geometry, crawler motion and sensor rendering.

Modules (see docs/architecture.md, "Simulator", and docs/scenarios.md):

* :mod:`pipeodo.sim.scenario` -- scenario TOML (mission, environment, robot, crawler);
* :mod:`pipeodo.sim.world` -- :class:`~pipeodo.sim.world.PipeWorld`, the true pipe;
* :mod:`pipeodo.sim.motion` -- the true crawler trajectory (:class:`CrawlerTruth`);
* :mod:`pipeodo.sim.camera_render`, :mod:`pipeodo.sim.lidar_render` -- ray-cast sensors.

Nothing is imported here, so ``import pipeodo.sim.x`` stays cheap.
"""
