"""The zenoh router, hosted from Python (zenohd is not on PyPI): every service connects to it.

Run it as ``mobigrasp router`` or ``python -m common.bus.router``. It listens on
``MOBIGRASP_ZENOH_LISTEN`` (default ``tcp/127.0.0.1:7447``), declares a liveliness token of its own
so ``mobigrasp status`` sees it, and stops cleanly on SIGINT/SIGTERM.

Port 0 (``--listen tcp/127.0.0.1:0``) binds a free port, chosen by the system while the router
binds it (no probe-and-release race): the router reads the locators it is bound to from its own
admin space (opened read-only for that) and prints them, ``router listening on tcp/127.0.0.1:PORT``
as its first line, which the test and benchmark launchers read.

On a secure bus (``MOBIGRASP_SECURITY_DIR``) it listens on TLS only, requires each client's
certificate from the folder's CA (mutual TLS) and enforces the access table
(``common/bus/access.py``) as zenoh's ``access_control``, ``default_permission: deny``. zenoh
reports a refused handshake and every denied message in its own log; the router reads that log
and writes each as one JSON line naming the identity (the certificate's common name), the message
and the key (``access denied``, ``connection refused``), the same denial at most once a second.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import socket
import sys
import threading
import time

from common.bus import keys
from common.bus.config import BusConfig
from common.errors import ConfigError
from common.logs import configure_logging

log = logging.getLogger("mobigrasp.router")


READY = "router listening on "
"""The first line the router prints, followed by its comma-separated locators."""


def _any_port(endpoints: tuple[str, ...]) -> bool:
    return any(e.split("#", 1)[0].rsplit(":", 1)[-1] == "0" for e in endpoints)


def open_router(config: BusConfig):
    """Open a zenoh session in router mode (blocking call; returns the session)."""
    import zenoh

    conf = config.model_copy(update={"mode": "router"}).to_zenoh()
    if _any_port(config.listen):  # the bound port is known to the router only: let it read its own admin space
        conf.insert_json5("adminspace", json.dumps({"enabled": True, "permissions": {"read": True, "write": False}}))
    return zenoh.open(conf)


def bound_locators(session, timeout_s: float = 5.0) -> list[str]:
    """The locators the router ``session`` listens on (``@/<zid>/router`` of its admin space)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(f"@/{session.zid()}/router", timeout=1.0):
            if reply.ok is not None:
                locators = json.loads(reply.ok.payload.to_string()).get("locators") or []
                if locators:
                    return [str(loc) for loc in locators]
        time.sleep(0.05)
    raise TimeoutError("the router's admin space gave no locators")


ZENOH_LOG_FILTER = "warn,zenoh::net::routing::interceptor=trace"
"""zenoh's log on a secure router: warnings (a refused TLS handshake is one), and the ACL's verdicts
(zenoh writes one per message at trace level: the reader below drops all but the denials)."""
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_VERDICT = re.compile(r"ThreadId\((?P<thread>\d+)\).*access_control: (?:Using cached result: )?(?P<zid>[0-9a-f]+)"
                      r"(?: on (?P<subject>\S+))? is unauthorized to (?P<operation>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)")
_DROPPED = re.compile(r"ThreadId\((?P<thread>\d+)\).*interceptor: Msg intercepted!")
_CN = re.compile(r"CertCommonName\((?P<cn>[^)]*)\)")
_TLS = re.compile(r"zenoh_link_tls\S*: (?P<reason>.+?)(?:\. Hint:.*)?$")


