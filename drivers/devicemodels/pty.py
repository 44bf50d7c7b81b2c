"""Serial devices modelled on a pty: the model writes to the master end, the driver under test
opens the slave path with pyserial as it would a USB-serial port.

:class:`PtyDeviceModel` owns the pty and the model's writer thread (``_run``, stopped by
``self._stop``); subclasses write their protocol in ``_run``.
"""

from __future__ import annotations

import os
import threading
import tty


def open_pty() -> tuple[int, int, str]:
    """A pty pair in raw mode: (master fd, slave fd, slave path for pyserial)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


class PtyDeviceModel:
    """Base of the pty device models: ``port`` is the path to open; a context manager that starts
    the writer thread on enter and on exit stops it and closes both ends of the pty."""

    thread_name = "pty-model"

    def __init__(self) -> None:
        self.master_fd, self._slave_fd, self.port = open_pty()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        raise NotImplementedError

    def start(self):
        self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for fd in (self.master_fd, self._slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
