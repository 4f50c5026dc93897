"""The server's YAML configuration: the example file, errors naming file and key, overrides."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from gearwatch.server.config import (
    DEFAULT_GRPC_LISTEN,
    DEFAULT_METRICS_LISTEN,
    DEFAULT_STATE_FILE,
    ConfigError,
    ServerConfig,
    UnknownAssets,
    load_server_config,
    split_host_port,
)
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE

EXAMPLE = Path(__file__).resolve().parents[2] / "configs" / "server.example.yaml"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "server.yaml"
    path.write_text(text)
    return path


def test_example_file_loads() -> None:
    config = load_server_config(EXAMPLE)
    assert config.source == EXAMPLE
    assert config.grpc.listen == DEFAULT_GRPC_LISTEN
    assert config.grpc.max_workers is None  # deprecated: not in the example any more
    assert config.grpc.max_streams is None  # one per asset the server may hold
    assert config.grpc.max_message_bytes == 16 * 1024 * 1024
    assert config.grpc.hello_timeout_seconds == 10.0
    assert config.metrics.listen == DEFAULT_METRICS_LISTEN
    assert config.state.path == EXAMPLE.parent / DEFAULT_STATE_FILE
    assert config.unknown_assets is UnknownAssets.ACCEPT
    assert config.default_pipeline == DEFAULT_PIPELINE
    assert sorted(config.assets) == ["gearbox-01", "gearbox-02", "gearbox-03"]
    first = config.pipeline_for("gearbox-01")
    assert first is not None and first.learn_revolutions == 100
    assert first.detectors == DEFAULT_PIPELINE.detectors
    second = config.pipeline_for("gearbox-02")
    assert second is not None
    assert [d.name for d in second.detectors] == ["optimal_filter", "optimal_filter_relative"]
    assert second.detectors[1].params == {"relative": True}
    assert config.pipeline_for("gearbox-03") == DEFAULT_PIPELINE
    assert config.pipeline_for("not-listed") == DEFAULT_PIPELINE


def test_no_file_gives_defaults_in_the_current_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    config = load_server_config(None, {})
    assert config == ServerConfig(state=config.state)
    assert config.state.path == tmp_path / DEFAULT_STATE_FILE
    assert config.source is None
    assert config.pipeline_for("anything") == DEFAULT_PIPELINE


def test_empty_file_gives_defaults(tmp_path: Path) -> None:
    config = load_server_config(_write(tmp_path, "# nothing yet\n"))
    assert config.grpc.listen == DEFAULT_GRPC_LISTEN
    assert config.state.path == tmp_path / DEFAULT_STATE_FILE


def test_relative_state_path_resolves_against_the_file(tmp_path: Path) -> None:
    folder = tmp_path / "etc"
    folder.mkdir()
    path = folder / "server.yaml"
    path.write_text("state: {path: data/state.sqlite}\n")
    assert load_server_config(path).state.path == folder / "data" / "state.sqlite"
    path.write_text(f"state: {{path: {tmp_path / 'abs.sqlite'}}}\n")
    assert load_server_config(path).state.path == tmp_path / "abs.sqlite"


def test_overrides_win(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _write(
        tmp_path,
        "grpc: {listen: '0.0.0.0:50051', max_workers: 8, max_streams: 2}\n"
        "metrics: {listen: '0.0.0.0:9109'}\n"
        "state: {path: from-file.sqlite}\n",
    )
    monkeypatch.chdir(tmp_path / "..")
    config = load_server_config(
        path,
        {"grpc_listen": "127.0.0.1:0", "metrics_listen": "[::1]:0", "state": "cli.sqlite"},
    )
    assert config.grpc.listen == "127.0.0.1:0"
    assert (config.grpc.max_workers, config.grpc.max_streams) == (8, 2)  # the rest stays
    assert config.metrics.listen == "[::1]:0"
    assert config.state.path == tmp_path.parent / "cli.sqlite"  # relative to the cwd


def test_max_workers_is_deprecated_read_and_ignored(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = _write(tmp_path, "grpc: {max_workers: 8}\n")  # a configuration from the field
    with caplog.at_level(logging.WARNING, logger="gearwatch.server.config"):
        config = load_server_config(path)
    assert config.grpc.max_streams is None  # not derived from the threads any more
    warned = [r.getMessage() for r in caplog.records if "max_workers" in r.getMessage()]
    assert len(warned) == 1, caplog.records
    assert f"{path}: grpc.max_workers is deprecated and ignored" in warned[0]
    assert "grpc.max_streams" in warned[0] and "admission.max_assets, 2000" in warned[0]


def test_none_overrides_are_ignored(tmp_path: Path) -> None:
    path = _write(tmp_path, "metrics: {listen: '0.0.0.0:9200'}\n")
    config = load_server_config(path, {"grpc_listen": None, "metrics_listen": None, "state": None})
    assert config.metrics.listen == "0.0.0.0:9200"


def test_bad_override(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--metrics-listen"):
        load_server_config(None, {"metrics_listen": "localhost"})
    with pytest.raises(ConfigError, match=r"overrides: unknown keys \['grpc'\]"):
        load_server_config(None, {"grpc": "127.0.0.1:1"})


def test_refuse_unknown_assets(tmp_path: Path) -> None:
    path = _write(tmp_path, "unknown_assets: refuse\nassets:\n  gearbox-01:\n")
    config = load_server_config(path)
    assert config.pipeline_for("gearbox-01") == DEFAULT_PIPELINE
    assert config.pipeline_for("gearbox-99") is None


def test_asset_pipelines_inherit_from_the_default_pipeline(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        "default_pipeline: {learn_revolutions: 30, detectors: [kurtosis]}\n"
        "assets:\n"
        "  a: {learn_revolutions: 80}\n"
        "  b: {detectors: [cepstrum]}\n",
    )
    config = load_server_config(path)
    a, b = config.pipeline_for("a"), config.pipeline_for("b")
    assert a is not None and b is not None
    assert (a.learn_revolutions, [d.name for d in a.detectors]) == (80, ["kurtosis"])
    assert (b.learn_revolutions, [d.name for d in b.detectors]) == (30, ["cepstrum"])
    assert config.pipeline_for("c") == config.default_pipeline


@pytest.mark.parametrize(
    ("text", "key", "expected"),
    [
        ("grpc: {listen: localhost}\n", "grpc.listen", "HOST:PORT"),
        ("grpc: {listen: 'localhost:99999'}\n", "grpc.listen", "0-65535"),
        ("grpc: {listen: '::1:50051'}\n", "grpc.listen", "brackets"),
        ("grpc: {listen: '[nope]:50051'}\n", "grpc.listen", "IPv6"),
        ("grpc: {listen: 'bad host:1'}\n", "grpc.listen", "host name"),
        ("grpc: {listen: 50051}\n", "grpc.listen", "HOST:PORT string"),
        ("grpc: {max_workers: 0}\n", "grpc.max_workers", "integer from 1"),
        ("grpc: {max_streams: 0}\n", "grpc.max_streams", "from 1 to 2000"),
        ("grpc: {max_streams: 2001}\n", "grpc.max_streams", "at most admission.max_assets"),
        (
            "admission: {max_assets: 10}\ngrpc: {max_streams: 11}\n",
            "grpc.max_streams",
            "from 1 to 10",
        ),
        ("grpc: {max_workers: many}\n", "grpc.max_workers", "integer"),
        ("grpc: {max_workers: true}\n", "grpc.max_workers", "integer"),
        ("grpc: {max_message_bytes: 10}\n", "grpc.max_message_bytes", "integer from 1024"),
        ("grpc: {hello_timeout_seconds: 0}\n", "grpc.hello_timeout_seconds", "from 0.1 to 3600"),
        ("grpc: [listen]\n", "grpc", "expected a mapping"),
        ("metrics: {listen: ':9109'}\n", "metrics.listen", "HOST:PORT"),
        ("state: {path: ''}\n", "state.path", "file path"),
        ("state: {path: 12}\n", "state.path", "file path"),
        ("unknown_assets: maybe\n", "unknown_assets", "accept or refuse"),
        ("assets: [gearbox-01]\n", "assets", "mapping of asset id"),
        ("assets: {42: {}}\n", "assets", "asset id 42: expected a string"),
        ("assets: {'bad id': {}}\n", "assets", "letters, digits"),
        ("assets: {" + "x" * 129 + ": {}}\n", "assets", "1 to 128"),
        ("assets: {a: {learn_revolutions: 0}}\n", "assets.a.learn_revolutions", "positive"),
        ("assets: {a: {detectors: []}}\n", "assets.a.detectors", "non-empty list"),
        ("default_pipeline: {learn_revolutions: -1}\n", "default_pipeline.learn_revolutions", ""),
        ("- a list\n", "(top level)", "expected a mapping"),
    ],
)
def test_bad_values_name_file_and_key(tmp_path: Path, text: str, key: str, expected: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_server_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    assert f": {key}" in message
    assert expected in message


@pytest.mark.parametrize(
    ("text", "where", "unknown"),
    [
        ("grcp: {}\n", "(top level)", "grcp"),
        ("grpc: {listen_on: '127.0.0.1:1'}\n", "grpc", "listen_on"),
        ("metrics: {port: 9109}\n", "metrics", "port"),
        ("state: {file: x.sqlite}\n", "state", "file"),
        ("default_pipeline: {learn: 5}\n", "default_pipeline", "learn"),
        ("assets: {a: {detector: [kurtosis]}}\n", "assets.a", "detector"),
    ],
)
def test_unknown_keys_are_errors(tmp_path: Path, text: str, where: str, unknown: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_server_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {where}: unknown keys")
    assert repr(unknown) in message


def test_invalid_yaml_and_missing_file_name_the_file(tmp_path: Path) -> None:
    path = _write(tmp_path, "grpc: {listen: [\n")
    with pytest.raises(ConfigError, match="not valid YAML") as info:
        load_server_config(path)
    assert str(path) in str(info.value)
    missing = tmp_path / "missing.yaml"
    with pytest.raises(ConfigError, match="cannot read") as info:
        load_server_config(missing)
    assert str(missing) in str(info.value)


def test_yaml_tags_are_not_executed(tmp_path: Path) -> None:
    path = _write(tmp_path, "grpc: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_server_config(path)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("127.0.0.1:9109", ("127.0.0.1", 9109)),
        ("0.0.0.0:0", ("0.0.0.0", 0)),
        ("localhost:50051", ("localhost", 50051)),
        ("gearwatch.example.org:443", ("gearwatch.example.org", 443)),
        ("[::]:50051", ("::", 50051)),
        ("[::1]:9109", ("::1", 9109)),
    ],
)
def test_split_host_port(text: str, expected: tuple[str, int]) -> None:
    assert split_host_port(text) == expected


@pytest.mark.parametrize(
    "text",
    ["9109", ":9109", "host:", "host:-1", "host:65536", "host:٣", "::1:80", "[]:80", "a b:1"],
)
def test_split_host_port_rejects(text: str) -> None:
    with pytest.raises(ValueError):
        split_host_port(text)


def test_detector_work_sets_workers_and_the_deadline(tmp_path: Path) -> None:
    default = load_server_config(_write(tmp_path, "{}\n")).detector_work
    assert (default.workers, default.deadline_seconds) == (None, 5.0)
    path = _write(tmp_path, "detector_work: {workers: 3, deadline_seconds: 0.5}\n")
    work = load_server_config(path).detector_work
    assert (work.workers, work.deadline_seconds) == (3, 0.5)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("detector_work: {workers: 0}\n", "detector_work.workers"),
        ("detector_work: {deadline_seconds: 0}\n", "detector_work.deadline_seconds"),
        ("detector_work: {deadline_seconds: true}\n", "detector_work.deadline_seconds"),
        ("detector_work: {timeout: 1}\n", "detector_work"),
    ],
)
def test_a_bad_detector_work_names_the_file_and_the_key(
    tmp_path: Path, text: str, key: str
) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=key) as info:
        load_server_config(path)
    assert str(info.value).startswith(str(path))


# -- the state store: state.path (SQLite) or state.url (PostgreSQL) ----------------------

_URL = "postgresql://gearwatch@db.plant.example:5433/gearwatch?sslmode=require"


def test_state_url_selects_the_shared_database_kept_whole(tmp_path: Path) -> None:
    config = load_server_config(_write(tmp_path, f"state: {{url: '{_URL}'}}\n"))
    assert config.state.spec == _URL  # a str, every slash kept
    assert config.state.shared
    with pytest.raises(ConfigError, match="no state file path"):
        _ = config.state.path


def test_state_path_is_an_sqlite_file_and_neither_key_is_the_default(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = load_server_config(_write(tmp_path, "state: {path: s.sqlite}\n"))
    assert config.state.spec == config.state.path == tmp_path / "s.sqlite"
    assert not config.state.shared
    assert config.state.audit_file == tmp_path / "s.sqlite.audit"  # beside it, as before
    for text in ("state: {}\n", "grpc: {}\n"):  # neither key: the default file
        config = load_server_config(_write(tmp_path, text))
        assert config.state.spec == tmp_path / DEFAULT_STATE_FILE
    monkeypatch.chdir(tmp_path)
    assert load_server_config(None).state.spec == tmp_path / DEFAULT_STATE_FILE


def test_state_path_and_url_together_are_an_error_naming_file_and_key(tmp_path: Path) -> None:
    path = _write(tmp_path, f"state: {{path: s.sqlite, url: '{_URL}'}}\n")
    with pytest.raises(ConfigError) as info:
        load_server_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}: state: both path and url given")


@pytest.mark.parametrize(
    ("text", "key", "expected"),
    [
        ("state: {url: /var/lib/gearwatch/state.sqlite}\n", "state.url", "postgresql://"),
        ("state: {url: 5432}\n", "state.url", "postgresql://"),
        ("state: {url: 'mysql://db/gw'}\n", "state.url", "postgresql://"),
        (f"state: {{path: '{_URL}'}}\n", "state.path", "state.url"),
        ("state: {audit_path: ''}\n", "state.audit_path", "file path"),
    ],
)
def test_bad_state_values_name_file_and_key(
    tmp_path: Path, text: str, key: str, expected: str
) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_server_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {key}: ")
    assert expected in message


def test_the_audit_trail_of_a_database_is_the_replicas_own_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    config = load_server_config(_write(tmp_path, f"state: {{url: '{_URL}'}}\n"))
    assert config.state.audit_file == tmp_path / "gearwatch-audit.sqlite"  # the working dir
    text = f"state: {{url: '{_URL}', audit_path: trail/audit.sqlite}}\n"
    config = load_server_config(_write(tmp_path, text))
    assert config.state.audit_file == tmp_path / "trail" / "audit.sqlite"  # the file's folder


@pytest.mark.parametrize("spelling", ["postgresql", "postgres", "POSTGRESQL"])
def test_state_flag_with_a_url_overrides_either_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, spelling: str
) -> None:
    url = f"{spelling}://gw@/gearwatch?host=/var/run/postgresql"
    monkeypatch.chdir(tmp_path)
    for text in (
        "state: {path: file.sqlite, audit_path: a.sqlite}\n",
        f"state: {{url: '{_URL}'}}\n",
    ):
        config = load_server_config(_write(tmp_path, text), {"state": url})
        assert config.state.spec == url and config.state.shared
    # the file's audit_path is kept under the flag's store
    assert load_server_config(
        _write(tmp_path, "state: {path: file.sqlite, audit_path: a.sqlite}\n"), {"state": url}
    ).state.audit_file == (tmp_path / "a.sqlite")
    # and a path flag over a url key is an SQLite file again, relative to the cwd
    config = load_server_config(_write(tmp_path, f"state: {{url: '{_URL}'}}\n"), {"state": "x.db"})
    assert config.state.spec == tmp_path / "x.db" and not config.state.shared


def test_the_state_is_named_without_its_password(tmp_path: Path) -> None:
    url = "postgresql://gearwatch:s3cret@db.plant.example/gearwatch"
    config = load_server_config(None, {"state": url})
    assert "s3cret" not in config.state.where
    assert config.state.where == "postgresql://gearwatch@db.plant.example/gearwatch"
