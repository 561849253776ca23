"""The ``mobigrasp`` command: run services, the router and the supervisor; look at the bus.
Each service adds its own subcommands (``segment``, ``grasp``, ``map``...) through the
``mobigrasp.commands`` entry points in ``pyproject.toml``, and its service class through
``mobigrasp.services``: nothing here imports a service.

  mobigrasp run NAME [service options]    one service in the foreground (= python -m services.NAME)
  mobigrasp router [--listen EP]          the zenoh router
  mobigrasp sim [--set seed=N] [--record DIR]   the MuJoCo twin, headless (PNG snapshots to DIR)
  mobigrasp sim --export-scene FILE [--seed N]  the scene of a seed as one MJCF file
  mobigrasp sim --reset SEED [--base X,Y,YAW]  rebuild the running twin's world from a seed
  mobigrasp up [--services a,b] [--no-router]   router + services under the supervisor
  mobigrasp status [--json]               live services, their health and publish rates
  mobigrasp echo KEY [--count N] [--json] decoded samples (YAML by default)
  mobigrasp hz KEY [--duration S] [--json]      rates per key
  mobigrasp ping SERVICE [--count N]      round-trip time to a service (JSON)
  mobigrasp segment --click X,Y | --box X0,Y0,X1,Y1 | --text "..."   segment the live frame
  mobigrasp grasp --text "..." | --click X,Y | --box ...   pick it up (exit 0: held)
  mobigrasp calibrate hand-eye --twin [--write]   camera-to-flange transform from ChArUco views
  mobigrasp voice transcribe FILE.wav | say "..."   speech to a command (JSON) / speak to the robot
  mobigrasp estop [--release]             engage the e-stop, or ask the safety service to release it
  mobigrasp security init|check|export    the bus's CA and certificates (mutual TLS, the ACL's identities)
  mobigrasp keys                          every declared key and its schema
  mobigrasp schema export|check           the JSON Schema contract in common/schemas/contract/
  mobigrasp robot generate                the URDF and MJCF from common/robot/description.py
"""

from __future__ import annotations

import argparse
import json
import sys
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

from common.bus import BusConnectError
from common.bus.access import OPERATOR, SUPERVISOR, TOOLS
from common.bus.options import bus_config, bus_options
from common.errors import ConfigError
from common.runtime.supervisor import SERVICES

COMMANDS_GROUP = "mobigrasp.commands"
SERVICES_GROUP = "mobigrasp.services"


