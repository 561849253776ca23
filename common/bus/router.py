"""The zenoh router, hosted from Python (zenohd is not on PyPI): every service connects to it.

Run it as ``mobigrasp router`` or ``python -m common.bus.router``. It listens on
``MOBIGRASP_ZENOH_LISTEN`` (default ``tcp/127.0.0.1:7447``), declares a liveliness token of its own
so ``mobigrasp status`` sees it, and stops cleanly on SIGINT/SIGTERM.

Port 0 (``--listen tcp/127.0.0.1:0``) binds a free port, chosen by the system while the router
binds it (no probe-and-release race): the router reads the locators it is bound to from its own
admin space (opened read-only for that) and prints them, ``router listening on tcp/127.0.0.1:PORT``
as its first line, which the test and benchmark launchers read.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import threading
import time

from common.bus import keys
from common.bus.config import BusConfig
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mobigrasp router", description=__doc__)
    parser.add_argument("--listen", action="append", help="endpoint to listen on (repeatable)")
    parser.add_argument("--log-format", default=os.environ.get("MOBIGRASP_LOG_FORMAT", "json"), choices=("json", "text"))
    args = parser.parse_args(argv)
    configure_logging("router", fmt=args.log_format)
    config = BusConfig.from_env(mode="router", listen=tuple(args.listen) if args.listen else None)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    session = open_router(config)
    instance = f"{socket.gethostname()}-{os.getpid()}".replace(".", "-")[:64]
    token = session.liveliness().declare_token(keys.ALIVE.key(config.robot, service="router", instance=instance))
    listening = list(config.listen or ("tcp/127.0.0.1:7447",))
    if _any_port(config.listen):
        listening = bound_locators(session)
    log.info("router up", extra={"listen": ",".join(listening), "zid": str(session.zid())})
    print(f"{READY}{','.join(listening)}", flush=True)
    stop.wait()
    token.undeclare()
    session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
