"""A stream's liveness behind a proxy: a heartbeat when quiet, and a bound on every ack.

Behind a load balancer the agent's own keepalive proves little: HTTP/2 PINGs
are hop-by-hop, so they are answered by the proxy, not by the replica behind
it. A replica that hangs (SIGSTOP, a stuck disk) keeps its streams open and
acknowledges nothing, and the agent would wait for ever. And a proxy ends a
stream that carries nothing for its idle timeout (HAProxy's ``timeout
client``/``timeout server``; ``timeout tunnel`` does not apply to HTTP/2
streams), which a slow or paused source reaches easily. So, on every stream:

- *Heartbeat.* When nothing was sent for ``heartbeat_seconds``, the agent
  sends an empty ``FrameBatch`` (no frames, no gaps), which the server answers
  like any batch, with an ``Ack`` that names no position. The proxy sees
  traffic both ways, and a hung replica shows up as a missing ack. The
  heartbeat must stay well below the proxy's idle timeouts (the default,
  `HEARTBEAT_SECONDS`, is a fifth of the 50 s of Debian's example
  ``haproxy.cfg``).
- *Ack bound.* Every batch and heartbeat expects its ``Ack`` in order. When
  the oldest one unacknowledged has waited ``ack_timeout_seconds``, the
  agent gives the stream up: it cancels the call itself, then reconnects and
  resends what the new Welcome does not show committed, as after any other
  reconnect. A message's wait counts from when it was sent or, if later,
  from the Ack of the one before it: many batches in flight (a backlog
  resent after an outage) each get the whole bound for their own turn, and a
  server that acknowledges nothing at all is given up one bound after it
  stopped. The bound (`ACK_TIMEOUT_SECONDS`) must exceed the longest a
  healthy server may take over one batch: its detector deadline (5 s by
  default), a rerun after a detector overran it, waits for a worker, a group
  commit behind another.

`StreamLiveness` keeps what one stream sent and not yet saw acknowledged and
watches the bound; `outgoing` is the stream's request iterator, which adds
the heartbeats between the batches it is handed.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterator

from gearwatch.v1 import ingest_pb2

__all__ = [
    "ACK_TIMEOUT_SECONDS",
    "HEARTBEAT_SECONDS",
    "Handoff",
    "StreamLiveness",
    "heartbeat_message",
    "outgoing",
]

HEARTBEAT_SECONDS = 10.0
"""Default quiet time before a heartbeat: 1/5 of HAProxy's example 50 s idle timeouts."""

ACK_TIMEOUT_SECONDS = 30.0
"""Default ack bound: 6 times the server's 5 s batch deadline (an overrun and rerun,
two waits for a worker, a group commit), and above the 20 + 10 s keepalive that
ends a dead direct connection first."""


def heartbeat_message() -> ingest_pb2.AgentMessage:
    """An empty batch: no frames, no gaps; the server acks it with no position."""
    return ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch())


class StreamLiveness:
    """What one stream sent and awaits an ack for, in order, and the watchdog of the bound.

    Parameters
    ----------
    ack_timeout : float or None
        Seconds the oldest unacknowledged message may wait; None: no bound.
    """

    def __init__(self, ack_timeout: float | None) -> None:
        self.ack_timeout = ack_timeout
        self._cond = threading.Condition()
        self._sent: deque[tuple[bool, float]] = deque()  # (a heartbeat?, when sent)
        self._last_sent = time.monotonic()
        self._last_ack = float("-inf")
        self._over = False
        self.expired = False
        """The bound ran out and the stream was given up (the agent cancelled it)."""
        self.heartbeats = 0
        """Heartbeats sent on this stream."""

    def sent(self, *, heartbeat: bool) -> None:
        """A batch (or a heartbeat) leaves now; its ack is due within the bound."""
        with self._cond:
            now = time.monotonic()
            self._sent.append((heartbeat, now))
            self._last_sent = now
            self.heartbeats += heartbeat
            self._cond.notify_all()

    def acked(self) -> bool:
        """An Ack came: True if it answers a heartbeat (nothing of the buffer to settle)."""
        with self._cond:
            if not self._sent:
                return False  # an Ack for nothing: the buffer counts it as it sees fit
            heartbeat, _ = self._sent.popleft()
            self._last_ack = time.monotonic()
            self._cond.notify_all()
            return heartbeat

    def quiet_for(self) -> float:
        """Seconds since the last message left."""
        with self._cond:
            return time.monotonic() - self._last_sent

    def watch(self, give_up: Callable[[], object]) -> None:
        """Start the watchdog: ``give_up`` (cancel the call) once an ack overruns the bound."""
        if self.ack_timeout is None:
            return
        thread = threading.Thread(target=self._watch, args=(give_up,), daemon=True)
        thread.name = "ack-watchdog"
        thread.start()

    def stop(self) -> None:
        """The stream has ended: the watchdog stops."""
        with self._cond:
            self._over = True
            self._cond.notify_all()

    def oldest_age(self) -> float | None:
        """Seconds the oldest unacknowledged message has waited for its turn (None: none)."""
        with self._cond:
            return self._waited()

    def _waited(self) -> float | None:
        if not self._sent:
            return None
        return time.monotonic() - max(self._sent[0][1], self._last_ack)

    def _watch(self, give_up: Callable[[], object]) -> None:
        bound = self.ack_timeout
        assert bound is not None
        with self._cond:
            while not self._over:
                age = self._waited()
                if age is None:
                    self._cond.wait()
                    continue
                if age >= bound:
                    self.expired = True
                    break
                self._cond.wait(bound - age)
        if self.expired:
            give_up()


