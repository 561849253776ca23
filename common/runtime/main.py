"""Command-line entry of a service process: ``python -m services.<name>`` and ``mobigrasp run <name>``."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path

from common.bus import BusConfig, BusConnectError
from common.errors import ConfigError
from common.logs import configure_logging
from common.runtime.service import EXIT_BAD_SETTINGS, EXIT_NO_ROUTER, Service, serve
from common.runtime.settings import describe_settings, load_settings


def _event_loop_factory():
    try:
        import uvloop
    except ImportError:  # uvloop is optional (not on Windows): plain asyncio works, a bit slower
        return None
    return uvloop.new_event_loop


def run_service(service_cls: type[Service], argv: list[str] | None = None) -> int:
    """Parse the command line, load settings, run the service; returns the exit code."""
    parser = argparse.ArgumentParser(prog=f"mobigrasp run {service_cls.name}", description=(service_cls.__doc__ or "").strip())
    parser.add_argument("--config", type=Path, help="YAML settings file")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override one setting")
    parser.add_argument("--robot", help="robot name (env MOBIGRASP_ROBOT)")
    parser.add_argument("--connect", action="append", help="router endpoint (env MOBIGRASP_ZENOH_CONNECT)")
    parser.add_argument("--print-settings", action="store_true", help="show every setting and exit")
    args = parser.parse_args(argv)
    if args.print_settings:
        print(describe_settings(service_cls.settings_type))
        return 0
    try:
        settings = load_settings(service_cls.settings_type, service_cls.name, config_file=args.config, overrides=args.set)
        bus_config = BusConfig.from_env(robot=args.robot, connect=tuple(args.connect) if args.connect else None)
    except ConfigError as exc:
        print(f"{service_cls.name}: {exc}", file=sys.stderr)
        return EXIT_BAD_SETTINGS
    configure_logging(service_cls.name, settings.log_level, settings.log_format)
    try:
        return run_async(serve(service_cls, settings, bus_config))
    except BusConnectError as exc:
        logging.getLogger("mobigrasp.runtime").error(str(exc))
        return EXIT_NO_ROUTER


def run_async(coro) -> int:
    """``asyncio.run`` on uvloop where available (Python 3.11 has no ``loop_factory`` there)."""
    with asyncio.Runner(loop_factory=_event_loop_factory()) as runner:
        return runner.run(coro)
