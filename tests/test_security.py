"""The secure bus: certificates (``mobigrasp security``), mutual TLS and the router's ACL generated
from the access table (``common/bus/access.py``), on real router processes over loopback TLS."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common import security
from common.bus import Bus, BusConfig, BusConnectError, keys
from common.bus.access import (
    GPU_NODE,
    IDENTITIES,
    OPERATOR,
    REPLAY,
    SERVICE_IDENTITIES,
    TABLE,
    TOOLS,
    AccessDenied,
    _row_ops,
    allowed,
    grants,
    router_acl,
    service_of,
)
from common.errors import ConfigError
from common.runtime.supervisor import SERVICES
from common.schemas import ArmCommand, JointSetpoint, SafetyState
from common.schemas.codec import encode, encoding_of
from tests.support.stack import ROOT, Stack, recv_until

ROBOT = "sec1"


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("pki") / "security"
    security.init(folder, ROBOT, hosts=("robot.local",))
    return folder


@pytest.fixture(scope="module")
def router(pki, tmp_path_factory):
    """A secure router on a TLS port it binds itself (its log: ``stack.log_dir / router.log``)."""
    with Stack(tmp_path_factory.mktemp("router"), ROBOT, security=pki) as stack:  # entering it starts the router
        yield stack


# ---------------------------------------------------------------------------------- the table
def test_the_table_covers_every_key_once_and_every_service():
    patterns = [row.key.pattern for row in TABLE]
    assert len(patterns) == len(set(patterns)), "a key has two rows"
    assert sorted(patterns) == sorted(k.pattern for k in keys.all_keys()), "every declared key has its row"
    assert set(SERVICES) <= set(SERVICE_IDENTITIES)


def test_release_is_the_operators_only_and_stopping_is_everyones():
    release = keys.SAFETY_RELEASE.key(ROBOT)
    assert [i for i in IDENTITIES if allowed(i, "ask", release, ROBOT)] == [OPERATOR]
    assert all(allowed(i, "put", keys.ESTOP.key(ROBOT), ROBOT) for i in IDENTITIES)


def test_the_gpu_node_reads_frames_and_answers_segmentation_and_tracking_only():
    g = grants(ROBOT)[GPU_NODE]
    # as vision, and as the GPU box's supervisor that restarts it
    assert set(g["serve"]) == {keys.SEGMENT.key(ROBOT), *(keys.PROBE_QUERY.key(ROBOT, service=s) for s in ("vision", "supervisor"))}
    assert set(g["put"]) == {keys.TRACK.key(ROBOT), keys.ESTOP.key(ROBOT), keys.SUPERVISOR_EVENTS.key(ROBOT),
                             *(f"mg/{ROBOT}/health/{s}/*" for s in ("vision", "supervisor")),
                             *(keys.PROBE_PONG.key(ROBOT, service=s) for s in ("vision", "supervisor"))}
    assert g["ask"] == ()
    # what it reads: frames, and where the camera was for each (the arm's joints, the base's
    # odometry and its pose in the map: the tracker carries a target across the robot's own
    # motion), and the prompts it segments; beyond those only what every process reads (the
    # stop's state, the clock, health and liveliness, the probes about itself)
    own = {keys.CAMERA_RGBD, keys.JOINT_STATE, keys.ODOMETRY, keys.BASE_POSE, keys.OPERATOR_PROMPT}
    everyones = {keys.SAFETY_STATE, keys.SIM_CLOCK, keys.HEARTBEAT}
    assert {row.key for row in TABLE if isinstance(row.key, keys.Topic)
            and allowed(GPU_NODE, "subscribe", _wild(row.key.pattern, None, None), ROBOT)} == own | everyones
    probes = {keys.PROBE_PING.key(ROBOT, service=s) for s in ("vision", "supervisor")}  # its own only
    assert set(g["subscribe"]) == {_wild(k.pattern, None, None) for k in own | everyones} | probes, g["subscribe"]


def test_a_replay_never_commands_an_actuator_nor_releases():
    commands = [keys.ARM_COMMAND, keys.GRIPPER_COMMAND, keys.CMD_VEL, keys.SIM_ARM_COMMAND, keys.SIM_BASE_COMMAND, keys.SIM_GRIPPER_COMMAND]
    for topic in commands:
        assert not allowed(REPLAY, "put", topic.wildcard(ROBOT), ROBOT), topic.pattern
    for spec in (keys.SAFETY_RELEASE, keys.GRASP.goal_query, keys.NAVIGATE.goal_query):
        assert not allowed(REPLAY, "ask", spec.wildcard(ROBOT), ROBOT), spec.pattern


def test_each_sim_key_belongs_to_the_twin_and_its_one_user():
    """The twin on one side, one driver or tool on the other; its clock is everyone's (every
    process of a sim deployment runs on sim time)."""
    rows = [row for row in TABLE if "/sim/" in row.key.pattern]
    assert len(rows) == 13
    for row in rows:
        sides = [row.pub, row.sub] if isinstance(row.key, keys.Topic) else [row.ask, row.serve]
        if row.key is keys.SIM_CLOCK:
            assert sides == [("sim",), ("*",)]
            continue
        assert sorted(len(side) for side in sides) == [1, 1] and ("sim",) in sides, (row.key.pattern, sides)
        user = next(side[0] for side in sides if side != ("sim",))
        assert user in ("vision", "motion", "base", "gripper", TOOLS), (row.key.pattern, user)
    for identity in (OPERATOR, "console", GPU_NODE, REPLAY):  # none touches the twin's world
        for op in ("put", "ask"):
            assert not any("/sim/" in expr for expr in grants(ROBOT)[identity][op]), (identity, op)


def test_a_process_speaks_for_itself_only():
    assert allowed("vision", "put", keys.HEARTBEAT.key(ROBOT, service="vision", instance="a"), ROBOT)
    assert not allowed("vision", "put", keys.HEARTBEAT.key(ROBOT, service="motion", instance="a"), ROBOT)
    assert allowed(GPU_NODE, "token", keys.ALIVE.key(ROBOT, service="vision", instance="gpu"), ROBOT)
    assert not allowed(GPU_NODE, "token", keys.ALIVE.key(ROBOT, service="safety", instance="gpu"), ROBOT)


# ---------------------------------------------------------------------------------- certificates
def test_init_makes_private_keys_and_a_clean_check(pki):
    findings = security.check(pki, ROBOT)
    assert [f for f in findings if f.level != "ok"] == []
    for identity in (security.ROUTER, *IDENTITIES):
        assert security.key_path(pki, identity).stat().st_mode & 0o777 == 0o600
        assert security.cert_path(pki, identity).is_file()
    assert (pki / "ca.key").stat().st_mode & 0o777 == 0o600
    assert json.loads((pki / "zenoh" / "router.json5").read_text())["access_control"] == router_acl(ROBOT)
    with pytest.raises(ConfigError, match="--force"):
        security.init(pki, ROBOT)


def test_check_names_each_problem(pki, tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(pki, folder)
    other = tmp_path / "other"
    security.init(other, ROBOT)
    os.chmod(security.key_path(folder, "motion"), 0o644)
    shutil.copy(security.cert_path(other, "vision"), security.cert_path(folder, "vision"))  # another CA's
    shutil.copy(security.cert_path(folder, "base"), security.cert_path(folder, "gripper"))  # another identity's
    errors = {(f.what, f.detail.split(":")[0]) for f in security.check(folder, "other-robot") if f.level == "error"}
    assert ("identities/motion", "key.pem mode 644") in errors
    assert ("identities/vision", "not signed by this folder's CA (InvalidSignature)") in errors
    assert any(what == "identities/gripper" and "names ['base']" in detail for what, detail in errors)
    assert ("security.json", "made for robot 'sec1', not 'other-robot'") in errors
    # a client config that presents another identity's certificate (the copy's own configs rewritten first)
    security.write_configs(folder, security.Manifest.read(folder))
    assert not [f for f in security.check(folder) if f.what.startswith("zenoh/") and f.level != "ok"]
    tools = folder / "zenoh" / "tools.json5"
    conf = json.loads(tools.read_text())
    conf["transport"]["link"]["tls"] = security.client_tls(folder, OPERATOR)
    tools.write_text(json.dumps(conf))
    assert [f.what for f in security.check(folder) if f.what.startswith("zenoh/") and f.level == "error"] == ["zenoh/tools.json5"]
    later = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=security.LEAF_DAYS + 1)
    expired = [f.what for f in security.check(pki, ROBOT, now=later) if f.level == "error" and "expired" in f.detail]
    assert "identities/router" in expired and "identities/operator" in expired


def test_the_cli_inits_checks_and_exports(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "common.cli", "security", *a], cwd=ROOT, capture_output=True, text=True, timeout=120)  # noqa: E731
    made = run("init", "--robot", "cli1", "--host", "10.0.0.7", "--out", str(tmp_path / "s"))
    assert made.returncode == 0, made.stderr
    assert "10.0.0.7" in json.loads(made.stdout)["router_names"]
    checked = run("check", "--robot", "cli1", "--dir", str(tmp_path / "s"))
    assert checked.returncode == 0 and "error" not in checked.stdout, checked.stdout
    exported = run("export", "gpu-node", "--robot", "cli1", "--dir", str(tmp_path / "s"), "--out", str(tmp_path / "gpu"))
    assert exported.returncode == 0, exported.stderr
    assert sorted(p.name for p in (tmp_path / "gpu" / "identities").iterdir()) == ["gpu-node"]
    assert not (tmp_path / "gpu" / "ca.key").exists()
    assert run("init", "--robot", "cli1", "--out", str(tmp_path / "s")).returncode == 2  # there already


async def test_a_supervised_process_gets_its_own_certificate_only(pki, router):
    from common.runtime.supervisor import own_security_dir

    folder = Path(own_security_dir(pki, "motion"))
    assert folder == pki / security.PROCESSES / "motion"
    assert sorted(p.name for p in (folder / "identities").iterdir()) == ["motion"]
    assert not (folder / "ca.key").exists() and security.key_path(folder, "motion").stat().st_mode & 0o777 == 0o600
    assert [f for f in security.check(folder) if f.level == "error"] == []
    async with await Bus.open(BusConfig(robot=ROBOT, connect=(router.endpoint,), identity="motion", security_dir=folder)) as bus:
        assert "router" in [k.split("/")[3] for k in await bus.alive(keys.ALIVE.wildcard(ROBOT))]
    with pytest.raises(ConfigError, match="no bus identity"):
        own_security_dir(pki, None)
    with pytest.raises(ConfigError, match="has no certificate for 'vision'"):
        own_security_dir(folder, "vision")  # what it was handed holds its own identity only


# ---------------------------------------------------------------------------------- sessions
def _router_log(stack: Stack) -> list[dict]:
    lines = []
    for raw in (stack.log_dir / "router.log").read_text(errors="replace").splitlines():
        try:
            lines.append(json.loads(raw))
        except ValueError:
            pass
    return lines


def _wait_log(stack: Stack, predicate, timeout_s: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in _router_log(stack):
            if predicate(line):
                return line
        time.sleep(0.1)
    raise AssertionError(f"the router logged no such line; its log: {stack.log_dir / 'router.log'}")


async def test_no_certificate_or_another_cas_gets_no_session(router, pki, tmp_path):
    plain = BusConfig(robot=ROBOT, connect=(router.endpoint,), connect_timeout_s=1.0)  # TLS, but no client certificate
    with pytest.raises(BusConnectError):
        await Bus.open(plain)
    other = tmp_path / "other"
    security.init(other, ROBOT)
    with pytest.raises(BusConnectError, match="refused the certificate"):
        await Bus.open(BusConfig(robot=ROBOT, connect=(router.endpoint,), identity=OPERATOR, security_dir=other, connect_timeout_s=1.0))
    _wait_log(router, lambda line: line.get("msg") == "connection refused")
    # the router's side of mutual TLS: clients that trust the router (its CA) but present no
    # certificate, or one that another CA signed, are refused by the router itself
    trusting = {"root_ca_certificate": str(security.ca_path(pki).resolve()), "verify_name_on_connect": True}
    foreign = {**security.client_tls(other, OPERATOR), **trusting}
    for what, tls, reason in (("no certificate", trusting, "peer sent no certificates"),
                              ("another CA's certificate", foreign, "invalid peer certificate")):
        before = len(_router_log(router))
        await asyncio.sleep(1.1)  # the router reports the same refusal once a second
        with pytest.raises(BusConnectError):
            await Bus.open(BusConfig(robot=ROBOT, connect=(router.endpoint,), connect_timeout_s=1.0,
                                     zenoh_overrides={"transport/link/tls": tls}))
        deadline = time.monotonic() + 10
        while not (new := [x for x in _router_log(router)[before:] if x.get("msg") == "connection refused"]):
            assert time.monotonic() < deadline, f"the router did not log refusing a client with {what}"
            await asyncio.sleep(0.1)
        assert reason in new[0]["reason"], (what, new)  # zenoh's log names the reason, not the peer
    tcp = BusConfig(robot=ROBOT, connect=(f"tcp/127.0.0.1:{router.port}",), connect_timeout_s=1.0)
    with pytest.raises(BusConnectError):
        await Bus.open(tcp)
    with pytest.raises(ConfigError, match="TLS only"):
        BusConfig.from_env({}, robot=ROBOT, connect=(f"tcp/127.0.0.1:{router.port}",), identity=OPERATOR, security_dir=pki)
    async with await Bus.open(router.config_as(TOOLS)) as bus:  # and a valid one does
        alive = await bus.alive(keys.ALIVE.wildcard(ROBOT))
        assert [k.split("/")[3] for k in alive] == ["router"]


async def test_a_bus_refuses_locally_what_its_identity_may_not(router, caplog):
    async with await Bus.open(router.config_as(GPU_NODE)) as bus:
        with pytest.raises(AccessDenied, match="'gpu-node' may not put 'mg/sec1/motion/command'"):
            bus.publisher(keys.ARM_COMMAND)
        logged = [r for r in caplog.records if r.getMessage() == "access denied"]
        assert [(r.identity, r.op, r.key) for r in logged] == [(GPU_NODE, "put", "mg/sec1/motion/command")]
        with pytest.raises(AccessDenied, match="may not ask"):
            await bus.query(keys.SAFETY_RELEASE, _release_request())
        bus.publisher(keys.TRACK)  # its own row


def _release_request():
    from common.schemas import SafetyReleaseRequest

    return SafetyReleaseRequest(stamp_ns=time.time_ns(), requester="gpu", reason="test")


# ---------------------------------------------------------------------------------- the matrix
def _filled(pattern: str, part: str | None, identity: str | None, fill: str) -> str:
    """The pattern with every part ``fill`` (``x``: a concrete key, ``*``: a wildcard), ``part``
    the identity's own service name."""
    values = {name: fill for name in keys._fields(pattern)}
    if part is not None and identity is not None:
        values[part] = service_of(identity)[0]
    values["robot"] = ROBOT
    return pattern.format(**values)


