"""Which streams the server admits: one live stream per asset, and a cap on how many assets exist.

An asset exists once it is configured, stored, or has had a frame (or gap)
committed; a Hello alone creates nothing. A Hello for an asset that does not
exist yet *reserves* it for the stream's life, and the reservation counts
against the caps, so many Hellos at once cannot overshoot them:

* ``max_assets``: existing plus reserved assets of the whole server;
* ``max_assets_per_identity``: assets an authenticated identity created since
  the server started, plus those it reserves (a grant like ``line-2-*`` would
  otherwise let one token create any number). Configured and stored assets
  were created by nobody and never count against an identity.

A Hello over either cap is refused ``RESOURCE_EXHAUSTED`` naming the cap.

**One live stream per asset.** A second stream for an asset that already has
one is refused (``RESOURCE_EXHAUSTED``, which agents retry with backoff),
rather than allowed to take the asset over. Taking over would let two agents
configured with the same asset id feed two machines' revolutions into one
baseline in turns, each believing its revolutions acknowledged; refusing
keeps the asset's data from one source and makes the mistake visible
(``gearwatch_streams_refused_total{reason="asset_streaming"}``). What refusal
costs is an agent reconnecting across a half-open connection: it is
refused until the server drops the dead stream, which its keepalive does
within ``keepalive_time + keepalive_timeout`` (30 s,
`gearwatch.server.grpc_service.KEEPALIVE_OPTIONS`); the agent buffers
meanwhile and loses nothing. An asset is released only once its stream has
finished the batch it was applying, so the next stream's Welcome position is
the committed one and no frame is acknowledged that was not applied.

Every refusal is counted by reason (`StreamRefusal`), a closed set, so the
counter exists at 0 from the start.
"""

from __future__ import annotations

import enum
import logging
import threading
from collections.abc import Callable, Iterable, Sequence
from typing import Protocol

from gearwatch.server.grpc_errors import AssetStreamingError, TooManyAssetsError

__all__ = ["AdmissionSignals", "ForgettingSignals", "Lease", "StreamAdmission", "StreamRefusal"]

log = logging.getLogger(__name__)


class StreamRefusal(enum.StrEnum):
    """Why a stream (or one asset of its Hello) was refused: the ``reason`` label.

    ``gearwatch_streams_refused_total{reason}`` has exactly these values.
    """

    UNKNOWN_ASSET = "unknown_asset"
    """An asset the configuration does not list, with ``unknown_assets: refuse``."""
    ASSET_STREAMING = "asset_streaming"
    """An asset that already has a live stream."""
    TOO_MANY_ASSETS = "too_many_assets"
    """A new asset beyond ``admission.max_assets``."""
    IDENTITY_ASSET_LIMIT = "identity_asset_limit"
    """A new asset beyond ``admission.max_assets_per_identity``."""
    TOO_MANY_STREAMS = "too_many_streams"
    """No stream slot left (``grpc.max_streams``)."""
    UNAUTHENTICATED = "unauthenticated"
    """No credential the server accepts."""
    PERMISSION_DENIED = "permission_denied"
    """A credential not granted the Hello's assets."""
    BAD_HELLO = "bad_hello"
    """A first message that is no valid Hello (version, asset ids, metadata)."""
    NO_HELLO = "no_hello"
    """No Hello within ``grpc.hello_timeout_seconds``."""


class AdmissionSignals(Protocol):
    """Where admission reports (implemented by ``gearwatch.server.metrics.ServerMetrics``)."""

    def stream_refused(self, reason: StreamRefusal, count: int = 1) -> None:
        """Count ``count`` refusals for ``reason``."""
        ...

    def asset_connected(self, asset: str, connected: bool) -> None:
        """``asset`` has (True) or no longer has (False) a live stream."""
        ...

    def asset_reserved(self, asset: str) -> None:
        """``asset`` does not exist yet: keep whatever the sink records for it out of sight."""
        ...

    def asset_released(self, asset: str) -> None:
        """The reservation of ``asset`` ended without creating it: forget it."""
        ...


class _NoSignals:
    """Reports nowhere (a servicer built without metrics, as in unit tests)."""

    def stream_refused(self, reason: StreamRefusal, count: int = 1) -> None:
        """Count nothing."""

    def asset_connected(self, asset: str, connected: bool) -> None:
        """Show nothing."""

    def asset_reserved(self, asset: str) -> None:
        """Hide nothing."""

    def asset_released(self, asset: str) -> None:
        """Forget nothing."""