class ZenohLogReader:
    """zenoh's own log (Rust, on file descriptor 1) turned into the router's JSON lines.

    zenoh writes the ACL's verdict on every message it checks (cached or not), and a burst of
    verdicts on every kind of message for a key when a client declares something on it. A message
    it drops is followed, on the same thread, by ``Msg intercepted!``: only those denials are
    reported, once a second for the same identity, operation and key. The identity is the
    certificate's common name, learnt from the uncached verdicts (the cached ones name the session)."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._last: dict[tuple[str, ...], float] = {}
        self._pending: dict[str, dict[str, str]] = {}
        self._names: dict[str, str] = {}
        self.denied = 0
        self.refused = 0

    def line(self, raw: str) -> None:
        if "unauthorized" not in raw and "intercepted" not in raw and "WARN" not in raw and "ERROR" not in raw:
            return  # an allowed message's verdict: most lines, skipped without a regex
        text = _ANSI.sub("", raw).rstrip()
        if m := _VERDICT.search(text):
            if m["subject"] and (cn := _CN.search(m["subject"])):
                self._names[m["zid"]] = cn["cn"]
            self._pending[m["thread"]] = {"identity": self._names.get(m["zid"], f"session {m['zid']}"),
                                          "operation": m["operation"], "flow": m["flow"], "key": m["key"]}
        elif m := _DROPPED.search(text):
            fields = self._pending.pop(m["thread"], None)
            if fields is not None:
                self.denied += 1
                if self._due(("denied", *fields.values())):
                    log.warning("access denied", extra={**fields, "denied_total": self.denied})
        elif " WARN " in text or " ERROR " in text:
            if m := _TLS.search(text):
                self.refused += 1
                if self._due(("refused", m["reason"])):
                    log.warning("connection refused", extra={"reason": m["reason"], "link": "tls", "refused_total": self.refused})
            else:
                log.warning("zenoh", extra={"zenoh": text[-500:]})

    def _due(self, what: tuple[str, ...]) -> bool:
        now = time.monotonic()
        if now - self._last.get(what, -1e9) < self.period_s:
            return False
        self._last[what] = now
        return True


def capture_zenoh_log(reader: ZenohLogReader, acl_verdicts: bool = True) -> None:
    """Point file descriptor 1 (where zenoh's Rust log goes) into a pipe that ``reader`` reads on
    a thread; Python's own stdout (the ready line) keeps the original descriptor. Call before
    anything is printed."""
    import zenoh

    original = os.dup(1)
    read_fd, write_fd = os.pipe()
    os.dup2(write_fd, 1)
    os.close(write_fd)
    sys.stdout = os.fdopen(original, "w", buffering=1)

    def pump() -> None:
        with os.fdopen(read_fd, "r", errors="replace") as lines:
            for raw in lines:
                try:
                    reader.line(raw)
                except Exception:  # a log line must never take the router down
                    pass

    threading.Thread(target=pump, name="zenoh-log", daemon=True).start()
    zenoh.init_log_from_env_or(ZENOH_LOG_FILTER if acl_verdicts else "warn")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mobigrasp router", description=__doc__)
    parser.add_argument("--listen", action="append", help="endpoint to listen on (repeatable)")
    parser.add_argument("--log-format", default=os.environ.get("MOBIGRASP_LOG_FORMAT", "json"), choices=("json", "text"))
    args = parser.parse_args(argv)
    try:
        config = BusConfig.from_env(mode="router", listen=tuple(args.listen) if args.listen else None)
    except ConfigError as exc:
        print(f"mobigrasp router: {exc}", file=sys.stderr)
        return 2
    if config.secure:  # MOBIGRASP_ROUTER_ACL_LOG=0: refused connections only (zenoh's verdict per message costs CPU)
        capture_zenoh_log(ZenohLogReader(), acl_verdicts=os.environ.get("MOBIGRASP_ROUTER_ACL_LOG", "1") != "0")
    configure_logging("router", fmt=args.log_format)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    session = open_router(config)
    instance = f"{socket.gethostname()}-{os.getpid()}".replace(".", "-")[:64]
    token = session.liveliness().declare_token(keys.ALIVE.key(config.robot, service="router", instance=instance))
    listening = list(config.listen or ("tcp/127.0.0.1:7447",))
    if _any_port(config.listen):
        listening = bound_locators(session)
    log.info("router up", extra={"listen": ",".join(listening), "zid": str(session.zid()),
                                 "secure": config.secure, "security_dir": str(config.security_dir or "")})
    print(f"{READY}{','.join(listening)}", flush=True)
    stop.wait()
    token.undeclare()
    session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
