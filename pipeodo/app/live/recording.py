"""One live session into a directory: ``log/`` (run log), ``trajectory.tum``, ``summary.json``,
and ``intervals.jsonl`` when the estimator retired health intervals from memory."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from pipeodo.app.live.estimator import LiveEstimator, live_topics
from pipeodo.app.live.outputs import JsonlWriter
from pipeodo.core.jsonio import json_default_finite
from pipeodo.app.live.queues import SourceSpec
from pipeodo.app.live.runner import LiveRunner, LiveSummary
from pipeodo.core.config import RobotDescription
from pipeodo.core.errors import ConfigError

log = logging.getLogger(__name__)


def make_estimator(robot: RobotDescription, topics: Iterable[str], rates=None) -> LiveEstimator | None:
    """The live estimation session over what the sources record (:class:`LiveEstimator`: every
    sensor those topics carry, front-ends included, as ``pipeodo run`` on the recording), or None
    when the estimator cannot be imported (record only)."""
    try:
        return LiveEstimator(robot, topics, rates=rates)
    except ImportError as exc:
        log.warning("estimator not available (%s): recording only", exc)
        return None


def run_session(
    robot: RobotDescription,
    sources: list[SourceSpec] | Callable[[], list[SourceSpec]],
    outdir: str | Path,
    *,
    clock: Callable[[], int] = time.time_ns,
    estimate: bool = True,
    duration_s: float | None = None,
    status_address: tuple[str, int] | None = None,
    texts: Iterable[tuple[str, str]] = (),
    stop: threading.Event | None = None,
    flush_interval_s: float = 0.5,
    on_start: Callable[[LiveRunner], None] | None = None,
    topics: Iterable[str] | None = None,
    rates=None,
) -> LiveSummary:
    """Record (and estimate) one session into ``outdir``: ``log/`` (run log), ``trajectory.tum``,
    ``summary.json``, and ``intervals.jsonl`` when the estimator produced more health intervals
    than it keeps in memory (:data:`fusion.health.MAX_INTERVALS`): then that file lists every
    interval of the session, one JSON object per line, and the summary says so.

    ``topics``: what the sources will record, which decides what the estimator fuses (None: from
    the names of a list of sources; for a callable, IMU and CAN); ``rates``: the front-ends'
    :class:`~pipeodo.app.frontends.FrontendRates` (or text)."""
    from pipeodo.app.recorder import Recorder

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log"
    if log_path.exists():
        raise ConfigError(f"{log_path}: exists already; choose a new -o OUTDIR")
    if topics is None:
        topics = live_topics(robot, [s.name for s in sources] if isinstance(sources, list) else ("imu", "can"))
    estimator = make_estimator(robot, topics, rates) if estimate else None
    iv_sink = None
    if estimator is not None:
        # intervals beyond the in-memory bound go to disk (and the summary says where)
        health = estimator.estimator.health
        iv_sink = JsonlWriter(out / "intervals.jsonl")
        health.interval_sink = iv_sink
        health.intervals_file = str(iv_sink.path)
    t0 = clock()
    recorder = Recorder(log_path, robot, flush_interval_s=flush_interval_s, t0_ns=t0)
    for topic, text in texts:
        recorder.write_text(topic, t0, text)
    recorder.flush()
    if callable(sources):  # built (and the device models started) only now that the log is open
        sources = sources()
    runner = LiveRunner(robot, sources, clock=clock, recorder=recorder, estimator=estimator,
                        tum_path=(out / "trajectory.tum") if estimator is not None else None,
                        status_address=status_address, mode="live" if estimate else "record")
    if on_start is not None:
        on_start(runner)
    try:
        summary = runner.run(duration_s=duration_s, stop=stop)
    finally:
        recorder.close()
    summary.recorded = recorder.counts
    summary.drivers = {s.name: runner.status()["sensors"][s.name].get("driver") for s in sources}
    summary.drivers["estimator_errors"] = runner.estimator_errors
    summary.drivers["estimator_backlog_at_stop"] = runner.estimator_backlog_at_stop
    if estimator is not None:
        summary.drivers["estimator"] = _estimator_summary(estimator, iv_sink)
        summary.drivers["frontends"] = _frontends_summary(estimator, summary.duration_s)
    summary.drivers["source_errors"] = runner.source_errors
    (out / "summary.json").write_text(
        json.dumps(summary.as_dict(), indent=2, default=json_default_finite, allow_nan=False) + "\n", encoding="utf-8"
    )
    return summary


def _estimator_summary(estimator: LiveEstimator, iv_sink: JsonlWriter) -> dict:
    """The estimator's counters for summary.json; the intervals still in memory go to the file
    when it was opened (it then holds every one, in order)."""
    try:
        st = estimator.estimator.stats()
        out = {k: st.get(k) for k in ("received", "fused", "rejected", "rewinds", "nis", "intervals")}
        if iv_sink.opened:
            for iv in st.get("intervals") or ():
                iv_sink(iv)
            ret = dict(st["intervals_retired"])
            ret["note"] += f"; {iv_sink.path.name} lists all {iv_sink.count} intervals of the session"
            out["intervals_retired"] = ret
        return out
    finally:
        iv_sink.close()


def _frontends_summary(estimator: LiveEstimator, duration_s: float) -> dict | None:
    fe = estimator.session.frontends
    return fe.summary(duration_s) if fe is not None else None