def _concrete(pattern: str, part: str | None, identity: str | None) -> str:
    return _filled(pattern, part, identity, "x")


def _wild(pattern: str, part: str | None, identity: str | None) -> str:
    return _filled(pattern, part, identity, "*")


@pytest.mark.slow
def test_every_identity_can_do_its_rows_and_nothing_else(router):
    """One put per topic key and identity, one get per query key and identity, one token per
    identity, on raw zenoh sessions (no client-side check: the router alone decides). What arrives
    is what the access table allows, no more and no less."""
    import zenoh

    sessions = {i: zenoh.open(router.config_as(i).to_zenoh()) for i in IDENTITIES}
    try:
        topics: list[tuple[str, str | None, tuple]] = []  # (pattern, own part, own ops)
        queries: list[tuple[str, str | None, tuple]] = []
        for row in TABLE:
            for op, _who, pattern in _row_ops(row):
                entry = (pattern, row.own, row.own_ops)
                target = topics if op == "put" else queries if op == "ask" else None
                if target is not None and entry not in target:
                    target.append(entry)
        # subscribers: every identity on every topic (its own part bound where it may only hear its own)
        received: dict[str, set] = {i: set() for i in IDENTITIES}
        subs, expect = [], set()

        def keys_for(pattern, own) -> list[tuple[str, str | None]]:  # (concrete key, whose own key it is)
            if own is None:
                return [(_concrete(pattern, None, None), None)]
            return [(_concrete(pattern, own, i), i) for i in IDENTITIES] + [(_concrete(pattern, None, None), None)]

        for pattern, own, own_ops in topics:
            for reader in IDENTITIES:
                sub_expr = _wild(pattern, own if "subscribe" in own_ops else None, reader)
                subs.append(sessions[reader].declare_subscriber(
                    sub_expr, lambda s, r=reader: received[r].add((str(s.key_expr), s.payload.to_bytes().decode()))))
                reader_may = allowed(reader, "subscribe", sub_expr, ROBOT)
                for key, _ in keys_for(pattern, own):
                    for writer in IDENTITIES:
                        if writer != reader and reader_may and zenoh.KeyExpr(sub_expr).includes(zenoh.KeyExpr(key)) \
                                and allowed(writer, "put", key, ROBOT):
                            expect.add((reader, key, writer))
        servers = []
        for pattern, own, own_ops in queries:
            for server in IDENTITIES:
                expr = _wild(pattern, own if "serve" in own_ops else None, server)
                servers.append(sessions[server].declare_queryable(expr, lambda q, s=server: q.reply(q.key_expr, s.encode())))
        time.sleep(1.0)  # declarations reach the router (what arrives is polled for below, with a deadline)
        publishers = []  # declared, as the services' are (zenoh filters a publisher's writes by the subscribers it is told of)
        for pattern, own, _ in topics:
            for key, _ in keys_for(pattern, own):
                for writer in IDENTITIES:
                    publishers.append((writer, sessions[writer].declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)))
        time.sleep(1.0)
        for writer, publisher in publishers:
            publisher.put(writer.encode())
        answers: set = set()
        expect_answers: set = set()
        pending = []
        for pattern, own, own_ops in queries:
            for key, _ in keys_for(pattern, own):
                for asker in IDENTITIES:
                    pending.append((asker, key, sessions[asker].get(key, target=zenoh.QueryTarget.ALL, timeout=5.0,
                                                                    consolidation=zenoh.ConsolidationMode.NONE)))
                    for server in IDENTITIES:
                        expr = _wild(pattern, own if "serve" in own_ops else None, server)
                        if server != asker and allowed(asker, "ask", key, ROBOT) and allowed(server, "serve", expr, ROBOT) \
                                and zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)):
                            expect_answers.add((asker, key, server))
        for asker, key, replies in pending:
            for reply in replies:
                if reply.ok is not None:
                    server = reply.ok.payload.to_bytes().decode()
                    if server != asker:
                        answers.add((asker, key, server))
        got = {(r, k, w) for r, items in received.items() for k, w in items if w != r}
        deadline = time.monotonic() + 15.0
        while not expect <= got and time.monotonic() < deadline:
            time.sleep(0.2)
            got = {(r, k, w) for r, items in received.items() for k, w in items if w != r}
        time.sleep(0.5)  # and nothing more comes
        got = {(r, k, w) for r, items in received.items() for k, w in items if w != r}
        assert sorted(expect - got)[:10] == [], f"{len(expect - got)} allowed puts did not arrive"
        assert sorted(got - expect)[:10] == [], f"{len(got - expect)} puts arrived that the table denies"
        assert sorted(expect_answers - answers)[:10] == [], f"{len(expect_answers - answers)} allowed queries went unanswered"
        assert sorted(answers - expect_answers)[:10] == [], f"{len(answers - expect_answers)} queries answered that the table denies"
        assert len(expect) > 500 and len(expect_answers) > 50  # the matrix is not empty
        # liveliness: each identity declares its own token and one in another service's name
        tokens = []
        for i in IDENTITIES:
            tokens.append(sessions[i].liveliness().declare_token(keys.ALIVE.key(ROBOT, service=service_of(i)[0], instance="own")))
            tokens.append(sessions[i].liveliness().declare_token(keys.ALIVE.key(ROBOT, service="safety" if i != "safety" else "motion",
                                                                                 instance=f"forged-{i}")))
        time.sleep(1.0)
        seen = {str(r.ok.key_expr) for r in sessions[TOOLS].liveliness().get(keys.ALIVE.wildcard(ROBOT), timeout=3.0) if r.ok is not None}
        own = {keys.ALIVE.key(ROBOT, service=service_of(i)[0], instance="own") for i in IDENTITIES if i != TOOLS}
        assert own <= seen
        assert not [k for k in seen if "forged" in k and not k.endswith("forged-tools")], "a token in another's name went through"
        for t in tokens:
            t.undeclare()
        # and the router said what it denied, naming the identity and the key
        line = _wait_log(router, lambda line: line.get("msg") == "access denied" and line.get("identity") == GPU_NODE
                         and line.get("key") == keys.ARM_COMMAND.key(ROBOT))
        assert line["flow"] == "ingress"
    finally:
        for s in sessions.values():
            s.close()