class Handoff:
    """One message at a time from the buffer's thread to the stream's request iterator.

    The buffer's ``take`` blocks until a batch is due, with no timeout; the
    request iterator must also wake for heartbeats. So a pump thread takes
    and hands over here, one message ahead at most (the store is read no
    faster than gRPC sends). ``close`` releases both sides when the stream ends.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: ingest_pb2.AgentMessage | None = None
        self._ended = False
        self._closed = False
        self.error: BaseException | None = None
        """What the pump's ``take`` raised (the stream then ends)."""

    def pump(self, take: Callable[[], ingest_pb2.AgentMessage | None]) -> None:
        """Run ``take`` in a daemon thread until it returns None, raises, or `close`."""
        threading.Thread(target=self._pump, args=(take,), daemon=True, name="take").start()

    def _pump(self, take: Callable[[], ingest_pb2.AgentMessage | None]) -> None:
        try:
            while True:
                message = take()
                with self._cond:
                    while self._item is not None and not self._closed:
                        self._cond.wait()
                    if self._closed:
                        return
                    if message is None:
                        self._ended = True
                    self._item = message
                    self._cond.notify_all()
                if message is None:
                    return
        except Exception as exc:  # a failing store: the stream ends, the client reports it
            with self._cond:
                self.error = exc
                self._ended = True
                self._cond.notify_all()

    def get(self, timeout: float | None) -> tuple[bool, ingest_pb2.AgentMessage | None]:
        """``(ended, message)``: the next message (None if none came within ``timeout``)."""
        with self._cond:
            deadline = None if timeout is None else time.monotonic() + timeout
            while self._item is None and not (self._ended or self._closed):
                wait = None if deadline is None else deadline - time.monotonic()
                if wait is not None and wait <= 0:
                    return False, None
                self._cond.wait(wait)
            message, self._item = self._item, None
            self._cond.notify_all()
            return message is None and (self._ended or self._closed), message

    def close(self) -> None:
        """The stream is over: the pump stops at its next hand-over, the iterator ends."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


def outgoing(
    hello: ingest_pb2.AgentMessage,
    handoff: Handoff,
    liveness: StreamLiveness,
    *,
    heartbeat: float | None,
    welcomed: threading.Event,
) -> Iterator[ingest_pb2.AgentMessage]:
    """A stream's requests: the Hello, then the batches handed over, heartbeats between.

    A heartbeat goes out once the stream is welcomed and nothing left for
    ``heartbeat`` seconds (None: never). Every batch and heartbeat is recorded
    in ``liveness`` as it leaves, so its Ack can be matched and timed.

    Raises
    ------
    Exception
        What the buffer's ``take`` raised (`Handoff.error`).
    """
    yield hello
    while True:
        wait = None if heartbeat is None else max(0.0, heartbeat - liveness.quiet_for())
        ended, message = handoff.get(wait if welcomed.is_set() or wait is None else heartbeat)
        if message is not None:
            liveness.sent(heartbeat=False)
            yield message
        elif ended:
            if handoff.error is not None:
                raise handoff.error
            return
        elif heartbeat is not None and welcomed.is_set() and liveness.quiet_for() >= heartbeat:
            liveness.sent(heartbeat=True)
            yield heartbeat_message()
