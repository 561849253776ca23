"""The zenoh router, hosted from Python (zenohd is not on PyPI): every service connects to it.

Run it as ``mobigrasp router`` or ``python -m common.bus.router``. It listens on
``MOBIGRASP_ZENOH_LISTEN`` (default ``tcp/127.0.0.1:7447``), declares a liveliness token of its own
so ``mobigrasp status`` sees it, and stops cleanly on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import threading

from common.bus import keys
from common.bus.config import BusConfig
from common.logs import configure_logging

log = logging.getLogger("mobigrasp.router")


def open_router(config: BusConfig):
    """Open a zenoh session in router mode (blocking call; returns the session)."""
    import zenoh

    return zenoh.open(config.model_copy(update={"mode": "router"}).to_zenoh())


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
    log.info("router up", extra={"listen": ",".join(config.listen or ("tcp/127.0.0.1:7447",)), "zid": str(session.zid())})
    print(f"router listening on {','.join(config.listen or ('tcp/127.0.0.1:7447',))}", flush=True)
    stop.wait()
    token.undeclare()
    session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