# ---------------------------------------------------------------------------------- the arm
@pytest.mark.slow
async def test_a_gpu_node_cannot_move_the_arm_nor_release_the_stop(pki, tmp_path):
    """On the twin with safety and motion over mTLS and the ACL: the gpu-node identity's release
    request and arm command have no effect, an operator's and the tools' do."""
    import zenoh

    with Stack(tmp_path, ROBOT, security=pki) as stack:
        stack.service("sim")
        stack.start_safety(release=False)
        stack.service("motion")
        async with await Bus.open(stack.config_as(TOOLS), retry_until_s=10.0) as tools:
            states = tools.subscribe(keys.SAFETY_STATE, policy="latest")
            applied = tools.subscribe(keys.ARM_APPLIED, policy="fifo", depth=1024)
            joints = tools.subscribe(keys.JOINT_STATE, policy="latest")
            state: SafetyState = await recv_until(states, lambda s: s.engaged, timeout_s=60)
            await recv_until(joints, lambda s: True, timeout_s=60)
            gpu = zenoh.open(stack.config_as(GPU_NODE).to_zenoh())  # raw: only the router stands in its way
            try:
                request = _release_request().model_copy(update={"stamp_ns": state.stamp_ns})
                replies = list(gpu.get(keys.SAFETY_RELEASE.key(ROBOT), payload=encode(request), timeout=2.0,
                                       encoding=zenoh.Encoding(encoding_of(type(request)))))
                assert [r for r in replies if r.ok is not None] == []
                await asyncio.sleep(0.5)
                assert (await recv_until(states, lambda s: True)).engaged, "the gpu-node's release went through"
                from common.runtime.safety import request_release

                async with await Bus.open(stack.config_as(OPERATOR)) as operator:
                    answer = await request_release(operator, "test", "the operator starts work")
                assert answer.released, answer.reason
                await recv_until(states, lambda s: not s.engaged)

                def command(n: int) -> ArmCommand:
                    return ArmCommand(stamp_ns=time.time_ns(), command_id=f"c{n}", mode="joints",
                                      joint_target=(0.3, -0.2, 0.4, 0.0, 0.0), speed_scale=0.5, source="test")

                gpu.put(keys.ARM_COMMAND.key(ROBOT), encode(command(1)), encoding=zenoh.Encoding(encoding_of(ArmCommand)))
                with pytest.raises(TimeoutError):
                    await applied.recv(timeout_s=1.0)  # nothing moved
                await tools.publish(keys.ARM_COMMAND, command(2))
                sample: JointSetpoint = await applied.recv(timeout_s=10.0)  # the positive control: the arm moves for tools
                assert sample.sequence >= 1
                _wait_log(stack, lambda line: line.get("msg") == "access denied" and line.get("identity") == GPU_NODE
                          and line.get("key") == keys.SAFETY_RELEASE.key(ROBOT))
            finally:
                gpu.close()


