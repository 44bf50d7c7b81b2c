"""The live runner (``pipeodo live``, ``pipeodo record``), one job per module:

* :mod:`~pipeodo.app.live.queues` -- ``SourceSpec``, ``Source``, ``TimeOrderedQueue``, ``Inbox``;
* :mod:`~pipeodo.app.live.health` -- ``SensorHealth`` (what the runner sees of each source);
* :mod:`~pipeodo.app.live.outputs` -- ``TumWriter``, ``JsonlWriter``, ``StatusPublisher``, ``parse_address``;
* :mod:`~pipeodo.app.live.estimator` -- ``LiveEstimator``: the estimation session of ``pipeodo run``
  (:class:`pipeodo.app.session.EstimationSession`) streaming odometry;
* :mod:`~pipeodo.app.live.runner` -- ``LiveRunner`` (threads: sources, dispatcher, recorder, estimator,
  status) and ``EncoderChainage``;
* :mod:`~pipeodo.app.live.recording` -- ``run_session``: one session into a directory;
* :mod:`~pipeodo.app.live.hardware` -- ``HardwarePorts``, ``build_hardware_sources`` and the driver adapters;
* :mod:`~pipeodo.app.live.sim_motion`, :mod:`~pipeodo.app.live.sim_sources`,
  :mod:`~pipeodo.app.live.sim_rig` -- ``SimRig``: device models behind ``--simulate``.

Imports go one way: sim_* -> hardware -> queues; recording -> runner -> estimator, health,
outputs, queues. Nothing here imports the simulation unless ``--simulate`` asks for it.
"""

from pipeodo.app.live.estimator import LiveEstimator, StreamEstimator, live_topics
from pipeodo.app.live.hardware import HardwarePorts, build_hardware_sources
from pipeodo.app.live.health import SensorHealth
from pipeodo.app.live.outputs import JsonlWriter, StatusPublisher, TumWriter, parse_address, quat_wxyz_to_rpy_deg
from pipeodo.app.live.queues import Inbox, Source, SourceSpec, TimeOrderedQueue
from pipeodo.app.live.recording import run_session
from pipeodo.app.live.runner import EncoderChainage, LiveRunner, LiveSummary

__all__ = ["EncoderChainage", "HardwarePorts", "Inbox", "JsonlWriter", "LiveEstimator", "LiveRunner", "LiveSummary",
           "SensorHealth", "Source", "SourceSpec", "StatusPublisher", "StreamEstimator", "TimeOrderedQueue",
           "TumWriter",
           "build_hardware_sources", "live_topics", "parse_address", "quat_wxyz_to_rpy_deg", "run_session"]
