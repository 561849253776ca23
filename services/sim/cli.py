"""``mobigrasp sim``: the MuJoCo twin, headless.

  mobigrasp sim [--set seed=N] [--record DIR]        run it (PNG snapshots to DIR)
  mobigrasp sim --export-scene FILE [--seed N]       the scene of a seed as one MJCF file
  mobigrasp sim --reset SEED [--base X,Y,YAW]        rebuild the running twin's world from a seed
"""

from __future__ import annotations

import argparse
import json

from common.bus.options import bus_config, bus_options


def main(argv: list[str]) -> int:
    if "--export-scene" in argv:
        return _export_scene(argv)
    if "--reset" in argv:
        return _reset_twin(argv)
    from common.runtime.main import run_service
    from services.sim.service import SimService

    return run_service(SimService, _record_option(argv))


def _reset_twin(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mobigrasp sim --reset")
    parser.add_argument("--reset", type=int, required=True, metavar="SEED", help="rebuild the running twin's world from this seed")
    parser.add_argument("--base", metavar="X,Y,YAW", help="the robot's start in the world (m, rad; the base's map starts there too)")
    bus_options(parser)
    args = parser.parse_args(argv)
    from services.sim.reset import main as reset_main

    base = None
    if args.base is not None:
        try:
            x, y, yaw = (float(v) for v in args.base.split(","))
        except ValueError:
            parser.error(f"--base {args.base!r} is not X,Y,YAW")
        base = (x, y, yaw)
    return reset_main(bus_config(args), args.reset, base)


def _export_scene(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mobigrasp sim --export-scene")
    parser.add_argument("--export-scene", required=True, metavar="FILE", help="write the scene's MJCF here")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variant", choices=("indoor", "outdoor"), default="indoor")
    args = parser.parse_args(argv)
    from services.sim.scene import export_scene

    print(export_scene(args.export_scene, args.seed, args.variant))
    return 0


def _record_option(argv: list[str]) -> list[str]:
    """``--record DIR`` is ``--set record_dir=DIR`` (PNG snapshots of the overview and wrist
    cameras, every ``record_period_s``)."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] == "--record" and i + 1 < len(argv):
            out += ["--set", f"record_dir={json.dumps(argv[i + 1])}"]
            i += 2
        elif argv[i].startswith("--record="):
            out += ["--set", f"record_dir={json.dumps(argv[i].split('=', 1)[1])}"]
            i += 1
        else:
            out.append(argv[i])
            i += 1
    return out
