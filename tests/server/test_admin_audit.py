"""Relearn, undo, history and numbering reset through the real server over real gRPC.

The server is `ServerApp` with the real ingest and state file, so the undo
is exercised end to end.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import grpc
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.credentials import ClientTlsConfig, load_security
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.app import ServerApp
from gearwatch.server.audit import audit_path_for
from gearwatch.server.config import load_server_config
from gearwatch.server.frames import PROTOCOL_VERSION
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.tokens import mint_token, token_digest
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc
from tests.server.pki import make_pki
from tests.server.running import gearwatch
from tests.server.test_grpc_service import RawStream, frame

pytestmark = pytest.mark.integration

LEARN = 20
HOST = PluginHost(autoload=False)
TIMEOUT = 30.0
Code = grpc.StatusCode


def _config(tmp_path: Path, extra: dict[str, object] | None = None) -> Path:
    path = tmp_path / "server.yaml"
    path.write_text(
        json.dumps(
            {
                "grpc": {"listen": "127.0.0.1:0"},
                "metrics": {"listen": "127.0.0.1:0"},
                "state": {"path": str(tmp_path / "state.sqlite")},
                "default_pipeline": {"learn_revolutions": LEARN, "detectors": ["optimal_filter"]},
                **(extra or {}),
            }
        )
    )
    return path


def _server(config: Path) -> ServerApp:
    return ServerApp(load_server_config(config, {}), registry=CollectorRegistry(), host=HOST)


def _rows(count: int, seed: int) -> np.ndarray:
    rows = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed).revolutions(count, 1.0)
    return rows.astype(np.float32).astype(np.float64)


def _send(app: ServerApp, first: int, rows: np.ndarray) -> None:
    stream = RawStream(f"127.0.0.1:{app.grpc_port}")
    try:
        stream.hello("gb")
        ack = stream.batch(*(frame(first + i, "gb", row) for i, row in enumerate(rows)))
        assert not ack.rejections, ack
    finally:
        stream.channel.close()


def _call(app: ServerApp, method: str, request: object) -> object:
    with grpc.insecure_channel(f"127.0.0.1:{app.grpc_port}") as channel:
        return getattr(ingest_pb2_grpc.AdminStub(channel), method)(request, timeout=TIMEOUT)


def _detector(app: ServerApp) -> ingest_pb2.DetectorStatus:
    reply = _call(app, "Status", ingest_pb2.StatusRequest())
    assert isinstance(reply, ingest_pb2.StatusResponse)
    (gb,) = [a for a in reply.assets if a.asset == "gb"]
    return gb.detectors[0]


def _history(app: ServerApp) -> ingest_pb2.HistoryResponse:
    reply = _call(app, "History", ingest_pb2.HistoryRequest(asset="gb"))
    assert isinstance(reply, ingest_pb2.HistoryResponse)
    return reply


@pytest.mark.parametrize("seed", [3, 11])
def test_relearn_is_audited_and_undo_brings_back_the_learned_s_d(tmp_path: Path, seed: int) -> None:
    config = _config(tmp_path)
    rows = _rows(LEARN + 20, seed)
    with _server(config) as app:
        _send(app, 0, rows[: LEARN + 5])
        learned = _detector(app)
        assert learned.phase == "monitoring" and math.isfinite(learned.threshold)
        _call(app, "Relearn", ingest_pb2.RelearnRequest(asset="gb"))
        _send(app, LEARN + 5, rows[LEARN + 5 : LEARN + 8])  # learning anew: no S_d
        assert _detector(app).phase == "learning"
        (record,) = _history(app).records
        assert record.action == ingest_pb2.AuditRecord.RELEARN and record.undoable
        assert record.outcome == ingest_pb2.AuditRecord.DONE
        assert record.identity.startswith("peer ipv4:127.0.0.1:")
        (d,) = record.detectors
        assert (d.phase_before, d.threshold_before) == ("monitoring", learned.threshold)
        assert d.phase_after == "learning" and math.isnan(d.threshold_after)

        undo = _call(app, "UndoRelearn", ingest_pb2.UndoRelearnRequest(asset="gb"))
        assert isinstance(undo, ingest_pb2.UndoRelearnResponse)
        assert list(undo.detectors) == ["optimal_filter"] and undo.undone_record == record.id
        _send(app, LEARN + 8, rows[LEARN + 8 : LEARN + 9])
        restored = _detector(app)
        assert (restored.phase, restored.threshold) == ("monitoring", learned.threshold)
        with pytest.raises(grpc.RpcError) as again:
            _call(app, "UndoRelearn", ingest_pb2.UndoRelearnRequest(asset="gb"))
        assert again.value.code() is Code.FAILED_PRECONDITION
        assert "already restored" in (again.value.details() or "")
    with _server(config) as app:  # the trail and the restored baseline survive a restart
        first, second = _history(app).records
        assert not first.undoable and second.action == ingest_pb2.AuditRecord.UNDO_RELEARN
        assert first.detectors[0].phase_after == "learning"  # what the undo found
        assert second.detectors[0].threshold_after == learned.threshold
    offline = gearwatch("status", "--history", "gb", "--state", str(tmp_path / "state.sqlite"))
    assert offline.returncode == 0, offline.stderr
    assert [line.split()[2] for line in offline.stdout.splitlines() if line.startswith("#")] == [
        "relearn",
        "undo-relearn",
    ]


def test_undo_after_a_restart_before_the_agent_reconnects(tmp_path: Path) -> None:
    """The operator's usual order: relearn, regret it later, undo with no agent connected."""
    config = _config(tmp_path)
    rows = _rows(LEARN + 10, 7)
    with _server(config) as app:
        _send(app, 0, rows[: LEARN + 5])
        learned = _detector(app)
        _call(app, "Relearn", ingest_pb2.RelearnRequest(asset="gb"))
    with _server(config) as app:  # no stream has opened since the restart
        undo = _call(app, "UndoRelearn", ingest_pb2.UndoRelearnRequest(asset="gb"))
        assert isinstance(undo, ingest_pb2.UndoRelearnResponse)
        assert list(undo.detectors) == ["optimal_filter"]
        _send(app, LEARN + 5, rows[LEARN + 5 : LEARN + 6])
        restored = _detector(app)
        assert (restored.phase, restored.threshold) == ("monitoring", learned.threshold)


