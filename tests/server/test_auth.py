"""Who may stream and administer: TLS, mutual TLS and tokens against a real server on loopback.

The must-show of issue 6 (security): a plaintext client, a client certificate
from another CA, a missing or a wrong token are refused with the right status;
a valid identity sending for another asset gets PERMISSION_DENIED, and nothing
it sent reaches detector state. Every server here is a `ServerApp` read from a
YAML file with certificates made in the test, so the configuration, the
credentials and the interceptor are the ones a deployment runs.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from prometheus_client import CollectorRegistry

from gearwatch.agent.credentials import ChannelSecurity, ClientTlsConfig, load_security
from gearwatch.agent.sources import RevolutionBlock
from gearwatch.agent.transport import Backoff, StreamClient, TransportError
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.frames import ASSET_METADATA_KEY, PROTOCOL_VERSION
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.tokens import mint_token, token_digest
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc
from tests.server.pki import Pki, make_pki

pytestmark = pytest.mark.integration

TIMEOUT = 10.0
SPR = 256
Code = grpc.StatusCode


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def tokens(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("tokens")
    files = {}
    for name in ("edge-01", "ops", "stranger"):
        files[name] = root / f"{name}.token"
        files[name].write_text(mint_token() + "\n")
        files[name].chmod(0o600)
    return files


def _config(tmp_path: Path, pki: Pki, tokens: dict[str, Path], *, mutual: bool) -> Path:
    ops_hash = token_digest(tokens["ops"].read_text().strip()).hex()
    client_ca = f"\n  client_ca: {pki.ca}" if mutual else ""
    certificates = (
        """
  certificates:
    - identity: edge-02
      assets: ["gearbox-02*"]"""
        if mutual
        else ""
    )
    path = tmp_path / "server.yaml"
    path.write_text(
        f"""\
grpc: {{listen: "127.0.0.1:0"}}
metrics: {{listen: "127.0.0.1:0"}}
state: {{path: state.sqlite}}
default_pipeline: {{learn_revolutions: 5, detectors: [kurtosis]}}
tls:
  cert: {pki.server.cert}
  key: {pki.server.key}{client_ca}
auth:
  tokens:
    - identity: edge-01
      token_file: {tokens["edge-01"]}
      assets: [gearbox-01]
    - identity: ops
      token_sha256: {ops_hash}
      admin: true{certificates}
