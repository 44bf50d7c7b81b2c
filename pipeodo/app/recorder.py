"""Crash-safe recorder: every measurement of a live session into a run log (``pipeodo.services.io.LogWriter``).

Power-cut budget (issue 7: at most one second of data lost). Data reaches the disk after
three stages, each bounded:

1. the live runner's time-ordered queue holds a message for ``filter.max_lag_s`` (0.25 s by
   default) so that the log is in time order;
2. the LogWriter keeps the current MCAP chunk in memory and closes + fsyncs it whenever
   ``flush_interval_s`` of *log time* has passed since the last flush;
3. log time only advances while messages arrive, so this recorder also flushes on the *wall
   clock*: a background thread calls ``flush()`` every ``flush_interval_s`` if anything was
   written since (a session whose only topics are slow still reaches the disk).

With the default ``flush_interval_s = 0.5`` the worst case is 0.25 + 0.5 s plus one fsync;
``tests/pipeodo/test_recorder_kill.py`` kills a ``pipeodo record`` process with SIGKILL and
checks the loss on the log read back.

The LogWriter is not thread-safe; every call goes through one lock here, so sources,
dispatcher and estimator threads may all record.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from pipeodo.core.config import RobotDescription
from pipeodo.core.errors import LogError

log = logging.getLogger(__name__)


class Recorder:
    def __init__(
        self,
        path: str | Path,
        robot: RobotDescription,
        *,
        flush_interval_s: float = 0.5,
        t0_ns: int | None = None,
    ) -> None:
        from pipeodo.services.io import LogWriter

        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self._w = LogWriter(self.path, robot, flush_interval_s=flush_interval_s, t0_ns=t0_ns)
        self._lock = threading.Lock()
        self._dirty = False
        self._closed = False
        self.written = 0
        self.errors = 0
        self.flushes = 0
        self.last_t_ns: int | None = None
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="recorder-flush", daemon=True)
        self._flusher.start()

    @property
    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._w.counts)

    def write(self, msg) -> bool:
        """Record one measurement; a message the log cannot take is counted and logged, not raised."""
        with self._lock:
            if self._closed:
                return False
            try:
                self._w.write(msg)
            except LogError as exc:
                self.errors += 1
                if self.errors <= 5:
                    log.warning("recorder: %s", exc)
                return False
            self.written += 1
            self._dirty = True
            self.last_t_ns = msg.t_ns
            return True

    def write_text(self, topic: str, t_ns: int, text: str) -> None:
        with self._lock:
            if not self._closed:
                self._w.write_text(topic, t_ns, text)
                self._dirty = True

    def flush(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._w.flush()
            self._dirty = False
            self.flushes += 1

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            t0 = time.monotonic()
            if self._dirty:
                try:
                    self.flush()
                except Exception as exc:  # a full disk must not kill the session silently
                    log.error("recorder: flush of %s failed: %s", self.path, exc)
            dt = time.monotonic() - t0
            if dt > self.flush_interval_s:
                log.warning("recorder: flush took %.2f s (> %.2f s interval)", dt, self.flush_interval_s)

    def health(self) -> dict:
        return {"written": self.written, "errors": self.errors, "flushes": self.flushes, "last_t_ns": self.last_t_ns}

    def close(self) -> None:
        self._stop.set()
        if self._flusher.is_alive() and self._flusher is not threading.current_thread():
            self._flusher.join(timeout=5.0)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._w.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
