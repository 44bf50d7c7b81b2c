"""Progress of the check's log pass, as the caller wants it shown (the library draws nothing)."""

from __future__ import annotations

from typing import Protocol


class PassProgress(Protocol):
    """Told how far a pass over the log has got; ``shown`` also asks the estimator for its bar."""

    shown: bool

    def start(self, label: str) -> None: ...

    def update(self, fraction: float) -> None:
        """``fraction`` of the log's duration read, 0..1."""

    def stop(self) -> None: ...


class NullProgress:
    """No progress shown."""

    shown = False

    def start(self, label: str) -> None:
        pass

    def update(self, fraction: float) -> None:
        pass

    def stop(self) -> None:
        pass
