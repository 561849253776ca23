"""The bus options every command-line tool takes (``--robot``, ``--connect``), and the
:class:`BusConfig` they give (the environment's ``MOBIGRASP_*`` where they are not given)."""

from __future__ import annotations

import argparse

from common.bus.config import BusConfig


def bus_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", help="robot name (env MOBIGRASP_ROBOT, default mg1)")
    parser.add_argument("--connect", action="append", help="router endpoint (env MOBIGRASP_ZENOH_CONNECT)")


def bus_config(args: argparse.Namespace) -> BusConfig:
    return BusConfig.from_env(robot=args.robot, connect=tuple(args.connect) if args.connect else None)
