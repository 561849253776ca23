"""Who may do what on the bus: one table, next to the key declarations it grants.

Every process joins the bus as an **identity** (on a secure bus: the common name of its client
certificate). Each row of :data:`TABLE` names, for one declared key, the identities that may
publish and subscribe (a topic), ask and answer (a query), send and serve goals (an action), or
declare and watch tokens (liveliness). Everything else is denied.

The table is used three ways, so they cannot drift apart:
- the router's zenoh ``access_control`` block (``default_permission: deny``) is generated from it
  (:func:`router_acl`), and enforced by zenoh on every message of every client;
- each :class:`~common.bus.session.Bus` that knows its identity checks its own declarations and
  puts against it before they leave the process (:func:`check`), so a refused operation is a typed
  :class:`AccessDenied` naming the identity, the operation and the key, never a silent drop;
- ``docs/architecture.md``'s who-talks-to-whom is checked against it by a test.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from typing import Literal

from common.bus import keys
from common.errors import MobigraspError

SUPERVISOR = "supervisor"
SERVICE_IDENTITIES = ("sim", "safety", "vision", "motion", "base", "gripper", "voice", "console", SUPERVISOR)
"""One identity per service process (the supervisor's list of services, and the supervisor)."""
GPU_NODE = "gpu-node"
"""vision in its segment role on the GPU box: reads frames and prompts, answers segmentation, tracks."""
REPLAY = "replay"
"""A recording played back: publishes the sensor streams it recorded, never a command or a release."""
TOOLS = "tools"
"""The command-line tools (status, echo, grasp, navigate, ...): read everything, command, never release."""
OPERATOR = "operator"
"""A person at the robot: what ``tools`` may, and release the e-stop."""
IDENTITIES = (*SERVICE_IDENTITIES, GPU_NODE, REPLAY, TOOLS, OPERATOR)

EVERYONE = "*"
"""Every identity of the table (every authenticated client)."""

Op = Literal["put", "subscribe", "ask", "serve", "token", "watch"]
OPS: tuple[Op, ...] = ("put", "subscribe", "ask", "serve", "token", "watch")

SERVICE_OF: dict[str, tuple[str, ...]] = {GPU_NODE: ("vision", SUPERVISOR)}
"""The service names an identity's own keys may carry (``health/<service>/...``); default: the
identity's own name. The GPU box runs vision and the supervisor that restarts it, as ``gpu-node``."""


class AccessDenied(MobigraspError, PermissionError):
    """The bus's access table does not let this identity do this on this key."""

    def __init__(self, identity: str, op: str, keyexpr: str) -> None:
        super().__init__(f"identity {identity!r} may not {op} {keyexpr!r} (common/bus/access.py: TABLE)")
        self.identity, self.op, self.keyexpr = identity, op, keyexpr


Who = tuple[str, ...]


@dataclass(frozen=True)
class Row:
    """Access to one declared key. For a topic: ``pub``/``sub``; a query: ``ask``/``serve``; an
    action: ``ask`` (goals and cancels, and their feedback, status and result) / ``serve``; a
    liveliness key: ``pub`` (declare a token) / ``sub`` (watch). ``own`` names a key part that
    each identity may fill only with its own service name in the operations ``own_ops`` (by default
    what it says: ``health/{service}/...``): a process speaks for itself only."""

    key: keys.Topic | keys.Query | keys.Action | keys.Liveliness
    pub: Who = ()
    sub: Who = ()
    ask: Who = ()
    serve: Who = ()
    own: str | None = None
    own_ops: tuple[Op, ...] = ("put", "serve", "token")

    def __post_init__(self) -> None:
        used = {name for name in ("pub", "sub", "ask", "serve") if getattr(self, name)}
        allowed = {keys.Topic: {"pub", "sub"}, keys.Query: {"ask", "serve"}, keys.Action: {"ask", "serve"},
                   keys.Liveliness: {"pub", "sub"}}[type(self.key)]
        if used - allowed:
            raise ValueError(f"{self.key.pattern}: a {type(self.key).__name__} row has no {sorted(used - allowed)}")
        for who in (self.pub, self.sub, self.ask, self.serve):
            unknown = set(who) - set(IDENTITIES) - {EVERYONE}
            if unknown:
                raise ValueError(f"{self.key.pattern}: unknown identities {sorted(unknown)}")
        if self.own is not None and self.own not in self.key.parts:
            raise ValueError(f"{self.key.pattern} has no part {self.own!r}")


S, SA, V, MO, B, G, VO, C, SUP = SERVICE_IDENTITIES
PEOPLE = (TOOLS, OPERATOR)
COMMANDERS = (*PEOPLE, C, VO)
"""Who may command the robot's goals: the people's tools, the console (its operator role) and voice."""

TABLE: tuple[Row, ...] = (
    # vision
    Row(keys.CAMERA_RGBD, pub=(V, REPLAY), sub=(V, MO, VO, C, GPU_NODE, *PEOPLE)),
    Row(keys.SEGMENT, ask=(V, MO, VO, C, *PEOPLE), serve=(V, GPU_NODE)),
    Row(keys.TRACK, pub=(V, GPU_NODE, REPLAY), sub=(MO, B, VO, C, *PEOPLE)),
    # arm
    Row(keys.JOINT_STATE, pub=(MO, REPLAY), sub=(V, GPU_NODE, SA, C, *PEOPLE)),
    Row(keys.ARM_APPLIED, pub=(MO,), sub=PEOPLE),
    Row(keys.ARM_TRAJECTORY, pub=(MO,), sub=(C, *PEOPLE)),
    Row(keys.ARM_COMMAND, pub=COMMANDERS, sub=(MO,)),
    Row(keys.GRASP, ask=COMMANDERS, serve=(MO,)),
    # base
    Row(keys.ODOMETRY, pub=(B, REPLAY), sub=(V, GPU_NODE, SA, C, *PEOPLE)),
    Row(keys.LIDAR_SCAN, pub=(B, REPLAY), sub=(C, *PEOPLE)),
    Row(keys.CMD_VEL, pub=(C, *PEOPLE), sub=(B, SA)),
    Row(keys.BASE_POSE, pub=(B, REPLAY), sub=(V, GPU_NODE, MO, C, *PEOPLE)),
    Row(keys.BASE_MAP, ask=(C, *PEOPLE), serve=(B,)),
    Row(keys.BASE_LOCALIZE, ask=(S, *PEOPLE), serve=(B,)),
    Row(keys.NAVIGATE, ask=(MO, *COMMANDERS), serve=(B,)),
    # gripper
    Row(keys.GRIPPER_COMMAND, pub=(MO, *COMMANDERS), sub=(G,)),
    Row(keys.GRIPPER_STATE, pub=(G, REPLAY), sub=(MO, SA, C, *PEOPLE)),
    # voice and the operator
    Row(keys.VOICE_AUDIO, pub=(C, *PEOPLE), sub=(VO,)),
    Row(keys.VOICE_TRANSCRIPT, pub=(VO,), sub=(VO, C, *PEOPLE)),
    Row(keys.OPERATOR_PROMPT, pub=(MO, *COMMANDERS), sub=(V, GPU_NODE, VO, C, *PEOPLE)),
    # safety: anyone may stop the robot; only a person at it may release the stop
    Row(keys.ESTOP, pub=(EVERYONE,), sub=(SA, MO, B, G, C, *PEOPLE)),
    Row(keys.SAFETY_STATE, pub=(SA,), sub=(EVERYONE,)),
    Row(keys.SAFETY_RELEASE, ask=(OPERATOR,), serve=(SA,)),
    # health and the supervisor
    Row(keys.HEARTBEAT, pub=(EVERYONE,), sub=(EVERYONE,), own="service"),
    Row(keys.SUPERVISOR_EVENTS, pub=(SUP, GPU_NODE), sub=(C, *PEOPLE)),
    # the twin: each sim/ key to the twin and the one driver or tool that uses it
    Row(keys.SIM_CLOCK, pub=(S,), sub=(EVERYONE,)),
    Row(keys.SIM_CAMERA, pub=(S,), sub=(V,)),
    Row(keys.SIM_LIDAR, pub=(S,), sub=(B,)),
    Row(keys.SIM_ARM_STATE, pub=(S,), sub=(MO,)),
    Row(keys.SIM_ARM_COMMAND, pub=(MO,), sub=(S,)),
    Row(keys.SIM_BASE_ODOM, pub=(S,), sub=(B,)),
    Row(keys.SIM_BASE_COMMAND, pub=(B,), sub=(S,)),
    Row(keys.SIM_GRIPPER_STATE, pub=(S,), sub=(G,)),
    Row(keys.SIM_GRIPPER_COMMAND, pub=(G,), sub=(S,)),
    # the twin's truth and changes to its world: the tools (tests, benchmarks, mobigrasp sim); a person's
    # console does not reset the world (READ_ALL still lets the people read the truth)
    Row(keys.SIM_TRUTH, pub=(S,), sub=(TOOLS,)),
    Row(keys.SIM_PROP, ask=(TOOLS,), serve=(S,)),
    Row(keys.SIM_OBJECT_MOTION, ask=(TOOLS,), serve=(S,)),
    Row(keys.SIM_RESET, ask=(TOOLS,), serve=(S,)),
    # diagnostics: every process answers probes about itself; the tools send them
    Row(keys.PROBE_PING, pub=PEOPLE, sub=(EVERYONE,), own="service", own_ops=("subscribe",)),
    Row(keys.PROBE_PONG, pub=(EVERYONE,), sub=PEOPLE, own="service"),
    Row(keys.PROBE_QUERY, ask=PEOPLE, serve=(EVERYONE,), own="service"),
    Row(keys.ALIVE, pub=(EVERYONE,), sub=(EVERYONE,), own="service"),
)

READ_ALL = PEOPLE
"""Identities that may also subscribe to any key expression under ``mg/<robot>/`` (``mobigrasp echo
'mg/**'``, ``hz``, the zenoh CLI): introspection reads everything and commands by the rows above."""


def _expand(who: Who) -> tuple[str, ...]:
    return IDENTITIES if EVERYONE in who else who


def service_of(identity: str) -> tuple[str, ...]:
    return SERVICE_OF.get(identity, (identity,))


def _keyexpr(pattern: str, robot: str, bind: dict[str, str]) -> str:
    values = {name: bind.get(name, "*") for name in keys._fields(pattern)}
    values["robot"] = robot
    return pattern.format(**values)


def _row_ops(row: Row) -> Iterator[tuple[Op, Who, str]]:
    """(operation, who, pattern) for each key a row covers; an action covers five."""
    k = row.key
    if isinstance(k, keys.Action):
        for q in (k.goal_query, k.cancel_query):
            yield "ask", row.ask, q.pattern
            yield "serve", row.serve, q.pattern
        for t in (k.feedback_topic, k.status_topic, k.result_topic):
            yield "subscribe", row.ask, t.pattern
            yield "put", row.serve, t.pattern
    elif isinstance(k, keys.Query):
        yield "ask", row.ask, k.pattern
        yield "serve", row.serve, k.pattern
    elif isinstance(k, keys.Liveliness):
        yield "token", row.pub, k.pattern
        yield "watch", row.sub, k.pattern
    else:
        yield "put", row.pub, k.pattern
        yield "subscribe", row.sub, k.pattern


@cache
def grants(robot: str) -> dict[str, dict[Op, tuple[str, ...]]]:
    """Per identity, per operation, the key expressions it may use (for ``robot``)."""
    out: dict[str, dict[Op, list[str]]] = {i: {op: [] for op in OPS} for i in IDENTITIES}
    for row in TABLE:
        for op, who, pattern in _row_ops(row):
            for identity in _expand(who):
                binds = [{row.own: name} for name in service_of(identity)] if row.own and op in row.own_ops else [{}]
                for bind in binds:
                    expr = _keyexpr(pattern, robot, bind)
                    if expr not in out[identity][op]:
                        out[identity][op].append(expr)
    for identity in READ_ALL:
        out[identity]["subscribe"].append(f"{keys.ROOT}/{robot}/**")
        out[identity]["watch"].append(f"{keys.ROOT}/{robot}/**")
    return {i: {op: tuple(v) for op, v in ops.items()} for i, ops in out.items()}


def allowed(identity: str, op: Op, keyexpr: str, robot: str) -> bool:
    """May ``identity`` do ``op`` on ``keyexpr``: is it included in one of its grants?"""
    import zenoh

    if identity not in IDENTITIES:
        return False
    target = zenoh.KeyExpr(keyexpr)
    return any(zenoh.KeyExpr(g).includes(target) for g in grants(robot)[identity][op])


def check(identity: str | None, op: Op, keyexpr: str, robot: str) -> None:
    """Raise :class:`AccessDenied` unless ``identity`` may ``op`` ``keyexpr``; no identity: no check."""
    if identity is not None and not allowed(identity, op, keyexpr, robot):
        raise AccessDenied(identity, op, keyexpr)


# zenoh's ACL message kinds per operation and direction, as the router sees them: ``ingress``
# from the client that does it, ``egress`` toward it (what it is sent back).
_ZENOH: dict[Op, tuple[tuple[str, tuple[str, ...]], ...]] = {
    "put": (("ingress", ("put",)),),
    "subscribe": (("ingress", ("declare_subscriber",)), ("egress", ("put",))),
    "ask": (("ingress", ("query",)), ("egress", ("reply",))),
    "serve": (("ingress", ("declare_queryable", "reply")), ("egress", ("query",))),
    "token": (("ingress", ("liveliness_token",)),),
    "watch": (("ingress", ("declare_liveliness_subscriber", "liveliness_query")), ("egress", ("liveliness_token",))),
}


def router_acl(robot: str) -> dict:
    """The router's ``access_control`` block: deny by default, one allow rule per identity,
    operation and direction, the identity matched by its certificate's common name."""
    rules, policies = [], []
    for identity, ops in grants(robot).items():
        ids = []
        for op, exprs in ops.items():
            if not exprs:
                continue
            for flow, messages in _ZENOH[op]:
                rule_id = f"{identity}:{op}:{flow}"
                rules.append({"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
                              "key_exprs": list(exprs)})
                ids.append(rule_id)
        # that someone subscribes or answers somewhere (not what is said there) goes to every
        # client: a publisher or querier learns where its samples and queries are wanted (zenoh's
        # write filtering), whatever key expression the other side declared
        rule_id = f"{identity}:declarations:egress"
        rules.append({"id": rule_id, "permission": "allow", "flows": ["egress"], "messages": ["declare_subscriber", "declare_queryable"],
                      "key_exprs": [f"{keys.ROOT}/{robot}/**"]})
        ids.append(rule_id)
        policies.append({"id": f"{identity}", "rules": ids, "subjects": [f"cn:{identity}"]})
    subjects = [{"id": f"cn:{identity}", "cert_common_names": [identity]} for identity in IDENTITIES]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _names(who: Who) -> str:
    return "everyone" if EVERYONE in who else ", ".join(who) if who else "nobody"


def markdown_table() -> str:
    """``docs/architecture.md``'s table of keys: kind, key, message, and who may use it (this table)."""
    by_key = {row.key.pattern: row for row in TABLE}
    lines = ["| kind | key | message | may publish / ask -> may subscribe / answer |", "|---|---|---|---|"]
    for decl in keys.all_keys():
        row = by_key.get(decl.pattern)
        if isinstance(decl, keys.Action):
            kind, message = "action", f"`{decl.goal.schema_id()}` / `{decl.feedback.schema_id()}` / `{decl.result.schema_id()}`"
        elif isinstance(decl, keys.Query):
            kind, message = "query", f"`{decl.request.schema_id()}` -> `{decl.response.schema_id()}`"
        elif isinstance(decl, keys.Liveliness):
            kind, message = "liveliness", "(token)"
        elif isinstance(decl, keys.Topic):
            kind, message = "topic", f"`{decl.message.schema_id()}`"
        else:
            raise TypeError(f"{decl.pattern}: an unknown kind of key")
        if row is None:
            who = "nobody (no row)"
        elif isinstance(decl, keys.Query | keys.Action):
            who = f"{_names(row.ask)} -> {_names(row.serve)}"
        else:
            who = f"{_names(row.pub)} -> {_names(row.sub)}"
        if row is not None and row.own:
            who += f" (`{{{row.own}}}`: its own)"
        lines.append(f"| {kind} | `{decl.pattern}` | {message} | {who} |")
    return "\n".join(lines)
