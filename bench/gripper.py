"""The grip in the twin, over the twin's object set: each kind of object (at the middle of its
size, mass and friction ranges, plus the heaviest, least grippy can and the lightest, most
slippery egg) is grasped top-down, lifted 10 cm and held for a second, by the gripper's own code
(the emulated ODrive on a virtual CAN bus, the ``odrive`` driver, the control loop) on the
in-process grasp rig (``tests/support/gripper_rig.py``: the twin stepped in real time).

Per object: ``time_to_grip_ms`` (grip command to holding), ``contact_detect_ms`` (the pads'
first touch in the physics to the loop's ``contact``), ``current_error_pct`` (steady-state: the
mean current over the held second against the target), crushed (the twin's crush force exceeded)
and dropped (not 8 cm up after the lift). The profile is chosen by kind, as a grasp goal would:
eggs and cups fragile, balls and blocks normal, cans and cubes firm.

Baseline, in the same run: the same stack with one squeeze for everything (the firm profile's
1.5 A, what a gripper without force classes would use): ``crushed_ratio`` compares. Last line:
one JSON object. Usage: ``.venv/bin/python bench/gripper.py [--cases N]`` (the first N objects only).
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from tests.support.gripper_rig import GraspRig, GripperStack  # noqa: E402

PROFILE = {"egg": "fragile", "cup": "fragile", "ball": "normal", "block": "normal", "can": "firm", "cube": "firm"}
CASES = [(kind, {}) for kind in PROFILE] + [("can", {"mass_kg": 0.4, "friction": 0.6}), ("egg", {"mass_kg": 0.05, "friction": 0.5})]


async def trial(n: int, kind: str, overrides: dict, profile: str | None) -> dict:
    rig = GraspRig(kind, **overrides)
    async with rig, GripperStack(rig, f"bench-gripper-{n}") as g:
        await g.until(lambda s: not s.faults and g.loop.feedback.enabled, timeout_s=10)
        g.command("open")
        await g.until(lambda s: s.phase == "idle" and s.width_m > 0.08)
        await rig.descend()
        z0 = rig.object_height_m()
        rig.watch_touch = True
        t0 = time.monotonic()
        g.command("grip", **({"profile": profile} if profile else {"current_target_a": 1.5}))
        since = len(g.states)
        held = True
        try:
            holding = await g.until(lambda s: s.holding, timeout_s=6)
            time_to_grip_ms = (holding.stamp_ns / 1e9 - t0) * 1e3
        except TimeoutError:
            held, time_to_grip_ms = False, None
        contact = next((s for s in g.states[since:] if s.phase == "contact"), None)
        contact_ms = (contact.stamp_ns / 1e9 - rig.touched_at) * 1e3 if contact is not None and rig.touched_at else None
        await rig.move_arm(rig.lift)
        mark = len(g.states)
        await asyncio.sleep(1.0)
        window = [s for s in g.states[mark:] if s.holding]
        target = g.loop.grip.target_a
        error_pct = abs(np.mean([s.current_a for s in window]) - target) / target * 100 if window else None
        dropped = rig.object_height_m() - z0 < 0.08 or not held
        ticks = len(g.states) - since
        rate = ticks / (time.monotonic() - t0)
        return {"kind": kind, **overrides, "profile": profile or "one-force", "time_to_grip_ms": time_to_grip_ms, "contact_detect_ms": contact_ms,
                "current_error_pct": error_pct, "crushed": rig.crushed, "dropped": dropped, "peak_squeeze_n": rig.peak_squeeze_n,
                "crush_force_n": rig.obj.crush_force_n, "regrips": g.loop.grip.regrips, "state_hz": rate,
                "faults_seen": sorted({f for s in g.states[since:] for f in s.faults})}


async def main(cases: list) -> int:
    ours, baseline = [], []
    for n, (kind, overrides) in enumerate(cases):
        ours.append(await trial(n, kind, overrides, PROFILE[kind]))
        print(json.dumps(ours[-1]), flush=True)
    for n, (kind, overrides) in enumerate(cases):
        baseline.append(await trial(100 + n, kind, overrides, None))
        print(json.dumps(baseline[-1]), flush=True)

    def values(rows, key):
        return [r[key] for r in rows if r[key] is not None]

    errors = values(ours, "current_error_pct")
    report = {
        "objects": len(ours),
        "current_error_pct": round(float(np.median(errors)), 3), "current_error_pct_max": round(float(np.max(errors)), 3),
        "time_to_grip_ms": round(float(np.median(values(ours, "time_to_grip_ms"))), 1),
        "time_to_grip_ms_max": round(float(np.max(values(ours, "time_to_grip_ms"))), 1),
        "contact_detect_ms": round(float(np.median(values(ours, "contact_detect_ms"))), 1),
        "contact_detect_ms_max": round(float(np.max(values(ours, "contact_detect_ms"))), 1),
        "crushed": sum(r["crushed"] for r in ours), "dropped": sum(r["dropped"] for r in ours),
        "state_hz": round(float(np.median(values(ours, "state_hz"))), 1),
        "baseline_crushed": sum(r["crushed"] for r in baseline), "baseline_dropped": sum(r["dropped"] for r in baseline),
    }
    report["crushed_ratio"] = round(report["crushed"] / max(report["baseline_crushed"], 1), 3)
    report["current_error_ratio"] = round(report["current_error_pct_max"] / 5.0, 3)
    report["targets_met"] = {"current_error_pct<=5": report["current_error_pct_max"] <= 5.0, "crushed==0": report["crushed"] == 0,
                             "dropped==0": report["dropped"] == 0}
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", type=int, default=len(CASES), help=f"the first N of the {len(CASES)} objects (a smoke run)")
    sys.exit(asyncio.run(main(CASES[:parser.parse_args().cases])))
