"""Pipe-world simulator: scenarios, pipe geometry, crawler motion and sensor rendering.

Modules (see docs/architecture.md, "Simulator", and docs/scenarios.md):

* :mod:`pipeodo.services.sim.scenario` -- scenario TOML (mission, environment, robot, crawler);
* :mod:`pipeodo.services.sim.world` -- :class:`~pipeodo.services.sim.world.PipeWorld`, the true pipe;
* :mod:`pipeodo.services.sim.pipe_geometry` -- numba kernels of the centreline, wall and water;
* :mod:`pipeodo.services.sim.raycast` -- the numba ray caster built on them;
* :mod:`pipeodo.services.sim.motion` -- the true crawler trajectory (:class:`CrawlerTruth`);
* :mod:`pipeodo.services.sim.camera_render`, :mod:`pipeodo.services.sim.lidar_render` -- ray-cast sensors;
* :mod:`pipeodo.services.sim.simulate` -- scenario -> run log.

Only the numba cache purge runs here (the kernels of raycast.py and motion.py inline those of
pipe_geometry.py, and numba keys each cache by its own file), so ``import pipeodo.services.sim.x``
stays cheap.
"""

from pathlib import Path

from pipeodo.core.numba_cache import purge_stale_caches

NUMBA_DEPENDENCIES = ("pipe_geometry.py",)  # files whose kernels others in this package call or inline

purge_stale_caches(Path(__file__).parent, [Path(__file__).parent / f for f in NUMBA_DEPENDENCIES])
