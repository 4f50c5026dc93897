"""When the agent reconnects: which ends of a stream are retried, and how long it waits.

A stream can end because the server decided (its status and message), or
because something on the way cut it: a load balancer whose replica died, a
proxy's idle timeout, a link reset. The first kind may be final; the second
never is, so the agent reconnects and the server's Welcome says what to send
again. `classify` tells them apart from the status code, its details and
whether the agent cancelled the call itself.

Retried, with the normal backoff:

- ``UNAVAILABLE``, ``DEADLINE_EXCEEDED``, ``RESOURCE_EXHAUSTED`` (`RETRYABLE`):
  the server is away, busy or full, or a proxy found no backend (HAProxy and
  nginx answer HTTP 502/503/504, which gRPC reads as ``UNAVAILABLE``).
- ``CANCELLED`` that the agent did not cause (it did not cancel the call,
  and the details are not grpcio's for a cancel in the agent's own process,
  `AGENT_SIDE_CANCELS`): the server does not cancel a stream it serves (it
  ends it with a status), so this is the far end or a proxy resetting it.
  HAProxy resets the agent's stream this way when the replica behind it dies
  or the stream idles past ``timeout client/server``:
  gRPC reports ``Stream removed (Data frame with END_STREAM flag received)
  (RST_STREAM (Received RST_STREAM with error code 8))``.
- ``INTERNAL`` or ``UNKNOWN`` whose details show a cut on the way
  (`RESET_SIGNATURES`): an HTTP/2 ``RST_STREAM`` (nginx resets with
  ``INTERNAL_ERROR``: ``Stream removed (RST_STREAM (Received RST_STREAM with
  error code 2))``; every error code but 7, 8, 11 and 12, which gRPC maps to
  other statuses, reads as ``INTERNAL``), a response that ended without a gRPC
  status (``No status received``: a gRPC server always sends one) or an
  intermediary's HTTP 500 (``Received http2 header with status: 500``: a gRPC
  server always answers HTTP 200).

Fatal (the agent stops and says why): every other status, including the
other ``INTERNAL`` and ``UNKNOWN``. The gearwatch server answers ``INTERNAL``
only for an unexpected exception (``internal server error (incident …)``,
its traceback logged under that id), and gRPC answers ``UNKNOWN`` for an
exception that escaped a handler: the same batch would meet the same bug on
every retry, resent for ever while the operator sees a healthy-looking
reconnect loop. An ``INTERNAL`` raised in the agent itself (``Exception
deserializing response!``: a reply that does not parse) is a wire contract
mismatch that no retry mends.

The strings above are grpcio's (checked against grpcio 1.86 with a raw HTTP/2
peer and a real HAProxy in ``tests/agent/test_transport_retry.py`` and
``tests/agent/test_proxy_haproxy.py``).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import grpc

__all__ = [
    "AGENT_SIDE_CANCELS",
    "RESET_SIGNATURES",
    "RETRYABLE",
    "Backoff",
    "StreamEnd",
    "classify",
]

RETRYABLE = frozenset(
    {
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.DEADLINE_EXCEEDED,
        grpc.StatusCode.RESOURCE_EXHAUSTED,
    }
)
"""Status codes that always mean "try again later", whoever sent them."""

RESET_SIGNATURES: tuple[str, ...] = (
    "RST_STREAM",
    "Stream removed",
    "No status received",
    "Received http2 header with status: 500",
)
"""Details of an ``INTERNAL``/``UNKNOWN`` that was a cut on the way, not the server's answer."""

_RESET_CODES = frozenset({grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN})

AGENT_SIDE_CANCELS: tuple[str, ...] = (
    "Locally cancelled by application!",
    "Exception iterating requests!",
    "Channel closed!",
)
"""grpcio's details of a ``CANCELLED`` that the agent's own process caused (``grpc/_channel.py``):
it cancelled the call, its request iterator raised, or it closed the channel."""


@dataclass(frozen=True)
class StreamEnd:
    """What to do about an ended stream: ``retry`` it or not, and ``reason``, for the log."""

    retry: bool
    reason: str


def classify(code: grpc.StatusCode, details: str | None, *, cancelled_by_agent: bool) -> StreamEnd:
    """Whether a stream that ended with ``code`` and ``details`` is worth reconnecting for.

    Parameters
    ----------
    code : grpc.StatusCode
        The status the call ended with.
    details : str or None
        Its message (gRPC's own, or the server's).
    cancelled_by_agent : bool
        The agent cancelled the call itself (it is stopping, or it gave the
        stream up): a ``CANCELLED`` is then its own decision, never retried here.

    Examples
    --------
    >>> rst = "Stream removed (RST_STREAM (Received RST_STREAM with error code 2))"
    >>> classify(grpc.StatusCode.INTERNAL, rst, cancelled_by_agent=False).retry
    True
    >>> classify(grpc.StatusCode.INTERNAL, "internal server error", cancelled_by_agent=False)
    StreamEnd(retry=False, reason='INTERNAL: internal server error')
    """
    text = details or ""
    status = f"{code.name}: {text}"
    if code in RETRYABLE:
        return StreamEnd(True, status)
    if (
        code is grpc.StatusCode.CANCELLED
        and not cancelled_by_agent
        and text not in AGENT_SIDE_CANCELS
    ):
        return StreamEnd(True, f"the stream was reset by the server or a proxy ({status})")
    if code in _RESET_CODES and any(s in text for s in RESET_SIGNATURES):
        return StreamEnd(True, f"the stream was reset on the way ({status})")
    return StreamEnd(False, status)


@dataclass(frozen=True)
class Backoff:
    """Jittered exponential backoff: attempt ``n`` waits in ``[d/2, d]``, ``d = base·2ⁿ ≤ cap``.

    Half the delay is random so that agents cut off together do not return together.
    """

    base: float = 0.2
    cap: float = 10.0
    rng: random.Random = field(default_factory=random.Random, compare=False)

    def delay(self, attempt: int) -> float:
        """Seconds to wait before reconnect attempt ``attempt`` (0 is the first retry)."""
        ceiling = min(self.cap, self.base * 2.0 ** min(attempt, 32))
        return ceiling / 2 + self.rng.uniform(0, ceiling / 2)
