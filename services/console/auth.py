"""Who may use the console: pairing codes, sessions, roles, the Origin allow-list, rate limits.

At start the console makes two pairing codes (or takes them from its settings): the operator
code and the viewer code. It logs them and writes them to ``<state_dir>/<robot>.codes`` (mode
0600), where the person at the robot computer reads them. A browser logs in with one
(``POST /login``) and gets a session cookie: random, HttpOnly, SameSite=Strict, Secure on https.
A viewer watches and may press STOP; an operator may also take control (or take it over from
another operator, which is logged) and command. The WebSocket upgrade needs a session (401) and,
when the browser sends an Origin, one of the allowed origins (403): another page open in the same
browser cannot drive the robot. Logins are rate-limited per address; prompts per session (all its sockets together).
"""

from __future__ import annotations

import hmac
import json
import os
import secrets
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

Role = Literal["viewer", "operator"]
COOKIE = "mg_console_session"
CODE_ALPHABET = "23456789abcdefghjkmnpqrstuvwxyz"
"""No 0/o, 1/l/i: a code read off a screen and typed is typed right."""
CODE_LENGTH = 10
"""31^10 ~ 8e14 codes: with logins limited per address, not guessed."""


def new_code() -> str:
    return "".join(secrets.choice(CODE_ALPHABET) for _ in range(CODE_LENGTH))


@dataclass
class Session:
    role: Role
    expires: float
    name: str
    prompts: "TokenBucket | None" = None

    def prompt_bucket(self, rate_hz: float, burst: float) -> "TokenBucket":
        """The session's prompt rate limit, shared by all its sockets: a page that reconnects, or
        opens a second tab, does not get a fresh burst."""
        if self.prompts is None:
            self.prompts = TokenBucket(rate_hz, burst)
        return self.prompts


@dataclass
class TokenBucket:
    """``rate_hz`` tokens a second, at most ``burst`` saved up."""

    rate_hz: float
    burst: float
    tokens: float = -1.0
    at: float = field(default_factory=time.monotonic)

    def take(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if self.tokens < 0:  # the first take: full
            self.tokens, self.at = self.burst, now
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self.at) * self.rate_hz)
        self.at = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class Auth:
    """Pairing codes in, sessions out."""

    def __init__(self, operator_code: str, viewer_code: str, ttl_s: float, login_rate_hz: float = 0.2, login_burst: int = 5) -> None:
        self.codes: dict[Role, str] = {"operator": operator_code, "viewer": viewer_code}
        self.ttl_s = ttl_s
        self.sessions: dict[str, Session] = {}
        self._logins: dict[str, TokenBucket] = {}
        self._login_rate, self._login_burst = login_rate_hz, login_burst
        self._count = 0

    def login(self, code: str, remote: str) -> tuple[str, Session] | None:
        """A new session for the right code; None for a wrong one or too many tries from ``remote``
        (LoginThrottled)."""
        bucket = self._logins.setdefault(remote, TokenBucket(self._login_rate, self._login_burst))
        if not bucket.take():
            raise LoginThrottled(remote)
        code = code.strip().lower()
        roles: tuple[Role, ...] = ("operator", "viewer")
        for role in roles:  # compare in constant time: a code is not guessed by timing
            if self.codes[role] and hmac.compare_digest(code.encode(), self.codes[role].encode()):
                self._count += 1
                token = secrets.token_urlsafe(32)
                session = Session(role=role, expires=time.monotonic() + self.ttl_s, name=f"{role}-{self._count}")
                self.sessions[token] = session
                return token, session
        return None

    def session(self, token: str | None) -> Session | None:
        if not token:
            return None
        session = self.sessions.get(token)
        if session is None:
            return None
        if time.monotonic() > session.expires:
            del self.sessions[token]
            return None
        return session

    def logout(self, token: str | None) -> None:
        if token:
            self.sessions.pop(token, None)


class LoginThrottled(Exception):
    """Too many login attempts from one address."""


def allowed_origins(scheme: str, host: str, port: int, extra: Iterable[str]) -> set[str]:
    """The page's own origins (loopback names, the listening host) and the configured ones."""
    hosts = {"127.0.0.1", "localhost", "[::1]"}
    if host not in ("0.0.0.0", "::", ""):
        hosts.add(host)
    return {f"{scheme}://{h}:{port}" for h in hosts} | {o.rstrip("/") for o in extra}


def origin_ok(origin: str | None, allowed: set[str]) -> bool:
    """A request without an Origin is not a browser's page (a browser sends one with every
    WebSocket upgrade); it still needs a session. One with an Origin must be allowed."""
    if origin is None:
        return True
    parts = urlsplit(origin)
    if not parts.scheme or not parts.netloc:
        return False
    return f"{parts.scheme}://{parts.netloc}" in allowed


def write_codes(path: Path, codes: dict[str, str], url: str) -> None:
    """The pairing codes for the person at the robot computer (mode 0600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump({**codes, "url": url}, f)
    os.chmod(path, 0o600)
