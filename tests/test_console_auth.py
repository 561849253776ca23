"""The console's logins, sessions, Origin allow-list and rate limits (services/console/auth.py)."""

from __future__ import annotations

import time

import pytest

from services.console import auth


def test_a_code_logs_in_with_its_role_and_a_wrong_one_does_not():
    a = auth.Auth("operatorcode1", "viewercode22", ttl_s=60)
    assert a.login("nope-nope", "10.0.0.1") is None
    token, session = a.login(" OperatorCode1 ", "10.0.0.1")  # typed as read: spaces and case do not matter
    assert session.role == "operator" and a.session(token) is session
    token_v, viewer = a.login("viewercode22", "10.0.0.1")
    assert viewer.role == "viewer" and token_v != token and len(token) >= 40
    a.logout(token)
    assert a.session(token) is None and a.session(None) is None and a.session("forged") is None


def test_a_session_expires():
    a = auth.Auth("operatorcode1", "viewercode22", ttl_s=0.05)
    token, _ = a.login("operatorcode1", "r")
    time.sleep(0.1)
    assert a.session(token) is None


def test_logins_are_limited_per_address():
    a = auth.Auth("operatorcode1", "viewercode22", ttl_s=60, login_rate_hz=0.01, login_burst=5)
    for _ in range(5):
        assert a.login("wrong-code", "10.0.0.9") is None
    with pytest.raises(auth.LoginThrottled):
        a.login("operatorcode1", "10.0.0.9")  # even the right code, from the guessing address
    assert a.login("operatorcode1", "10.0.0.10") is not None  # another address is not held up


def test_the_token_bucket_allows_a_burst_then_the_rate():
    bucket = auth.TokenBucket(rate_hz=1.0, burst=3)
    t0 = 1000.0
    assert [bucket.take(t0) for _ in range(5)] == [True, True, True, False, False]
    assert bucket.take(t0 + 0.5) is False and bucket.take(t0 + 1.01) is True


def test_a_sessions_sockets_share_its_prompt_limit():
    """A page that reconnects (or a second tab) does not get a fresh burst; another login does."""
    a = auth.Auth("operatorcode1", "viewercode22", ttl_s=60)
    _, session = a.login("operatorcode1", "10.0.0.1")
    first = session.prompt_bucket(rate_hz=0.01, burst=3)
    assert [first.take() for _ in range(3)] == [True, True, True]
    again = session.prompt_bucket(rate_hz=0.01, burst=3)  # the page's next socket
    assert again is first and again.take() is False
    _, other = a.login("operatorcode1", "10.0.0.1")
    assert other.prompt_bucket(rate_hz=0.01, burst=3).take() is True


def test_only_the_consoles_own_origins_and_the_configured_ones():
    allowed = auth.allowed_origins("http", "0.0.0.0", 8080, ["https://robot.local:8443/"])
    assert auth.origin_ok("http://127.0.0.1:8080", allowed) and auth.origin_ok("http://localhost:8080", allowed)
    assert auth.origin_ok("https://robot.local:8443", allowed)
    assert not auth.origin_ok("http://evil.example:8080", allowed)
    assert not auth.origin_ok("http://127.0.0.1:9999", allowed)  # another page on the same machine
    assert not auth.origin_ok("null", allowed) and not auth.origin_ok("", allowed)
    assert auth.origin_ok(None, allowed)  # no browser: the session cookie still decides


def test_codes_are_long_and_unambiguous():
    codes = {auth.new_code() for _ in range(200)}
    assert len(codes) == 200
    assert all(len(c) == auth.CODE_LENGTH and set(c) <= set(auth.CODE_ALPHABET) for c in codes)
    assert not set("01ilo") & set(auth.CODE_ALPHABET)
