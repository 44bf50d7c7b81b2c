"""Pipe-world simulator: scenarios, pipe geometry, crawler motion and sensor rendering.

Modules (see docs/architecture.md, "Simulator", and docs/scenarios.md):

* :mod:`pipeodo.services.sim.scenario` -- scenario TOML (mission, environment, robot, crawler);
* :mod:`pipeodo.services.sim.world` -- :class:`~pipeodo.services.sim.world.PipeWorld`, the true pipe;
* :mod:`pipeodo.services.sim.motion` -- the true crawler trajectory (:class:`CrawlerTruth`);
* :mod:`pipeodo.services.sim.camera_render`, :mod:`pipeodo.services.sim.lidar_render` -- ray-cast sensors.

Nothing is imported here, so ``import pipeodo.services.sim.x`` stays cheap.
"""
