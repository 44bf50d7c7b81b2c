"""pipeodo: fallback odometry for in-pipe inspection crawlers.

This package holds the core (types, Lie groups, configuration, log and trajectory I/O,
evaluation, the simulator and the pipeline/CLI wiring). It must stay light to import:
no hardware library, and neither ``drivers``, ``fusion`` nor ``mapping`` is imported here.
"""

from pipeodo.errors import PipeodoError

__all__ = ["PipeodoError", "__version__"]
__version__ = "0.1.0"
