"""Bearer tokens: minting them, hashing them, and finding one among hashes in constant time.

The server never needs a token itself, only its SHA-256: the configuration
can hold ``token_sha256`` (so a leaked server config leaks no credential),
and a ``token_file`` is hashed as it is read and the text dropped. A
presented token is hashed and compared with every stored hash through
`hmac.compare_digest`, without stopping at the first match, so neither the
bytes of a hash nor the position of a match show in the response time.
A token has 256 random bits, so a plain unsalted hash is enough: there is no
dictionary to try.

Examples
--------
>>> token = mint_token()
>>> token.startswith(TOKEN_PREFIX) and len(token) > 40
True
>>> table = TokenTable([(token_digest(token), "edge-01")])
>>> table.find(token), table.find("gwt_" + "x" * 43)
('edge-01', None)
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from collections.abc import Iterable
from typing import Generic, TypeVar

__all__ = [
    "TOKEN_PREFIX",
    "TokenTable",
    "mint_token",
    "parse_sha256",
    "token_digest",
]

TOKEN_PREFIX = "gwt_"
"""Marks gearwatch tokens, so a secret scanner (or a person) can recognise a leaked one."""

_HEX_SHA256 = re.compile(r"^[0-9a-fA-F]{64}$")

T = TypeVar("T")


def mint_token() -> str:
    """A new token: the prefix and 256 bits from `secrets`, URL-safe base64."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def token_digest(token: str) -> bytes:
    """The SHA-256 of ``token`` (UTF-8), as stored and compared."""
    return hashlib.sha256(token.encode("utf-8")).digest()


def parse_sha256(text: str) -> bytes:
    """The digest written as 64 hex digits (as `gearwatch token` prints it).

    Raises
    ------
    ValueError
        If ``text`` is not 64 hex digits.
    """
    if not isinstance(text, str) or not _HEX_SHA256.match(text):
        raise ValueError(f"expected 64 hex digits (a SHA-256), got {text!r}")
    return bytes.fromhex(text)


class TokenTable(Generic[T]):
    """Token digests, each with what it grants; `find` looks one up in constant time.

    Parameters
    ----------
    entries : iterable of (bytes, T)
        32-byte SHA-256 digests and their values.

    Raises
    ------
    ValueError
        If a digest is not 32 bytes or appears twice (two identities sharing a
        token could not be told apart).
    """

    def __init__(self, entries: Iterable[tuple[bytes, T]]) -> None:
        self._entries = tuple(entries)
        seen: set[bytes] = set()
        for digest, _ in self._entries:
            if len(digest) != 32:
                raise ValueError("a token digest is 32 bytes (SHA-256)")
            if digest in seen:
                raise ValueError("the same token is configured twice")
            seen.add(digest)

    def __len__(self) -> int:
        return len(self._entries)

    def find(self, token: str) -> T | None:
        """The value of ``token``'s digest, or None; every entry is compared every time."""
        presented = token_digest(token)
        found: T | None = None
        for digest, value in self._entries:
            if hmac.compare_digest(digest, presented):
                found = value
        return found