class ForgettingSignals:
    """Reports to ``signals``, and has the sink forget an asset released uncreated.

    The metrics hide a reserved asset; the sink (`gearwatch.server.ingest`)
    loaded a pipeline for it at the Hello. Both must let go when its stream
    ends without committing anything, or Hellos alone would grow the server.
    """

    def __init__(self, signals: AdmissionSignals, forget: Callable[[str], None]) -> None:
        self._signals = signals
        self._forget = forget

    def stream_refused(self, reason: StreamRefusal, count: int = 1) -> None:
        """Count ``count`` refusals for ``reason``."""
        self._signals.stream_refused(reason, count)

    def asset_connected(self, asset: str, connected: bool) -> None:
        """``asset`` has (True) or no longer has (False) a live stream."""
        self._signals.asset_connected(asset, connected)

    def asset_reserved(self, asset: str) -> None:
        """Keep ``asset`` out of sight until it commits something."""
        self._signals.asset_reserved(asset)

    def asset_released(self, asset: str) -> None:
        """Forget ``asset`` in the metrics, then in the sink."""
        self._signals.asset_released(asset)
        self._forget(asset)


class Lease:
    """The assets one stream holds, from its admission until it and its last batch end.

    The servicer wraps each batch in `working`; `release` (at the end of
    the handler, or when gRPC reports the call over) frees the assets only
    once no batch is being applied.
    """

    def __init__(
        self,
        admission: StreamAdmission,
        assets: Sequence[str],
        new: Iterable[str],
        identity: str | None,
    ) -> None:
        self.assets = tuple(assets)
        self.new = set(new)
        """The assets this stream reserved (not existing when it opened) and has not created."""
        self.identity = identity
        self._admission = admission
        self._lock = threading.Lock()
        self._busy = 0
        self._ended = False
        self._released = False

    def working(self) -> _Working:
        """A context for one batch's apply: the assets stay held until it is over."""
        return _Working(self)

    def created(self, asset: str) -> None:
        """``asset`` has a frame or gap committed: it exists from now on."""
        if asset in self.new:
            self.new.discard(asset)
            self._admission._created(asset, self.identity)

    def drop(self, assets: Iterable[str]) -> None:
        """Give up ``assets`` now (the sink refused them): they were never served here."""
        dropped = set(assets) & set(self.assets)
        if dropped:
            self.assets = tuple(a for a in self.assets if a not in dropped)
            self._admission._release(dropped, dropped & self.new, self.identity)
            self.new -= dropped

    def release(self) -> None:
        """The stream is over: free its assets once no batch is applying (idempotent)."""
        with self._lock:
            self._ended = True
            if self._busy or self._released:
                return
            self._released = True
        self._admission._release(set(self.assets), set(self.new), self.identity)

    def _enter(self) -> None:
        with self._lock:
            self._busy += 1

    def _exit(self) -> None:
        with self._lock:
            self._busy -= 1
            pending = self._ended and not self._busy and not self._released
        if pending:
            self.release()


class _Working:
    def __init__(self, lease: Lease) -> None:
        self._lease = lease

    def __enter__(self) -> None:
        self._lease._enter()

    def __exit__(self, *exc: object) -> None:
        self._lease._exit()


