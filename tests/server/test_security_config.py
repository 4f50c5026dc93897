"""The ``tls``, ``auth`` and ``metrics.tls`` sections: what they accept, and errors that locate."""

from __future__ import annotations

from pathlib import Path

import pytest

from gearwatch.server.config import ConfigError, load_server_config
from gearwatch.server.security_config import Grant
from gearwatch.server.tokens import mint_token, token_digest
from tests.server.pki import Pki, make_pki

HASH = "ab" * 32


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"), clients=())


def _load(tmp_path: Path, text: str) -> object:
    path = tmp_path / "server.yaml"
    path.write_text(text)
    return load_server_config(path)


def _tls(pki: Pki, *, client_ca: bool = False) -> str:
    ca = f"\n  client_ca: {pki.ca}" if client_ca else ""
    return f"tls:\n  cert: {pki.server.cert}\n  key: {pki.server.key}{ca}\n"


def test_full_layout_loads_with_relative_paths_and_hashes_only(tmp_path: Path, pki: Pki) -> None:
    token = mint_token()
    (tmp_path / "edge.token").write_text(token + "\n")
    (tmp_path / "edge.token").chmod(0o600)
    config = _load(
        tmp_path,
        _tls(pki, client_ca=True)
        + f"""
auth:
  tokens:
    - {{identity: edge-01, token_file: edge.token, assets: [gearbox-01]}}
    - {{identity: ops, token_sha256: "{HASH.upper()}", admin: true}}
  certificates:
    - {{identity: edge-02, assets: ["line-2-*"]}}
metrics:
  listen: "127.0.0.1:0"
  tls: {{cert: {pki.server.cert}, key: {pki.server.key}}}
""",
    )
    assert config.tls is not None and config.tls.client_ca == pki.ca  # type: ignore[attr-defined]
    auth = config.auth  # type: ignore[attr-defined]
    assert auth.tokens.find(token) == Grant("edge-01", ("gearbox-01",))
    assert auth.tokens.find("gwt_" + "A" * 43) is None
    assert auth.certificates["edge-02"].allows("line-2-gb7")
    assert not auth.certificates["edge-02"].allows("line-3-gb1")
    assert config.metrics.tls.cert == pki.server.cert  # type: ignore[attr-defined]
    assert token not in repr(config)


def test_metrics_listen_override_keeps_metrics_tls(tmp_path: Path, pki: Pki) -> None:
    path = tmp_path / "server.yaml"
    path.write_text(f"metrics:\n  tls: {{cert: {pki.server.cert}, key: {pki.server.key}}}\n")
    config = load_server_config(path, {"metrics_listen": "127.0.0.1:0"})
    assert config.metrics.listen == "127.0.0.1:0" and config.metrics.tls is not None


@pytest.mark.parametrize(
    ("section", "message"),
    [
        (
            "auth:\n  tokens: [{{identity: a, token_sha256: {h}, assets: [gb]}}]\n",
            r"auth: needs tls",
        ),
        (
            "{tls}auth:\n  certificates: [{{identity: a, assets: [gb]}}]\n",
            r"auth.certificates: needs tls.client_ca",
        ),
        ("{tls_ca}", r"tls.client_ca: needs auth"),
        ("{tls}auth: {{}}\n", r"auth: expected at least one entry"),
        (
            "{tls}auth:\n  tokens: [{{identity: a, token_sha256: {h}}}]\n",
            r"tokens\[0\]: expected assets",
        ),
        (
            "{tls}auth:\n  tokens: [{{identity: a, assets: [gb]}}]\n",
            r"tokens\[0\]: expected exactly one of token_file and token_sha256",
        ),
        (
            "{tls}auth:\n  tokens: [{{identity: a, token_sha256: abc, assets: [gb]}}]\n",
            r"tokens\[0\].token_sha256: expected 64 hex digits",
        ),
        (
            "{tls}auth:\n  tokens:\n    - {{identity: a, token_sha256: {h}, assets: [gb]}}\n"
            "    - {{identity: b, token_sha256: {h}, assets: [gb]}}\n",
            r"auth.tokens: the same token is configured twice",
        ),
        (
            "{tls}auth:\n  tokens:\n    - {{identity: a, token_sha256: {h}, assets: [gb]}}\n"
            "    - {{identity: a, token_sha256: {h2}, assets: [gb]}}\n",
            r"auth.tokens: identities \['a'\] appear more than once",
        ),
        (
            "{tls}auth:\n  tokens: [{{identity: a, token_sha256: {h}, assets: ['gb 1']}}]\n",
            r"tokens\[0\].assets: 'gb 1': expected an asset id, or a pattern",
        ),
        (
            "{tls}auth:\n  tokens: [{{identity: a, token_sha256: {h}, admin: yes please}}]\n",
            r"tokens\[0\].admin: expected true or false",
        ),
        (
            "{tls}auth:\n  tokens: [{{identity: a, token_sha256: {h}, asets: [gb]}}]\n",
            r"tokens\[0\]: unknown keys \['asets'\]",
        ),
        ("tls: {{cert: nope.crt, key: nope.key}}\n", r"tls.cert: .*nope.crt: no such file"),
        ("tls: {{cert: {cert}}}\n", r"tls.key: required key is missing"),
        (
            "tls: {{cert: {cert}, key: {ca}}}\n",
            r"tls.key: .*expected the unencrypted PEM key of the certificate",
        ),
        (
            "metrics:\n  tls: {{cert: {ca}, key: {key}}}\n",
            r"metrics.tls.key: .*expected the unencrypted",
        ),
        (
            "{tls}auth:\n  tokens: [{{identity: a, token_file: short, assets: [gb]}}]\n",
            r"token_file: .*short: expected a token of at least",
        ),
    ],
)
def test_mistakes_name_the_file_the_key_and_the_expectation(
    tmp_path: Path, pki: Pki, section: str, message: str
) -> None:
    (tmp_path / "short").write_text("hunter2\n")
    text = section.format(
        tls=_tls(pki),
        tls_ca=_tls(pki, client_ca=True),
        h=HASH,
        h2="cd" * 32,
        cert=pki.server.cert,
        key=pki.server.key,
        ca=pki.ca,
    )
    with pytest.raises(ConfigError, match=message) as info:
        _load(tmp_path, text)
    assert str(tmp_path / "server.yaml") in str(info.value)


def test_encrypted_key_is_refused_without_prompting(tmp_path: Path, pki: Pki) -> None:
    from cryptography.hazmat.primitives import serialization

    key = serialization.load_pem_private_key(pki.server.key.read_bytes(), password=None)
    locked = tmp_path / "locked.key"
    locked.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.BestAvailableEncryption(b"secret"),
        )
    )
    with pytest.raises(ConfigError, match=r"tls.key: .*locked.key"):
        _load(tmp_path, f"tls: {{cert: {pki.server.cert}, key: {locked}}}\n")


def test_token_digest_matches_what_gearwatch_token_prints() -> None:
    token = mint_token()
    assert len(token_digest(token).hex()) == 64