"""
    )
    return path


@pytest.fixture
def tls_server(tmp_path: Path, pki: Pki, tokens: dict[str, Path]) -> Iterator[ServerApp]:
    """Server-authenticated TLS; identities by token."""
    config = load_server_config(_config(tmp_path, pki, tokens, mutual=False))
    with ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as app:
        yield app


@pytest.fixture
def mtls_server(tmp_path: Path, pki: Pki, tokens: dict[str, Path]) -> Iterator[ServerApp]:
    """Mutual TLS: every client needs a certificate from the test CA; tokens still name ids."""
    config = load_server_config(_config(tmp_path, pki, tokens, mutual=True))
    with ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as app:
        yield app


def _security(
    pki: Pki, *, ca: Path | None = None, client: str | None = None, token: Path | None = None
) -> ChannelSecurity:
    files = None if client is None else pki.files(client)
    tls = ClientTlsConfig(
        ca=ca or pki.ca,
        cert=None if files is None else files.cert,
        key=None if files is None else files.key,
    )
    security = load_security(tls, token)
    assert security is not None
    return security


def _channel(app: ServerApp, security: ChannelSecurity | None) -> grpc.Channel:
    target = f"127.0.0.1:{app.grpc_port}"
    if security is None:
        return grpc.insecure_channel(target)
    return grpc.secure_channel(target, security.channel_credentials())


def _frame(asset: str, seq: int) -> ingest_pb2.Frame:
    samples = np.random.default_rng(seq).standard_normal(SPR).astype("<f4")
    return ingest_pb2.Frame(
        asset=asset,
        sequence=seq,
        samples_per_rev=SPR,
        timestamp_unix_nano=1_700_000_000_000_000_000 + seq * 60_000_000,
        samples=samples.tobytes(),
    )


def _stream(
    app: ServerApp,
    security: ChannelSecurity | None,
    asset: str,
    *,
    frames: int = 3,
    hello: bool = True,
) -> list[ingest_pb2.ServerMessage]:
    """One whole stream: Hello (for ``asset``), one batch of ``frames``; the replies."""
    messages = []
    if hello:
        messages.append(
            ingest_pb2.AgentMessage(
                hello=ingest_pb2.Hello(assets=[asset], protocol_version=PROTOCOL_VERSION)
            )
        )
        batch = ingest_pb2.FrameBatch(frames=[_frame(asset, i) for i in range(frames)])
        messages.append(ingest_pb2.AgentMessage(batch=batch))
    metadata = ((ASSET_METADATA_KEY, asset),)
    with _channel(app, security) as channel:
        call = ingest_pb2_grpc.IngestStub(channel).Stream(
            iter(messages), metadata=metadata, timeout=TIMEOUT
        )
        return list(call)


def _refused(app: ServerApp, security: ChannelSecurity | None, asset: str, **kw: object) -> Code:
    with pytest.raises(grpc.RpcError) as info:
        _stream(app, security, asset, **kw)  # type: ignore[arg-type]
    code = info.value.code()
    assert isinstance(code, Code)
    return code


def _revolutions(app: ServerApp) -> dict[str, int]:
    assert app.ingest is not None
    return {row.asset: row.revolutions for row in app.ingest.status() if row.revolutions}


def _admin_status(app: ServerApp, security: ChannelSecurity | None) -> Sequence[str]:
    with _channel(app, security) as channel:
        reply = ingest_pb2_grpc.AdminStub(channel).Status(
            ingest_pb2.StatusRequest(), timeout=TIMEOUT
        )
    return [a.asset for a in reply.assets]


# -- must show: refused with the right status ------------------------------------------


def test_plaintext_client_is_refused_by_a_tls_server(tls_server: ServerApp) -> None:
    assert _refused(tls_server, None, "gearbox-01") is Code.UNAVAILABLE
    assert _revolutions(tls_server) == {}


def test_client_certificate_from_another_ca_is_refused_in_the_handshake(
    mtls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    # "stranger" claims edge-01 (and brings edge-01's token), but its CA is not ours.
    foreign = _security(pki, client="stranger", token=tokens["edge-01"])
    assert _refused(mtls_server, foreign, "gearbox-01") is Code.UNAVAILABLE
    no_cert = _security(pki, token=tokens["edge-01"])
    assert _refused(mtls_server, no_cert, "gearbox-01") is Code.UNAVAILABLE
    assert _revolutions(mtls_server) == {}
    # The control: the same token with a certificate from the server's CA gets in.
    ours = _security(pki, client="edge-01", token=tokens["edge-01"])
    replies = _stream(mtls_server, ours, "gearbox-01")
    assert [r.WhichOneof("kind") for r in replies] == ["welcome", "ack"]
    assert _revolutions(mtls_server) == {"gearbox-01": 3}


def test_client_that_does_not_trust_the_server_refuses_it(
    tls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    wrong_ca = _security(pki, ca=pki.other_ca, token=tokens["edge-01"])
    assert _refused(tls_server, wrong_ca, "gearbox-01") is Code.UNAVAILABLE


def test_missing_token_is_unauthenticated(tls_server: ServerApp, pki: Pki) -> None:
    assert _refused(tls_server, _security(pki), "gearbox-01") is Code.UNAUTHENTICATED
    assert _revolutions(tls_server) == {}


def test_wrong_token_is_unauthenticated(
    tls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    unknown = _security(pki, token=tokens["stranger"])
    assert _refused(tls_server, unknown, "gearbox-01") is Code.UNAUTHENTICATED
    assert _revolutions(tls_server) == {}


def test_wrong_token_is_refused_even_with_a_good_certificate(
    mtls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    # edge-02's certificate alone may send for gearbox-02; a bad token must not fall back to it.
    security = _security(pki, client="edge-02", token=tokens["stranger"])
    assert _refused(mtls_server, security, "gearbox-02") is Code.UNAUTHENTICATED


def test_certificate_of_no_configured_identity_is_unauthenticated(
    mtls_server: ServerApp, pki: Pki
) -> None:
    # "ops" has a certificate from our CA, but only a token entry, no certificate entry.
    assert _refused(mtls_server, _security(pki, client="ops"), "gearbox-01") is (
        Code.UNAUTHENTICATED
    )


# -- must show: a valid identity sending for another asset ------------------------------


def test_token_identity_sending_for_another_asset_is_permission_denied(
    tls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    edge_01 = _security(pki, token=tokens["edge-01"])
    assert _refused(tls_server, edge_01, "gearbox-02") is Code.PERMISSION_DENIED
    assert _revolutions(tls_server) == {}
    assert [r.WhichOneof("kind") for r in _stream(tls_server, edge_01, "gearbox-01")] == [
        "welcome",
        "ack",
    ]
    assert _revolutions(tls_server) == {"gearbox-01": 3}


def test_certificate_identity_sending_for_another_asset_is_permission_denied(
    mtls_server: ServerApp, pki: Pki
) -> None:
    edge_02 = _security(pki, client="edge-02")
    assert _refused(mtls_server, edge_02, "gearbox-01") is Code.PERMISSION_DENIED
    # Its pattern "gearbox-02*" covers gearbox-02 and gearbox-02b.
    _stream(mtls_server, edge_02, "gearbox-02")
    _stream(mtls_server, edge_02, "gearbox-02b")
    assert _revolutions(mtls_server) == {"gearbox-02": 3, "gearbox-02b": 3}


def test_metadata_asset_is_checked_before_the_hello(
    tls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    # No Hello at all: the routing metadata alone is refused (a proxy would route on it).
    edge_01 = _security(pki, token=tokens["edge-01"])
    assert _refused(tls_server, edge_01, "gearbox-02", hello=False) is Code.PERMISSION_DENIED
    # Without auth checks this stream would end OK with no reply.
    assert _stream(tls_server, edge_01, "gearbox-01", hello=False) == []


def test_agent_stops_at_permission_denied_without_retrying(
    tls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    client = StreamClient(
        f"127.0.0.1:{tls_server.grpc_port}",
        "gearbox-02",
        connect_timeout_seconds=TIMEOUT,
        backoff=Backoff(base=0.05, cap=0.1),
        security=_security(pki, token=tokens["edge-01"]),
    )
    rows = np.zeros((2, SPR))
    with pytest.raises(TransportError) as info:
        client.run(iter([RevolutionBlock(rows, np.array([1.0, 2.0]), 1000.0)]))
    assert info.value.code is Code.PERMISSION_DENIED
    assert client.result().reconnects == 0


def test_agent_with_token_streams_its_asset_exactly_once(
    tls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    client = StreamClient(
        f"127.0.0.1:{tls_server.grpc_port}",
        "gearbox-01",
        batch_revolutions=4,
        max_latency_seconds=0.05,
        connect_timeout_seconds=TIMEOUT,
        security=_security(pki, token=tokens["edge-01"]),
    )
    rows = np.random.default_rng(0).standard_normal((10, SPR))
    result = client.run(iter([RevolutionBlock(rows, 1.7e9 + np.arange(10.0), 1000.0)]))
    assert (result.sent, result.acknowledged, result.rejected_total) == (10, 10, 0)
    assert _revolutions(tls_server) == {"gearbox-01": 10}


# -- admin and health -------------------------------------------------------------------


def test_admin_calls_need_the_admin_right(
    tls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    for security, code in (
        (_security(pki), Code.UNAUTHENTICATED),
        (_security(pki, token=tokens["stranger"]), Code.UNAUTHENTICATED),
        (_security(pki, token=tokens["edge-01"]), Code.PERMISSION_DENIED),
    ):
        with pytest.raises(grpc.RpcError) as info:
            _admin_status(tls_server, security)
        assert info.value.code() is code
    assert _admin_status(tls_server, _security(pki, token=tokens["ops"])) == []


def test_status_command_authenticates_with_tls_and_token(
    tls_server: ServerApp, pki: Pki, tokens: dict[str, Path]
) -> None:
    _stream(tls_server, _security(pki, token=tokens["edge-01"]), "gearbox-01")
    base = [
        sys.executable,
        "-m",
        "gearwatch.cli.main",
        "status",
        "--server",
        f"127.0.0.1:{tls_server.grpc_port}",
        "--tls-ca",
        str(pki.ca),
    ]

    def run(*extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [*base, *extra], capture_output=True, text=True, timeout=60, check=False
        )

    ops = run("--token-file", str(tokens["ops"]))
    assert ops.returncode == 0, ops.stderr
    assert any(line.split()[:3] == ["gearbox-01", "2", "3"] for line in ops.stdout.splitlines())
    edge = run("--token-file", str(tokens["edge-01"]))
    assert edge.returncode == 1 and "PERMISSION_DENIED" in edge.stderr


def test_health_answers_without_credentials(tls_server: ServerApp, pki: Pki) -> None:
    with _channel(tls_server, _security(pki)) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service="gearwatch.v1.Ingest"), timeout=TIMEOUT
        )
    assert reply.status == health_pb2.HealthCheckResponse.SERVING
