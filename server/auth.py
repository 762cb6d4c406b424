"""Tokens: random sensor tokens stored as salted scrypt hashes; the admin token from Settings."""

from __future__ import annotations

import hashlib
import hmac
import secrets

# scrypt cost (RFC 7914 interactive parameters); about 60 ms per hash on one core.
SCRYPT_N = 2**14
SCRYPT_R = 8
SCRYPT_P = 1
_DKLEN = 32


def new_token() -> str:
    return secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    """`scrypt$n$r$p$salt_hex$hash_hex` of the token with a fresh 16-byte salt."""
    salt = secrets.token_bytes(16)
    digest = _scrypt(token, salt, SCRYPT_N, SCRYPT_R, SCRYPT_P)
    return f"scrypt${SCRYPT_N}${SCRYPT_R}${SCRYPT_P}${salt.hex()}${digest.hex()}"


def verify_token(token: str, token_hash: str) -> bool:
    try:
        scheme, n, r, p, salt_hex, digest_hex = token_hash.split("$")
    except ValueError:
        return False
    if scheme != "scrypt":
        return False
    digest = _scrypt(token, bytes.fromhex(salt_hex), int(n), int(r), int(p))
    return hmac.compare_digest(digest, bytes.fromhex(digest_hex))


def same_secret(given: str | None, expected: str | None) -> bool:
    """Constant-time comparison; False when either side is missing."""
    if not given or not expected:
        return False
    return hmac.compare_digest(given.encode(), expected.encode())


def bearer_token(authorization: str | None, query_token: str | None = None) -> str | None:
    """The token of an `Authorization: Bearer <t>` header, else of a `?token=` query parameter."""
    if authorization:
        scheme, _, value = authorization.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    return query_token or None


def _scrypt(token: str, salt: bytes, n: int, r: int, p: int) -> bytes:
    return hashlib.scrypt(token.encode(), salt=salt, n=n, r=r, p=p, dklen=_DKLEN, maxmem=64 * 1024 * 1024)


class SensorTokenCache:
    """Remembers (sensor, token) pairs already verified against a given hash, so a REST sensor
    posting at 30 Hz does not pay for scrypt on every request. Keyed by the stored hash, so a
    re-registered sensor (new hash) is verified afresh."""

    def __init__(self) -> None:
        self._verified: dict[str, tuple[str, bytes]] = {}

    def verify(self, sensor_id: str, token: str, token_hash: str) -> bool:
        fingerprint = hashlib.sha256(token.encode()).digest()
        known = self._verified.get(sensor_id)
        if known is not None and known[0] == token_hash and hmac.compare_digest(known[1], fingerprint):
            return True
        if not verify_token(token, token_hash):
            return False
        self._verified[sensor_id] = (token_hash, fingerprint)
        return True