def test_undo_with_nothing_learned_is_refused_with_the_reason(tmp_path: Path) -> None:
    with _server(_config(tmp_path)) as app:
        _send(app, 0, _rows(5, 1))  # still learning: a relearn replaces nothing learned
        _call(app, "Relearn", ingest_pb2.RelearnRequest(asset="gb"))
        with pytest.raises(grpc.RpcError) as info:
            _call(app, "UndoRelearn", ingest_pb2.UndoRelearnRequest(asset="gb"))
        assert info.value.code() is Code.FAILED_PRECONDITION
        assert "no previous baseline is kept" in (info.value.details() or "")
        cli = gearwatch(
            "relearn", "--undo", "gb", "--yes", "--server", f"127.0.0.1:{app.grpc_port}"
        )
        assert cli.returncode == 1 and "no previous baseline is kept" in cli.stderr
        with pytest.raises(grpc.RpcError) as unknown:
            _call(app, "History", ingest_pb2.HistoryRequest(asset="nope"))
        assert unknown.value.code() is Code.NOT_FOUND


def test_a_damaged_audit_file_stops_the_server_naming_it(tmp_path: Path) -> None:
    config = _config(tmp_path)
    audit = audit_path_for(tmp_path / "state.sqlite")
    audit.write_bytes(b"garbage" * 1000)
    done = gearwatch("server", "--config", str(config))
    assert done.returncode == 2 and str(audit) in done.stderr


def test_reset_numbering_end_to_end(tmp_path: Path) -> None:
    with _server(_config(tmp_path)) as app:
        _send(app, 0, _rows(LEARN + 2, 5))
        threshold = _detector(app).threshold
        reply = _call(app, "ResetNumbering", ingest_pb2.ResetNumberingRequest(asset="gb"))
        assert isinstance(reply, ingest_pb2.ResetNumberingResponse)
        assert (reply.had_committed, reply.previous_sequence) == (True, LEARN + 1)
        _send(app, 0, _rows(1, 6))  # numbering restarted: accepted again from 0
        assert _detector(app).threshold == threshold  # the baseline is kept
        (record,) = _history(app).records
        assert record.action == ingest_pb2.AuditRecord.RESET_NUMBERING


