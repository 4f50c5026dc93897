"""Bearer tokens: minting, digests, and a lookup that compares every entry in constant time."""

from __future__ import annotations

import hmac

import pytest

from gearwatch.server import tokens
from gearwatch.server.tokens import TokenTable, mint_token, parse_sha256, token_digest


def test_minted_tokens_are_prefixed_long_and_distinct() -> None:
    minted = {mint_token() for _ in range(100)}
    assert len(minted) == 100
    assert all(t.startswith("gwt_") and len(t) == 4 + 43 for t in minted)


def test_lookup_compares_every_entry_with_compare_digest(monkeypatch: pytest.MonkeyPatch) -> None:
    names = [f"edge-{i:02d}" for i in range(5)]
    minted = [mint_token() for _ in names]
    table = TokenTable(list(zip(map(token_digest, minted), names, strict=True)))
    calls: list[tuple[bytes, bytes]] = []
    real = hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(tokens.hmac, "compare_digest", spy)
    assert table.find(minted[0]) == "edge-00"  # found first, yet every entry is compared
    assert len(calls) == 5
    assert table.find("gwt_unknown-token-of-some-length") is None
    assert len(calls) == 10


def test_sha256_text_is_64_hex_digits_in_either_case() -> None:
    assert parse_sha256("AB" * 32) == bytes([0xAB]) * 32
    for bad in ("ab" * 31, "zz" * 32, 42):
        with pytest.raises(ValueError, match="64 hex digits"):
            parse_sha256(bad)  # type: ignore[arg-type]


def test_table_refuses_a_shared_token_and_short_digests() -> None:
    digest = token_digest(mint_token())
    with pytest.raises(ValueError, match="twice"):
        TokenTable([(digest, "a"), (digest, "b")])
    with pytest.raises(ValueError, match="32 bytes"):
        TokenTable([(b"short", "a")])
