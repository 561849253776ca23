"""The bus options every command-line tool takes (``--robot``, ``--connect``, ``--identity``,
``--security``), and the :class:`BusConfig` they give (the environment's ``MOBIGRASP_*`` where
they are not given).

On a secure bus (``--security DIR`` or ``MOBIGRASP_SECURITY_DIR``) a tool joins as ``tools``
unless told otherwise; ``mobigrasp estop --release`` joins as ``operator``, the only identity the
safety service's release answers."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from common.bus.access import IDENTITIES, TOOLS
from common.bus.config import BusConfig


def bus_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", help="robot name (env MOBIGRASP_ROBOT, default mg1)")
    parser.add_argument("--connect", action="append", help="router endpoint (env MOBIGRASP_ZENOH_CONNECT)")
    parser.add_argument("--identity", choices=IDENTITIES, help="who to be on the bus (env MOBIGRASP_IDENTITY; secure default: tools)")
    parser.add_argument("--security", type=Path, metavar="DIR", help="certificates of mobigrasp security init (env MOBIGRASP_SECURITY_DIR)")


def bus_config(args: argparse.Namespace, identity: str = TOOLS) -> BusConfig:
    """The tool's bus configuration; ``identity`` is its identity on a secure bus when neither
    ``--identity`` nor ``MOBIGRASP_IDENTITY`` says otherwise."""
    security = getattr(args, "security", None)
    chosen = getattr(args, "identity", None)
    if chosen is None and (security is not None or os.environ.get("MOBIGRASP_SECURITY_DIR")) and not os.environ.get("MOBIGRASP_IDENTITY"):
        chosen = identity
    return BusConfig.from_env(robot=args.robot, connect=tuple(args.connect) if args.connect else None,
                              identity=chosen, security_dir=security)