def test_the_new_admin_methods_need_the_admin_right_and_record_the_identity(
    tmp_path: Path,
) -> None:
    pki = make_pki(tmp_path / "pki")
    tokens = {name: mint_token() for name in ("edge-01", "ops")}
    auth = {
        "tokens": [
            {
                "identity": "edge-01",
                "token_sha256": token_digest(tokens["edge-01"]).hex(),
                "assets": ["gb"],
            },
            {"identity": "ops", "token_sha256": token_digest(tokens["ops"]).hex(), "admin": True},
        ]
    }
    tls = {"cert": str(pki.server.cert), "key": str(pki.server.key)}
    config = _config(tmp_path, {"tls": tls, "auth": auth})
    with _server(config) as app:
        target = f"127.0.0.1:{app.grpc_port}"

        def call(token: str, method: str, request: object) -> object:
            token_file = tmp_path / "token"
            token_file.write_text(token + "\n")
            token_file.chmod(0o600)
            security = load_security(ClientTlsConfig(ca=pki.ca), token_file)
            assert security is not None
            with grpc.secure_channel(target, security.channel_credentials()) as channel:
                stub = ingest_pb2_grpc.AdminStub(channel)
                return getattr(stub, method)(request, timeout=TIMEOUT)

        requests = {
            "UndoRelearn": ingest_pb2.UndoRelearnRequest(asset="gb"),
            "History": ingest_pb2.HistoryRequest(asset="gb"),
            "ResetNumbering": ingest_pb2.ResetNumberingRequest(asset="gb"),
            "Relearn": ingest_pb2.RelearnRequest(asset="gb"),
        }
        for method, request in requests.items():
            with pytest.raises(grpc.RpcError) as info:
                call(tokens["edge-01"], method, request)
            assert info.value.code() is Code.PERMISSION_DENIED, method
            with pytest.raises(grpc.RpcError) as nobody:
                call(mint_token(), method, request)
            assert nobody.value.code() is Code.UNAUTHENTICATED, method
        with pytest.raises(grpc.RpcError) as unknown:  # admitted; the asset is unknown
            call(tokens["ops"], "Relearn", requests["Relearn"])
        assert unknown.value.code() is Code.NOT_FOUND
        assert audit_path_for(tmp_path / "state.sqlite").exists()


def test_an_admin_relearn_records_the_authenticated_identity(tmp_path: Path) -> None:
    pki = make_pki(tmp_path / "pki")
    ops = mint_token()
    auth = {
        "tokens": [
            {
                "identity": "ops",
                "token_sha256": token_digest(ops).hex(),
                "admin": True,
                "assets": ["*"],
            }
        ]
    }
    tls = {"cert": str(pki.server.cert), "key": str(pki.server.key)}
    with _server(_config(tmp_path, {"tls": tls, "auth": auth})) as app:
        token_file = tmp_path / "ops.token"
        token_file.write_text(ops + "\n")
        token_file.chmod(0o600)
        base = [
            "--server",
            f"127.0.0.1:{app.grpc_port}",
            "--tls-ca",
            str(pki.ca),
            "--token-file",
            str(token_file),
        ]
        _stream_with_token(app, pki.ca, ops)
        relearn = gearwatch("relearn", "gb", "--yes", *base)
        assert relearn.returncode == 0, relearn.stderr
        history = gearwatch("status", "--history", "gb", "--json", *base)
        assert history.returncode == 0, history.stderr
        (record,) = json.loads(history.stdout)
        assert record["identity"].startswith("ops (token, peer ipv4:127.0.0.1:")
        assert record["action"] == "relearn" and record["outcome"] == "done"


def _stream_with_token(app: ServerApp, ca: Path, token: str) -> None:
    credentials = grpc.composite_channel_credentials(
        grpc.ssl_channel_credentials(ca.read_bytes()),
        grpc.access_token_call_credentials(token),
    )
    with grpc.secure_channel(f"127.0.0.1:{app.grpc_port}", credentials) as channel:
        stub = ingest_pb2_grpc.IngestStub(channel)
        messages = [
            ingest_pb2.AgentMessage(
                hello=ingest_pb2.Hello(assets=["gb"], protocol_version=PROTOCOL_VERSION)
            ),
            ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=[frame(0, "gb")])),
        ]
        replies = stub.Stream(
            iter(messages), metadata=(("gearwatch-asset", "gb"),), timeout=TIMEOUT
        )
        for _ in replies:
            pass
