"""The router's CPU under the same traffic: plain TCP (the baseline), the secure bus (mutual TLS
and the ACL), and the secure bus with its denial log on (zenoh's verdict per message, read by the
router: the default), in the same run, alternating.

One client publishes a 200 B sample on ``arm/joint_state`` at ``--hz`` (as motion), another
subscribes (as vision); the router's CPU time comes from ``/proc/<pid>/stat``, in clock ticks, so a
ratio is null where the baseline read fewer than 20 of them. Every sample must arrive, or the run
says so. Usage: ``.venv/bin/python bench/router.py [--seconds 8] [--hz 500]
[--rounds 2]``; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common import security  # noqa: E402
from common.bus import keys  # noqa: E402
from tests.support.stack import Stack  # noqa: E402

ROBOT = "benchr"
MEASURABLE_TICKS = 20
VARIANTS = {"tcp": (False, "1"), "tls_acl": (True, "0"), "tls_acl_log": (True, "1")}


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def one(variant: str, seconds: float, hz: float, pki: Path) -> dict:
    import zenoh

    secure, acl_log = VARIANTS[variant]
    stack = Stack(Path(tempfile.mkdtemp(prefix="mg-bench-router-")), ROBOT, security=pki if secure else None)
    stack.env["MOBIGRASP_ROUTER_ACL_LOG"] = acl_log  # (the stack passes no MOBIGRASP_ variable of ours through)
    with stack:
        def config(identity: str):
            return (stack.config_as(identity) if secure else stack.bus_config).to_zenoh()

        publisher_session, subscriber_session = zenoh.open(config("motion")), zenoh.open(config("vision"))
        received = [0]
        key = keys.JOINT_STATE.key(ROBOT)
        subscriber_session.declare_subscriber(key, lambda _s: received.__setitem__(0, received[0] + 1))
        publisher = publisher_session.declare_publisher(key)
        time.sleep(1.0)
        assert stack.router is not None
        c0, t0, sent = cpu_s(stack.router.pid), time.monotonic(), 0
        while (now := time.monotonic()) - t0 < seconds:
            publisher.put(b"x" * 200)
            sent += 1
            time.sleep(max(0.0, t0 + sent / hz - now))
        elapsed = time.monotonic() - t0
        used = cpu_s(stack.router.pid) - c0
        time.sleep(0.5)
        publisher_session.close()
        subscriber_session.close()
    return {"variant": variant, "sent": sent, "received": received[0], "rate_hz": sent / elapsed,
            "router_cores": used / elapsed, "router_cpu_s": used}


def ratio(runs: list[dict], variant: str) -> float | None:
    """The variant's router CPU over plain TCP's, or None where TCP's was too small to read.

    /proc counts CPU in clock ticks (10 ms); a short run can leave the baseline at 0 or 1 tick, and a
    ratio over that is noise, not a measure."""
    def total(v: str) -> float:
        return sum(r["router_cpu_s"] for r in runs if r["variant"] == v)
    base = total("tcp")
    if base < MEASURABLE_TICKS / os.sysconf("SC_CLK_TCK"):
        return None
    return round(total(variant) / base, 2)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=8.0, help="traffic per run, s")
    parser.add_argument("--hz", type=float, default=500.0, help="samples a second")
    parser.add_argument("--rounds", type=int, default=2, help="runs of each variant, alternating")
    args = parser.parse_args()
    pki = Path(tempfile.mkdtemp(prefix="mg-bench-pki-")) / "s"
    security.init(pki, ROBOT)
    runs = []
    for r in range(args.rounds):
        for variant in VARIANTS:
            result = one(variant, args.seconds, args.hz, pki)
            print(f"bench/router: round {r}: {json.dumps(result)}", file=sys.stderr)
            runs.append(result)
    cores = {v: sum(r["router_cores"] for r in runs if r["variant"] == v) / args.rounds for v in VARIANTS}
    lost = {v: sum(r["sent"] - r["received"] for r in runs if r["variant"] == v) for v in VARIANTS}
    report = {
        "rate_hz": round(sum(r["rate_hz"] for r in runs) / len(runs), 1),
        "router_cores": {v: round(c, 4) for v, c in cores.items()},
        "router_us_per_sample": {v: round(c / args.hz * 1e6, 1) for v, c in cores.items()},
        "tls_acl_cpu_ratio": ratio(runs, "tls_acl"),
        "tls_acl_log_cpu_ratio": ratio(runs, "tls_acl_log"),
        "lost": lost, "rounds": args.rounds, "seconds": args.seconds,
    }
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