class StreamAdmission:
    """Admits streams against the asset caps and the one-stream-per-asset rule.

    Parameters
    ----------
    max_assets : int
        Existing plus reserved assets of the server, at most.
    max_assets_per_identity : int
        Assets one identity may create or reserve, at most.
    existing : iterable of str
        The assets that exist when the server starts (configured and stored).
    signals : AdmissionSignals or None
        Where refusals and connections are reported; None reports nowhere.

    Examples
    --------
    >>> admission = StreamAdmission(max_assets=2, max_assets_per_identity=2, existing=["gb1"])
    >>> lease = admission.admit(["gb2"], identity=None)
    >>> admission.admit(["gb3"], identity=None)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    gearwatch.server.grpc_errors.TooManyAssetsError: asset 'gb3' would be one more than ...
    >>> lease.release()
    >>> admission.admit(["gb3"], identity=None).assets
    ('gb3',)
    """

    def __init__(
        self,
        *,
        max_assets: int,
        max_assets_per_identity: int,
        existing: Iterable[str] = (),
        signals: AdmissionSignals | None = None,
    ) -> None:
        if max_assets < 1 or max_assets_per_identity < 1:
            raise ValueError(
                f"asset caps must be at least 1, got {max_assets} and {max_assets_per_identity}"
            )
        self.max_assets = max_assets
        self.max_assets_per_identity = max_assets_per_identity
        self.signals: AdmissionSignals = signals or _NoSignals()
        self._lock = threading.Lock()
        self._existing = set(existing)
        self._reserved: set[str] = set()
        self._live: set[str] = set()
        self._by_identity: dict[str, int] = {}
        """Assets each identity created or holds reserved."""
        self._creators: dict[str, str] = {}
        """The identity that created each asset here, so `forget` gives its count back."""

    def refused(self, reason: StreamRefusal, count: int = 1) -> None:
        """Count a refusal decided elsewhere (authentication, a bad Hello, no slot)."""
        self.signals.stream_refused(reason, count)

    def admit(self, assets: Sequence[str], identity: str | None) -> Lease:
        """Hold ``assets`` for a new stream, or raise (and count) why it may not have them.

        Raises
        ------
        AssetStreamingError
            One of ``assets`` has a live stream.
        TooManyAssetsError
            The assets not existing yet would exceed ``max_assets`` or the
            identity's ``max_assets_per_identity``.
        """
        try:
            with self._lock:
                new = self._check(assets, identity)
                self._live.update(assets)
                self._reserved.update(new)
                if identity is not None and new:
                    self._by_identity[identity] = self._by_identity.get(identity, 0) + len(new)
        except AssetStreamingError:
            self.signals.stream_refused(StreamRefusal.ASSET_STREAMING)
            raise
        except _IdentityLimitError as exc:
            self.signals.stream_refused(StreamRefusal.IDENTITY_ASSET_LIMIT)
            raise TooManyAssetsError(str(exc)) from None
        except TooManyAssetsError:
            self.signals.stream_refused(StreamRefusal.TOO_MANY_ASSETS)
            raise
        for asset in new:
            self.signals.asset_reserved(asset)
        for asset in assets:
            self.signals.asset_connected(asset, True)
        return Lease(self, assets, new, identity)

    def _check(self, assets: Sequence[str], identity: str | None) -> list[str]:
        """The assets of a Hello that do not exist yet, after checking every rule (locked)."""
        streaming = sorted(a for a in assets if a in self._live)
        if streaming:
            raise AssetStreamingError(
                f"asset {streaming[0]!r} already has a live stream on this server (one stream "
                "per asset): another agent uses the same asset id, or the last connection has "
                "not been dropped yet (keepalive drops a dead one within 30 s)"
            )
        new = [a for a in assets if a not in self._existing and a not in self._reserved]
        room = self.max_assets - len(self._existing) - len(self._reserved)
        if new and len(new) > room:  # room < 0 if more were configured or stored than the cap
            raise TooManyAssetsError(
                f"asset {new[max(room, 0)]!r} would be one more than this server's limit of "
                f"{self.max_assets} assets (admission.max_assets)"
            )
        if identity is not None and new:
            owned = self._by_identity.get(identity, 0)
            if owned + len(new) > self.max_assets_per_identity:
                raise _IdentityLimitError(
                    f"identity {identity!r} may create at most {self.max_assets_per_identity} "
                    f"assets (admission.max_assets_per_identity) and holds {owned}: "
                    f"{len(new)} more refused"
                )
        return new

    def exists(self, asset: str) -> bool:
        """Whether ``asset`` exists (configured, stored, or created by a committed frame)."""
        with self._lock:
            return asset in self._existing

    def counts(self) -> tuple[int, int]:
        """Existing and reserved assets, for logs and tests."""
        with self._lock:
            return len(self._existing), len(self._reserved)

    def _created(self, asset: str, identity: str | None) -> None:
        with self._lock:
            self._reserved.discard(asset)
            self._existing.add(asset)  # the identity keeps counting it: it created it
            if identity is not None:
                self._creators[asset] = identity

    def forget(self, asset: str) -> bool:
        """Stop counting ``asset`` as existing here; whether it was (False while it streams).

        On a shared store a replica holds an asset only while its stream is
        open here (`gearwatch.server.ingest.Ingest.release`): without this,
        every failover would leave the asset counted on each replica it ever
        reached, and after enough of them the fleet would be refused
        ``too_many_assets`` (and an identity ``identity_asset_limit``) on
        every replica. The identity that created it gets its count back.
        """
        with self._lock:
            if asset in self._live or asset not in self._existing:
                return False
            self._existing.discard(asset)
            identity = self._creators.pop(asset, None)
            if identity is not None:
                left = self._by_identity.get(identity, 0) - 1
                if left > 0:
                    self._by_identity[identity] = left
                else:
                    self._by_identity.pop(identity, None)
            return True

    def _release(self, assets: set[str], uncreated: set[str], identity: str | None) -> None:
        with self._lock:
            self._live -= assets
            self._reserved -= uncreated
            if identity is not None and uncreated:
                left = self._by_identity.get(identity, 0) - len(uncreated)
                if left > 0:
                    self._by_identity[identity] = left
                else:
                    self._by_identity.pop(identity, None)
        for asset in assets:
            self.signals.asset_connected(asset, False)
        for asset in uncreated:
            self.signals.asset_released(asset)


class _IdentityLimitError(TooManyAssetsError):
    """The per-identity cap (counted under its own reason, raised as `TooManyAssetsError`)."""