def _issue(folder: Path, out: Path, common_name: str) -> Path:
    """A client certificate for ``common_name`` from ``folder``'s CA, as ``out``'s ``tools``
    identity (so a BusConfig loads it): the CA signed it, the ACL knows no such name."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    shutil.copytree(folder, out)
    ca_key = serialization.load_pem_private_key((folder / "ca.key").read_bytes(), password=None)
    ca = x509.load_pem_x509_certificate(security.ca_path(folder).read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))  # type: ignore[arg-type]
    security.cert_path(out, TOOLS).write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    security.key_path(out, TOOLS).write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                                serialization.NoEncryption()))
    return out


def test_a_certificate_the_table_does_not_name_gets_a_session_and_nothing_else(router, pki, tmp_path):
    """Deny by default (zenoh#1562 reported liveliness tokens leaking under deny-all): a client the
    CA signed but no row names may connect, and nothing it declares or sends reaches anyone, nor
    anything sent reach it; nobody reads the router's admin space."""
    import zenoh

    intruder_dir = _issue(pki, tmp_path / "intruder", "intruder")
    config = BusConfig(robot=ROBOT, connect=(router.endpoint,), identity=TOOLS, security_dir=intruder_dir)
    intruder = zenoh.open(config.to_zenoh())
    tools = zenoh.open(router.config_as(TOOLS).to_zenoh())
    safety = zenoh.open(router.config_as("safety").to_zenoh())
    operator = zenoh.open(router.config_as(OPERATOR).to_zenoh())
    try:
        heard, stops = [], []
        intruder.declare_subscriber(f"mg/{ROBOT}/**", lambda s: heard.append(s.payload.to_bytes()))
        safety.declare_subscriber(keys.ESTOP.key(ROBOT), lambda s: stops.append(s.payload.to_bytes()))
        token = intruder.liveliness().declare_token(keys.ALIVE.key(ROBOT, service="safety", instance="intruder"))
        intruder.declare_queryable(keys.SAFETY_RELEASE.key(ROBOT), lambda q: q.reply(q.key_expr, b"released"))
        time.sleep(1.0)
        pub = intruder.declare_publisher(keys.ESTOP.key(ROBOT))
        pub.put(b"forged")
        safety_state = safety.declare_publisher(keys.SAFETY_STATE.key(ROBOT))
        safety_state.put(b"state")
        answers = [r for r in operator.get(keys.SAFETY_RELEASE.key(ROBOT), timeout=2.0) if r.ok is not None]  # the operator may ask
        time.sleep(1.0)
        seen = [str(r.ok.key_expr) for r in tools.liveliness().get(keys.ALIVE.wildcard(ROBOT), timeout=2.0) if r.ok is not None]
        assert not [k for k in seen if "intruder" in k], "the intruder's token went through"
        assert stops == [] and answers == []
        assert b"state" not in heard, "the intruder heard the safety service"  # (its own puts it hears locally, as zenoh does)
        admin = [str(r.ok.key_expr) for r in tools.get("@/**", timeout=2.0) if r.ok is not None]
        others = [k for k in admin if not k.startswith(f"@/{tools.zid()}/")]  # a session answers about itself, locally
        assert others == [], "the router's admin space answered a client"
        token.undeclare()
    finally:
        for s in (intruder, tools, safety, operator):
            s.close()
