"""pipeodo: fallback odometry for in-pipe inspection crawlers.

Three layers, one folder each: ``pipeodo.core`` (types, Lie groups, configuration, camera,
errors, trajectories), ``pipeodo.services`` (log I/O, simulator, evaluation, reports) and
``pipeodo.app`` (the estimation session, replay, live, check, CLI). It must stay light to
import: no hardware library, and neither ``drivers``, ``fusion`` nor ``mapping`` is imported here.
"""

from pipeodo.core.errors import PipeodoError

__all__ = ["PipeodoError", "__version__"]
__version__ = "0.1.0"
