from __future__ import annotations

from server.auth import SensorTokenCache, bearer_token, hash_token, new_token, same_secret, verify_token


def test_tokens_are_random_and_hashes_salted() -> None:
    a, b = new_token(), new_token()
    assert a != b and len(a) >= 40
    h1, h2 = hash_token(a), hash_token(a)
    assert h1 != h2  # fresh salt each time
    assert verify_token(a, h1) and verify_token(a, h2)
    assert not verify_token(b, h1)
    assert not verify_token(a, "garbage") and not verify_token(a, "md5$1$1$1$00$00")


def test_bearer_header_wins_over_query() -> None:
    assert bearer_token("Bearer abc") == "abc"
    assert bearer_token("bearer  abc ") == "abc"
    assert bearer_token("Basic abc") is None
    assert bearer_token(None, "q") == "q"
    assert bearer_token("Bearer h", "q") == "h"
    assert bearer_token(None, "") is None


def test_same_secret_refuses_missing_values() -> None:
    assert same_secret("x" * 20, "x" * 20)
    assert not same_secret("x" * 20, "y" * 20)
    assert not same_secret(None, "x") and not same_secret("x", None)


def test_cache_follows_the_stored_hash() -> None:
    cache = SensorTokenCache()
    token = new_token()
    h = hash_token(token)
    assert cache.verify("s", token, h) and cache.verify("s", token, h)
    assert not cache.verify("s", "wrong", h)
    assert not cache.verify("s", token, hash_token("re-registered with another token"))
