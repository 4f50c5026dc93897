"""Who is calling, and may they: identities from tokens or client certificates, checked per RPC.

A ``grpc.aio`` server interceptor wraps every gearwatch method. Before the servicer
runs it finds the caller's identity:

* an ``authorization: Bearer <token>`` header is looked up among the token
  digests (`gearwatch.server.tokens.TokenTable`, constant time); a wrong
  token is refused even if a good client certificate came with it;
* without one, the verified client certificate's subject CN and SANs are
  looked up in ``auth.certificates`` (mutual TLS has already checked that the
  certificate chains to ``tls.client_ca``);
* neither: ``UNAUTHENTICATED``.

Then the right: the Ingest stream may carry only assets the identity is bound
to, checked against the ``gearwatch-asset`` metadata before the stream is
admitted and against every asset of the Hello before the servicer sees it
(later frames of other assets are already rejected ``asset_not_in_hello``).
Admin methods, and any method added later, need ``admin: true``. Anything
else is ``PERMISSION_DENIED``. Health checks pass unauthenticated, so load
balancers and probes need no credential.

A refused stream is counted (``gearwatch_streams_refused_total`` with reason
``unauthenticated`` or ``permission_denied``, `report_refusals`), and the
servicer learns a stream's identity from `AuthInterceptor.identity_of`, for
the per-identity asset cap (`gearwatch.server.stream_admission`).

The interceptor raises `UnauthenticatedError` and `PermissionDeniedError`;
`gearwatch.server.grpc_errors.status_for` turns them into status codes, as
it does every other error.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NoReturn, cast

import grpc

from gearwatch.common.wire import ASSET_METADATA_KEY
from gearwatch.server.grpc_errors import PermissionDeniedError, UnauthenticatedError, status_for
from gearwatch.server.security_config import AuthConfig, Grant
from gearwatch.server.stream_admission import StreamRefusal
from gearwatch.v1 import ingest_pb2

__all__ = ["AuthInterceptor", "Authenticator", "Principal"]

log = logging.getLogger(__name__)

_AUTHORIZATION = "authorization"
_BEARER = "bearer "
_PUBLIC_PREFIX = "/grpc.health.v1.Health/"
_STREAM = "/{}/Stream".format(ingest_pb2.DESCRIPTOR.services_by_name["Ingest"].full_name)
_CERT_NAMES = ("x509_common_name", "x509_subject_alternative_name")

_Metadata = Sequence[tuple[str, str | bytes]]
_AioContext = grpc.aio.ServicerContext[Any, Any]
_StreamBehavior = Callable[[AsyncIterator[Any], _AioContext], Awaitable[None]]
_AuthContext = Mapping[str, Any]


@dataclass(frozen=True)
class Principal:
    """An authenticated caller: its identity, how it proved it, and its grant."""

    identity: str
    method: str
    grant: Grant


def _text(value: str | bytes) -> str:
    return value if isinstance(value, str) else value.decode("utf-8", "replace")


class Authenticator:
    """Turns a call's metadata and TLS peer into a `Principal`, or refuses it.

    Parameters
    ----------
    auth : AuthConfig
        The configured identities.
    """

    def __init__(self, auth: AuthConfig) -> None:
        self._tokens = auth.tokens
        self._certificates = auth.certificates

    def authenticate(self, metadata: _Metadata, auth_context: _AuthContext) -> Principal:
        """The caller's identity.

        Raises
        ------
        UnauthenticatedError
            No credential, a malformed or unknown token, or a certificate whose
            names match no configured identity (or more than one).
        """
        headers = [_text(v) for k, v in metadata if k == _AUTHORIZATION]
        if headers:
            return self._by_token(headers)
        return self._by_certificate(auth_context)

    def _by_token(self, headers: list[str]) -> Principal:
        if len(headers) != 1 or not headers[0].lower().startswith(_BEARER):
            raise UnauthenticatedError("expected one 'authorization: Bearer <token>' header")
        grant = self._tokens.find(headers[0][len(_BEARER) :].strip())
        if grant is None:
            raise UnauthenticatedError("unknown bearer token")
        return Principal(grant.identity, "token", grant)

    def _by_certificate(self, auth_context: _AuthContext) -> Principal:
        names = {_text(v) for key in _CERT_NAMES for v in auth_context.get(key, ())}
        if not names:
            raise UnauthenticatedError(
                "no credentials: send a bearer token (token_file) or a client certificate"
            )
        grants = {
            self._certificates[n].identity: self._certificates[n]
            for n in names
            if n in self._certificates
        }
        if len(grants) != 1:
            what = "names no configured identity" if not grants else "names several identities"
            raise UnauthenticatedError(f"the client certificate {what}")
        grant = next(iter(grants.values()))
        return Principal(grant.identity, "certificate", grant)


def require_assets(principal: Principal, assets: Sequence[str]) -> None:
    """Raise `PermissionDeniedError` unless ``principal`` may send for every one of ``assets``."""
    denied = sorted({a for a in assets if not principal.grant.allows(a)})
    if denied:
        raise PermissionDeniedError(f"identity {principal.identity!r} may not send for {denied}")


def require_admin(principal: Principal, method: str) -> None:
    """Raise `PermissionDeniedError` unless ``principal`` has the admin right."""
    if not principal.grant.admin:
        raise PermissionDeniedError(f"identity {principal.identity!r} may not call {method}")


class AuthInterceptor(grpc.aio.ServerInterceptor):  # type: ignore[type-arg]
    """Authenticates every gearwatch RPC and authorises it (see the module docstring).

    A ``grpc.aio`` interceptor: the Ingest stream's guard is a coroutine on
    the event loop (its checks read memory only: token digests, the
    certificate names); the Admin methods stay sync handlers, run with their
    guard on the server's small unary pool.
    """

    def __init__(self, auth: AuthConfig) -> None:
        self._authenticator = Authenticator(auth)
        self._on_refused: Callable[[StreamRefusal], None] = lambda reason: None
        self._lock = threading.Lock()
        # Open streams' callers: added when a stream is admitted, removed when it ends.
        self._callers: dict[int, Principal] = {}

    def report_refusals(self, count: Callable[[StreamRefusal], None]) -> None:
        """Call ``count`` with the reason of every stream refused here (metrics)."""
        self._on_refused = count

    def identity_of(self, context: Any) -> str | None:
        """The identity of the stream ``context`` belongs to, once authenticated; else None."""
        with self._lock:
            principal = self._callers.get(id(context))
        return None if principal is None else principal.identity

    async def intercept_service(  # type: ignore[override]  # None: a method nobody serves
        self,
        continuation: Callable[
            [grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler[Any, Any] | None]
        ],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler[Any, Any] | None:
        """The method's handler, wrapped in the checks its method needs."""
        handler = await continuation(handler_call_details)
        method = handler_call_details.method
        if handler is None or method.startswith(_PUBLIC_PREFIX):
            return handler
        if method == _STREAM and handler.stream_stream is not None:
            return grpc.stream_stream_rpc_method_handler(
                # On the aio server the stream handler is a coroutine function;
                # grpc's stubs type handlers for the sync server only.
                self._guard_stream(cast(_StreamBehavior, handler.stream_stream)),
                request_deserializer=handler.request_deserializer,
                response_serializer=handler.response_serializer,
            )
        return _wrap_admin(handler, lambda context: self._admit_admin(context, method))

    def _principal(self, context: Any) -> Principal:
        return self._authenticator.authenticate(
            context.invocation_metadata() or (), context.auth_context()
        )

    def _admit_admin(self, context: grpc.ServicerContext, method: str) -> None:
        principal = self._principal(context)
        require_admin(principal, method)
        log.info("%s: %s by %r (%s)", method, context.peer(), principal.identity, principal.method)

    def _guard_stream(self, behavior: _StreamBehavior) -> _StreamBehavior:
        async def guarded(requests: AsyncIterator[Any], context: _AioContext) -> None:
            try:
                principal = self._principal(context)
                routed = [
                    _text(v)
                    for k, v in context.invocation_metadata() or ()
                    if k == ASSET_METADATA_KEY
                ]
                require_assets(principal, routed)
            except (UnauthenticatedError, PermissionDeniedError) as exc:
                self._on_refused(_refusal(exc))
                await _refuse_async(context, exc, "stream")
            with self._lock:
                self._callers[id(context)] = principal
            try:
                hello = _checked_hello(requests, principal, context.peer(), self._on_refused)
                await behavior(hello, context)
            finally:
                with self._lock:
                    del self._callers[id(context)]

        return guarded


