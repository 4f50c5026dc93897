"""What a streaming run ends with: its counts, or the error that stopped it.

`gearwatch.agent.transport.StreamClient` returns a `TransportResult` or raises
a `TransportError` (`ServerUnreachableError` for an outage beyond the connect
timeout); both are re-exported there.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import grpc

__all__ = ["ServerUnreachableError", "TransportError", "TransportResult"]


class TransportError(RuntimeError):
    """The agent cannot go on: a fatal status, a refused asset, or a failing source."""

    def __init__(self, message: str, code: grpc.StatusCode | None = None) -> None:
        super().__init__(message)
        self.code = code


class ServerUnreachableError(TransportError):
    """No working stream for longer than the connect timeout."""


@dataclass(frozen=True)
class TransportResult:
    """What happened to the revolutions, counted once each (resends apart).

    ``rejected`` counts per reason (the server's ``reason`` label), with one
    example message per reason in ``examples``; ``unacknowledged`` is what was
    still in the buffer when the run stopped (0 after a clean finish).
    """

    sent: int
    resent: int
    acknowledged: int
    rejected: Mapping[str, int]
    examples: Mapping[str, str]
    reconnects: int
    unacknowledged: int
    next_sequence: int | None
    dropped: int = 0
    """Revolutions the buffer gave up unacknowledged (full disk buffer: oldest first)."""
    damaged: int = 0
    """Records found damaged in the disk buffer (on recovery or on reading)."""
    overruns: int = 0
    """Revolutions lost in acquisition (a live source's overruns), reported as gaps."""
    failed_attempts: int = 0
    """Connection attempts that got no working stream (``reconnects`` counts those that did)."""
    heartbeats: int = 0
    """Empty batches sent on quiet streams (`gearwatch.agent.transport_liveness`)."""

    @property
    def rejected_total(self) -> int:
        """All rejected revolutions."""
        return sum(self.rejected.values())