def registered(group: str) -> dict[str, EntryPoint]:
    """The entry points of ``group`` by name (the installed package's, from ``pyproject.toml``)."""
    return {ep.name: ep for ep in entry_points(group=group)}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["run"]:
        return _run(argv[1:])
    if argv[:1] == ["estop"]:
        return _estop(argv[1:])
    if argv[:1] == ["router"]:
        from common.bus.router import main as router_main

        return router_main(argv[1:])
    if argv[:1] == ["security"]:
        from common.security import main as security_main

        return security_main(argv[1:])
    commands = registered(COMMANDS_GROUP)
    if argv[:1] and argv[0] in commands:  # a service's own tool, in that service's package
        return commands[argv[0]].load()(argv[1:])
    parser = argparse.ArgumentParser(prog="mobigrasp", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("run", help="run one service (mobigrasp run NAME --help)")
    sub.add_parser("router", help="run the zenoh router")
    sub.add_parser("estop", help="engage the e-stop, or --release it")
    sub.add_parser("security", help="the bus's certificates: init, check, export")
    for name, ep in sorted(commands.items()):
        sub.add_parser(name, help=f"{ep.module.split('.')[1]}'s tool (mobigrasp {name} --help)")

    up = sub.add_parser("up", help="router + services under the supervisor")
    bus_options(up)
    up.add_argument("--services", help=f"comma-separated subset of {','.join(SERVICES)}")
    up.add_argument("--no-router", action="store_true", help="connect to an existing router instead")
    up.add_argument("--listen", action="append", help="router listen endpoint (default: the connect endpoint)")
    up.add_argument("--config", type=Path, help="supervisor settings YAML")
    up.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")

    status = sub.add_parser("status", help="live services and their health")
    bus_options(status)
    status.add_argument("--json", action="store_true")
    status.add_argument("--wait", type=float, default=1.5, help="listen for heartbeats this long, s")

    echo = sub.add_parser("echo", help="print decoded samples of a key")
    bus_options(echo)
    echo.add_argument("key", help="key expression; 'arm/joint_state' means mg/<robot>/arm/joint_state")
    echo.add_argument("--count", type=int)
    echo.add_argument("--json", action="store_true", help="one JSON object per line instead of YAML")
    echo.add_argument("--timeout", type=float, help="give up when nothing arrives for this long, s")

    hz = sub.add_parser("hz", help="measure the rate of a key")
    bus_options(hz)
    hz.add_argument("key")
    hz.add_argument("--duration", type=float, help="stop after this long, s")
    hz.add_argument("--json", action="store_true", help="print one JSON object at the end")

    ping = sub.add_parser("ping", help="round-trip time to a service")
    bus_options(ping)
    ping.add_argument("service")
    ping.add_argument("--count", type=int, default=20)
    ping.add_argument("--size", type=int, default=64, help="probe payload, bytes")
    ping.add_argument("--timeout", type=float, default=1.0, help="per probe, s")

    robot = sub.add_parser("robot", help="the robot description")
    robot.add_argument("action", choices=("generate",), help="rewrite the URDF and MJCF in common/robot/generated/")

    keys_cmd = sub.add_parser("keys", help="every declared key")
    keys_cmd.add_argument("--markdown", action="store_true", help="docs/architecture.md's table: keys, messages, who may use them")
    schema = sub.add_parser("schema", help="the message contract")
    schema.add_argument("action", choices=("export", "check"))

    args = parser.parse_args(argv)
    try:
        return _dispatch(args)
    except (ConfigError, BusConnectError) as exc:
        print(f"mobigrasp {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _dispatch(args: argparse.Namespace) -> int:
    from common import introspect

    if args.command == "keys":
        if args.markdown:
            from common.bus.access import markdown_table

            print(markdown_table())
        else:
            introspect.print_keys()
        return 0
    if args.command == "robot":
        from common.robot import write_generated

        for path in write_generated():
            print(path)
        return 0
    if args.command == "schema":
        from common.schemas import contract

        if args.action == "export":
            for path in contract.export():
                print(path)
            return 0
        problems = contract.check_contracts(contract.CONTRACT_DIR)
        for line in problems:
            print(line)
        return 1 if problems else 0
    if args.command == "status":
        rows = introspect.run(introspect.collect_status(bus_config(args), args.wait))
        if args.json:
            print(json.dumps(rows))
        else:
            introspect.print_status(rows)
        return 0 if rows else 1
    if args.command == "echo":
        return introspect.run(introspect.echo(bus_config(args), args.key, count=args.count,
                                              fmt="json" if args.json else "yaml", timeout_s=args.timeout))
    if args.command == "hz":
        return introspect.run(introspect.hz(bus_config(args), args.key, duration_s=args.duration, as_json=args.json))
    if args.command == "ping":
        report = introspect.run(introspect.ping(bus_config(args), args.service, count=args.count, size_b=args.size, timeout_s=args.timeout))
        print(json.dumps(report))
        return 0 if report["lost"] < args.count else 1
    if args.command == "up":
        return _up(args)
    raise AssertionError(args.command)  # argparse only lets known commands through


def _up(args: argparse.Namespace) -> int:
    from common.logs import configure_logging
    from common.runtime.main import run_async
    from common.runtime.settings import load_settings
    from common.runtime.supervisor import SupervisorSettings, run_up

    overrides = list(args.set)
    if args.services:
        names = [n.strip() for n in args.services.split(",") if n.strip()]
        overrides.append(f"services={json.dumps(names)}")
    settings = load_settings(SupervisorSettings, "supervisor", config_file=args.config, overrides=overrides)
    configure_logging("supervisor", settings.log_level, settings.log_format)
    config = bus_config(args, identity=SUPERVISOR)
    return run_async(run_up(settings, config, with_router=not args.no_router, listen=tuple(args.listen or ())))


def _run(argv: list[str]) -> int:
    services = registered(SERVICES_GROUP)
    if not argv or argv[0] not in services:
        print(f"usage: mobigrasp run {{{','.join(n for n in SERVICES if n in services)}}} [options]", file=sys.stderr)
        return 2
    from common.runtime.main import run_service

    return run_service(services[argv[0]].load(), argv[1:])




def _estop(argv: list[str]) -> int:
    """Engage the e-stop (every actuator halts), or ask the safety service to release it: the only
    release there is, refused while anything still moves."""
    import asyncio
    import getpass

    from common.bus import Bus, keys
    from common.bus.errors import BusError
    from common.runtime.clock import bus_clock
    from common.runtime.safety import request_release
    from common.schemas import EStop
    from common.schemas.types import SHORT_TEXT_MAX, clip

    parser = argparse.ArgumentParser(prog="mobigrasp estop", description=_estop.__doc__)
    parser.add_argument("--release", action="store_true", help="ask the safety service to release the e-stop")
    parser.add_argument("--reason", default="", help="why, for the logs")
    parser.add_argument("--wait", type=float, default=5.0, metavar="S", help="with --release: wait this long for the safety service, s")
    bus_options(parser)
    args = parser.parse_args(argv)
    who = clip(f"cli:{getpass.getuser()}", SHORT_TEXT_MAX)

    async def send() -> dict:
        async with await Bus.open(bus_config(args, identity=OPERATOR if args.release else TOOLS), retry_until_s=10.0) as bus:
            if args.release:
                answer = await request_release(bus, who, clip(args.reason or "released from the command line"), args.wait)
                return {"estop": "released" if answer.released else "engaged", "released": answer.released, "reason": answer.reason,
                        "by": answer.state.by}
            clock = await bus_clock(bus)  # stamped on the clock the services check it against
            await bus.publish(keys.ESTOP, EStop(stamp_ns=clock.now_ns(), engaged=True, source=who, reason=clip(args.reason)))
            await asyncio.sleep(0.2)
            return {"estop": "engaged"}

    try:
        out = asyncio.run(send())
    except (BusError, BusConnectError, TimeoutError) as exc:
        print(f"mobigrasp estop: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(out))
    return 0 if out["estop"] == ("released" if args.release else "engaged") else 1


if __name__ == "__main__":
    sys.exit(main())