def _refusal(exc: Exception) -> StreamRefusal:
    if isinstance(exc, UnauthenticatedError):
        return StreamRefusal.UNAUTHENTICATED
    return StreamRefusal.PERMISSION_DENIED


async def _checked_hello(
    requests: AsyncIterator[ingest_pb2.AgentMessage],
    principal: Principal,
    peer: str,
    on_refused: Callable[[StreamRefusal], None],
) -> AsyncIterator[ingest_pb2.AgentMessage]:
    """The stream's messages, the Hello's assets checked before the servicer reads it."""
    messages = aiter(requests)
    first = await anext(messages, None)
    if first is None:
        return
    if first.WhichOneof("kind") == "hello":
        try:
            require_assets(principal, list(first.hello.assets))
        except PermissionDeniedError as exc:
            log.warning("stream from %s refused: %s", peer, exc)
            on_refused(StreamRefusal.PERMISSION_DENIED)
            raise
        log.info(
            "stream from %s: identity %r (%s) for %s",
            peer,
            principal.identity,
            principal.method,
            list(first.hello.assets),
        )
    yield first
    async for message in messages:
        yield message


def _refuse(context: grpc.ServicerContext, exc: Exception, what: str) -> NoReturn:
    code, message = status_for(exc)
    log.warning("%s from %s refused %s: %s", what, context.peer(), code.name, message)
    context.abort(code, message)


async def _refuse_async(context: _AioContext, exc: Exception, what: str) -> NoReturn:
    code, message = status_for(exc)
    log.warning("%s from %s refused %s: %s", what, context.peer(), code.name, message)
    await context.abort(code, message)


def _wrap_admin(
    handler: grpc.RpcMethodHandler[Any, Any], admit: Callable[[grpc.ServicerContext], None]
) -> grpc.RpcMethodHandler[Any, Any]:
    """``handler`` with ``admit`` run first, whatever its streaming shape."""

    def guard(behavior: Callable[[Any, grpc.ServicerContext], Any]) -> Callable[..., Any]:
        def guarded(request: Any, context: grpc.ServicerContext) -> Any:
            try:
                admit(context)
            except (UnauthenticatedError, PermissionDeniedError) as exc:
                _refuse(context, exc, "call")
            return behavior(request, context)

        return guarded

    shapes = (
        (handler.unary_unary, grpc.unary_unary_rpc_method_handler),
        (handler.unary_stream, grpc.unary_stream_rpc_method_handler),
        (handler.stream_unary, grpc.stream_unary_rpc_method_handler),
        (handler.stream_stream, grpc.stream_stream_rpc_method_handler),
    )
    for behavior, make in shapes:
        if behavior is not None:
            return make(
                guard(behavior),
                request_deserializer=handler.request_deserializer,
                response_serializer=handler.response_serializer,
            )
    return handler
