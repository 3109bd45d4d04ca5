"""Zenoh's own authentication and access control, with the shipped examples/security configs.

Real sessions on loopback (multicast scouting off), no mocks. Every config is a shipped file
loaded by zenoh, with only its endpoint and dictionary path changed (docs/security.md).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import socket
import threading
import time
from pathlib import Path

import pytest
import zenoh
from coalition_agent import FleetAgent, client_config
from support.fleet import ARRIVAL_QUIET_S, FLEET, LIBRARY, TASKS, free_port, wait

from coalition_fleet.console.server import Console
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.logs import reading as logs
from coalition_fleet.logs.recorder import Recorder
from coalition_fleet.protocol import Keys

ROOT = Path(__file__).resolve().parents[1]
HERE = ROOT / "examples" / "security"
K = Keys("robotarium")
SPECIES = {sp.name: sp for _, sp in FLEET.agents()}
QUIET_S = 0.5  # how long a message that should not arrive is waited for, after one that did


def configure(tmp_path: Path, name: str, port: int, changes: dict | None = None) -> Path:
    """The shipped `name` as zenoh reads it, on `port`, written to tmp_path."""
    c = zenoh.Config.from_file(str(HERE / name))
    endpoints = json.dumps([f"tcp/127.0.0.1:{port}"])
    if c.get_json("mode") == '"router"':
        c.insert_json5("listen/endpoints", endpoints)
        c.insert_json5("transport/auth/usrpwd/dictionary_file",
                       json.dumps(str(HERE / "credentials.txt")))
    else:
        c.insert_json5("connect/endpoints", endpoints)
    for path, value in (changes or {}).items():
        c.insert_json5(path, json.dumps(value))
    out = tmp_path / f"{port}-{name}"
    out.write_text(str(c))
    return out


class Bus:
    """A router with the shipped router.json5 on a free port, and clients of it."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp, self.port = tmp_path, free_port()
        self.sessions: list[zenoh.Session] = []

    def router(self, changes: dict | None = None) -> zenoh.Session:
        return self._open(configure(self.tmp, "router.json5", self.port, changes))

    def config(self, name: str, changes: dict | None = None) -> zenoh.Config:
        return zenoh.Config.from_file(str(configure(self.tmp, name, self.port, changes)))

    def client(self, name: str, changes: dict | None = None) -> zenoh.Session:
        return self._open(configure(self.tmp, name, self.port, changes))

    def _open(self, path: Path) -> zenoh.Session:
        s = zenoh.open(zenoh.Config.from_file(str(path)))
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in reversed(self.sessions):
            s.close()


@pytest.fixture
def bus(tmp_path):
    b = Bus(tmp_path)
    yield b
    b.close()


class Heard:
    """(key, payload) pairs a subscriber received."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> set[bytes]:
        with self._lock:
            return {p for _, p in self.items}


def generate(*argv: str) -> int:
    """examples/security/make_security.py, in this process."""
    spec = importlib.util.spec_from_file_location("make_security", HERE / "make_security.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    return gen.main(list(argv))


# ---------------------------------------------------------------------- the shipped files
def test_the_shipped_configs_are_what_the_generator_makes(tmp_path):
    assert generate("--fleet", "robotarium", "--agents", "alpha", "beta", "--example",
                    "--out", str(tmp_path)) == 0
    made = sorted(p.name for p in tmp_path.iterdir())
    assert made == sorted(p.name for p in HERE.iterdir()
                          if p.suffix in (".json5", ".txt"))
    for name in made:
        assert (tmp_path / name).read_text() == (HERE / name).read_text(), name
        if name.endswith(".json5"):
            zenoh.Config.from_file(str(HERE / name))  # zenoh reads every one as shipped
    acl = json.loads(str(zenoh.Config.from_file(str(HERE / "router.json5"))))["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"


def test_adding_a_robot_keeps_the_others_passwords(tmp_path):
    out = tmp_path / "fleet"
    assert generate("--fleet-file", str(ROOT / "agents" / "fleets" / "robotarium.toml"),
                    "--out", str(out)) == 0
    before = dict(line.split(":", 1) for line in (out / "credentials.txt").read_text().split())
    assert len(before) == 3 + 13 and len(set(before.values())) == len(before)
    assert generate("--fleet-file", str(ROOT / "agents" / "fleets" / "robotarium.toml"),
                    "--agents", "spare-1", "--out", str(out)) == 0
    after = dict(line.split(":", 1) for line in (out / "credentials.txt").read_text().split())
    assert {u: after[u] for u in before} == before and len(after["spare-1"]) >= 32
    assert all((p.stat().st_mode & 0o077) == 0 for p in out.iterdir())  # secrets: owner only
    zenoh.Config.from_file(str(out / "router.json5"))
    with pytest.raises(SystemExit):
        generate("--fleet", "robotarium", "--agents", "a:b", "--out", str(out))  # ':' splits


# ---------------------------------------------------------------------- (a) authentication
@pytest.mark.parametrize("who", ["no credentials", "wrong password", "unknown user",
                                 "another user's password"])
def test_a_session_without_valid_credentials_is_refused(bus, who):
    bus.router()
    changes = {"no credentials": {"transport/auth/usrpwd": {}},
               "wrong password": {"transport/auth/usrpwd/password": "guess"},
               "unknown user": {"transport/auth/usrpwd/user": "gamma"},
               "another user's password": {"transport/auth/usrpwd/password":
                                           "beta-example-password"}}[who]
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        bus.client("agent-alpha.json5", changes)
    bus.client("agent-alpha.json5")  # the control: the right password opens


@pytest.mark.slow
def test_a_peer_without_credentials_never_gets_a_session_to_the_router(bus):
    router = bus.router()
    heard = Heard()
    router.declare_subscriber(f"{K.base}/**", heard)
    peer = bus.client("agent-alpha.json5", {"mode": "peer", "transport/auth/usrpwd": {},
                                            "connect/timeout_ms": 0,
                                            "connect/exit_on_failure": False})
    time.sleep(QUIET_S)
    peer.put(K.agent("alpha", "advertisement"), b"from a peer without credentials")
    time.sleep(QUIET_S)
    assert list(peer.info.routers_zid()) == [] and list(peer.info.peers_zid()) == []
    assert heard.items == []
    # the control: the same subscriber hears the same put from a session with credentials
    alpha = bus.client("agent-alpha.json5")
    alpha.put(K.agent("alpha", "advertisement"), b"from alpha, logged in")
    assert wait(lambda: heard.payloads() == {b"from alpha, logged in"})


def test_an_empty_dictionary_turns_authentication_off_but_the_acl_still_denies(bus, tmp_path):
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    router = zenoh.open(zenoh.Config.from_file(str(configure(
        tmp_path, "router.json5", bus.port, {"transport/auth/usrpwd": {
            "dictionary_file": str(empty)}}))))
    bus.sessions.append(router)
    heard = Heard()
    router.declare_subscriber(f"{K.base}/**", heard)
    anyone = bus.client("agent-alpha.json5", {"transport/auth/usrpwd": {}})  # zenoh lets it in
    assert list(anyone.info.routers_zid()) == [router.zid()]
    anyone.put(K.agent("alpha", "advertisement"), b"unauthenticated")
    time.sleep(QUIET_S)
    assert heard.items == []  # no user name, no subject: default deny
    # the control: the subscriber hears the router's own session (trusted, no ACL), and a
    # router whose dictionary holds alpha lets alpha's same put through
    router.put(K.agent("alpha", "advertisement"), b"the router's own")
    assert wait(lambda: heard.payloads() == {b"the router's own"})
    port = free_port()
    checked = zenoh.open(zenoh.Config.from_file(str(configure(tmp_path, "router.json5", port))))
    bus.sessions.append(checked)
    heard_checked = Heard()
    checked.declare_subscriber(f"{K.base}/**", heard_checked)
    alpha = zenoh.open(zenoh.Config.from_file(str(configure(tmp_path, "agent-alpha.json5",
                                                            port))))
    bus.sessions.append(alpha)
    alpha.put(K.agent("alpha", "advertisement"), b"authenticated")
    assert wait(lambda: heard_checked.payloads() == {b"authenticated"})


# ---------------------------------------------------------------------- (b) agents' keys
def test_an_agent_may_say_only_its_own_advertisement_ack_status_and_liveliness(bus):
    # the coordinator's embedded router (its own session is trusted), without the rate limit
    # on advertisements, so that every forged message below meets the access control
    router = bus.router({"downsampling": []})
    heard, everything, alive = Heard(), Heard(), []
    for leaf in ("advertisement", "ack", "status"):  # what the coordinator subscribes to
        router.declare_subscriber(K.agents(leaf), heard)
    router.declare_subscriber(f"{K.base}/**", everything)
    router.liveliness().declare_subscriber(
        f"{K.base}/**", lambda s: alive.append((str(s.key_expr), s.kind)), history=True)
    alpha = bus.client("agent-alpha.json5")
    beta = bus.client("agent-beta.json5")
    alpha_hears = Heard()
    alpha.declare_subscriber(K.agent("alpha", "assignment"), alpha_hears)
    alpha.declare_subscriber(f"{K.base}/**", alpha_hears)  # denied: hears its own key only
    tokens = [alpha.liveliness().declare_token(K.agent(a, "alive")) for a in ("alpha", "beta")]
    tokens += [alpha.liveliness().declare_token(K.coordinator("alive")),
               alpha.liveliness().declare_token(K.coordinator("candidate/0-0-0"))]
    # declared publishers, as FleetAgent's: they send once told of the coordinator's
    # subscribers, so this also checks the router tells them
    pubs = {(a, leaf): s.declare_publisher(K.agent(a, leaf))
            for a, s in (("alpha", alpha), ("beta", beta))
            for leaf in ("advertisement", "ack", "status")}
    time.sleep(0.3)
    forged = {K.agent(a, leaf) for a, leaf in (
        ("beta", "advertisement"), ("beta", "ack"), ("beta", "status"), ("alpha", "assignment"),
        ("beta", "assignment"), ("alpha", "mission"))}
    forged |= {f"{K.base}/{leaf}" for leaf in (
        "plan", "tasks", "task/move_debris/coalition", "operator/demonstration",
        "coordinator/status", "agent/*/*/advertisement", "agent/**", "**")}
    forged.add(K.agent("alpha", "*"))
    for key in forged:
        alpha.put(key, f"alpha forged {key}".encode())
    alpha.declare_publisher(K.agent("beta", "advertisement")).put(b"alpha forged by publisher")
    for (a, leaf), pub in pubs.items():
        pub.put(f"{a} {leaf}".encode())
    own = {f"{a} {leaf}".encode() for a, leaf in pubs}
    assert wait(lambda: heard.payloads() == own)
    # the coordinator speaks: alpha hears its own assignment, nobody else's, no plan
    for a in ("alpha", "beta"):
        router.put(K.agent(a, "assignment"), f"assignment for {a}".encode())
    router.put(K.plan, b"the plan")
    assert wait(lambda: b"assignment for alpha" in {p for k, p in alpha_hears.items
                                                   if k == K.agent("alpha", "assignment")})
    time.sleep(QUIET_S)
    assert heard.payloads() == own
    assert everything.payloads() == own | {b"assignment for alpha", b"assignment for beta",
                                           b"the plan"}  # the router's own, heard locally
    assert {k for k, p in alpha_hears.items if not p.startswith(b"alpha ")} == \
        {K.agent("alpha", "assignment")}
    assert b"assignment for beta" not in alpha_hears.payloads()
    assert b"the plan" not in alpha_hears.payloads()
    assert [k for k, kind in alive if kind == zenoh.SampleKind.PUT] == [K.agent("alpha", "alive")]
    del tokens


@pytest.mark.slow
def test_the_router_drops_an_agents_flood_and_oversized_messages_not_the_others(bus):
    router = bus.router()
    heard = Heard()
    for leaf in ("advertisement", "status"):
        router.declare_subscriber(K.agents(leaf), heard)
    alpha = bus.client("agent-alpha.json5")
    beta = bus.client("agent-beta.json5")
    time.sleep(0.2)
    sent = 0

    def flood():
        nonlocal sent
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            alpha.put(K.agent("alpha", "advertisement"), b"alpha %d" % sent)
            sent += 1

    flooding = threading.Thread(target=flood)
    flooding.start()
    for i in range(5):  # beta advertises at 5 Hz throughout alpha's flood
        beta.put(K.agent("beta", "advertisement"), b"beta %d" % i)
        time.sleep(0.2)
    flooding.join()
    for n in (65536, 65537):  # MAX_PAYLOAD, the coordinator's bound, and one byte more
        beta.put(K.agent("beta", "status"), b"x" * n)
    time.sleep(QUIET_S)
    alphas = sum(p.startswith(b"alpha") for p in heard.payloads())
    assert sent > 1000 and 5 <= alphas <= 12  # 10 a second reach the coordinator
    assert {p for p in heard.payloads() if p.startswith(b"beta")} == {
        b"beta %d" % i for i in range(5)}
    assert sorted(len(p) for p in heard.payloads() if p.startswith(b"x")) == [65536]


def test_idle_connections_lock_newcomers_out_but_not_sessions_already_open(bus):
    router = bus.router()
    heard = Heard()
    router.declare_subscriber(K.agents("status"), heard)
    beta = bus.client("agent-beta.json5")
    idle = [socket.create_connection(("127.0.0.1", bus.port)) for _ in range(100)]
    try:
        time.sleep(0.2)  # transport/unicast/accept_pending: 100 unfinished handshakes at most
        with pytest.raises(zenoh.ZError):
            bus.client("agent-alpha.json5")
        beta.put(K.agent("beta", "status"), b"beta still heard")
        assert wait(lambda: b"beta still heard" in heard.payloads())
    finally:
        for s in idle:
            s.close()
    time.sleep(0.3)
    bus.client("agent-alpha.json5")  # closed (or after accept_timeout, 10 s), all is well


# ---------------------------------------------------------------------- (c) the coordinator
def test_only_the_coordinator_user_may_publish_assignments_plans_and_answers(bus):
    bus.router()  # `coalition-fleet router --zenoh-config router.json5`: clients only
    coordinator = bus.client("coordinator.json5")
    alpha = bus.client("agent-alpha.json5")
    beta = bus.client("agent-beta.json5")
    operator = bus.client("operator.json5")
    recorder = bus.client("recorder.json5")
    heard = {name: Heard() for name in ("coordinator", "alpha", "beta", "operator", "recorder")}
    coordinator.declare_subscriber(f"{K.base}/**", heard["coordinator"])
    alpha.declare_subscriber(K.agent("alpha", "assignment"), heard["alpha"])
    beta.declare_subscriber(K.agent("beta", "assignment"), heard["beta"])
    operator.declare_subscriber(f"{K.base}/**", heard["operator"])
    recorder.declare_subscriber(f"{K.base}/**", heard["recorder"])
    coordinator.declare_queryable(K.coordinator("status"),
                                  lambda q: q.reply(q.key_expr, b"the coordinator's status"))
    alpha.declare_queryable(K.coordinator("status"),  # impersonation: its declaration is denied
                            lambda q: q.reply(q.key_expr, b"alpha's forged status"))
    time.sleep(0.3)
    senders = {"alpha": alpha, "beta": beta, "operator": operator, "recorder": recorder}
    for name, s in senders.items():
        s.put(K.agent("alpha", "assignment"), f"{name} forged assignment".encode())
        s.put(K.plan, f"{name} forged plan".encode())
        s.put(K.task("move_debris"), f"{name} forged coalition".encode())
    coordinator.put(K.agent("alpha", "assignment"), b"coordinator assignment")
    coordinator.put(K.plan, b"coordinator plan")
    assert wait(lambda: b"coordinator assignment" in heard["alpha"].payloads()
                and b"coordinator plan" in heard["operator"].payloads()
                and b"coordinator plan" in heard["recorder"].payloads())
    replies = [r.ok.payload.to_bytes() for r in operator.get(K.coordinator("status"),
                                                             timeout=2) if r.ok]
    assert replies == [b"the coordinator's status"]
    asked = [r.ok.payload.to_bytes() for r in alpha.get(K.coordinator("status"), timeout=0.5)
             if r.ok]
    assert asked == [b"alpha's forged status"]  # its own, locally: the query never left it
    time.sleep(QUIET_S)
    for receiver, h in heard.items():
        forged = {p for p in h.payloads() if b"forged" in p and not p.startswith(
            receiver.encode())}  # a session hears its own puts locally
        assert forged == set(), receiver
    assert heard["beta"].payloads() == set()  # alpha's assignment is not beta's business


# ---------------------------------------------------------------------- (d) end to end
@pytest.mark.parametrize("where", ["embedded router", "behind a router"])
def test_the_coordinator_and_an_agent_work_end_to_end_under_access_control(bus, where):
    if where == "embedded router":
        config = router_config(config_file=str(configure(bus.tmp, "router.json5", bus.port)))
    else:
        bus.router()
        config = router_config(config_file=str(configure(bus.tmp, "coordinator.json5",
                                                         bus.port)))
    sp = SPECIES["ground"]
    with Coordinator("robotarium", TASKS, LIBRARY, config, debounce_s=0.02,
                     settle_quiet_s=ARRIVAL_QUIET_S) as c:
        agent = FleetAgent("robotarium", "alpha", sp.name, sp.traits, advertise_every_s=0,
                           config=client_config(config_file=str(
                               configure(bus.tmp, "agent-alpha.json5", bus.port))))
        with agent:
            def settled():
                a, plan = agent.assignment, c.plan
                return a is not None and "alpha" in plan.assignments and \
                    a["plan"] == plan.number and a.get("task") == plan.assignments["alpha"]
            assert wait(settled, timeout=10), (c.status(), agent.assignment)
            assert wait(lambda: "alpha" in c.acks)  # its acknowledgement passed the ACL
            # and it saw the coordinator that was up before it (its liveliness get passed:
            # without, it warns that no coordinator is seen, issue 35)
            assert wait(lambda: agent.coordinator_up, 10)
            # beta's credentials cannot speak for alpha, nor claim to be a coordinator
            beta = bus.client("agent-beta.json5")
            beta.put(K.agent("alpha", "advertisement"), b"\xc1 not even msgpack")
            beta.put(K.agent("alpha", "status"), b"\xc1 not even msgpack")
            rogue = beta.liveliness().declare_token(K.coordinator("candidate/0-0-0"))
            time.sleep(QUIET_S)
            assert c.rejections.total == 0  # dropped by the router, never seen
            assert c.leading and c.status()["coordinators"] == 1
            del rogue
            # the task service: only the operator user may submit or cancel
            cancel = json.dumps({"name": TASKS[0].name}).encode()
            for who in ("agent-alpha.json5", "recorder.json5"):
                denied = list(bus.client(who).get(K.coordinator("tasks/cancel"),
                                                  payload=cancel, timeout=1.0))
                assert not [r for r in denied if r.ok is not None], who
            assert TASKS[0].name in {t.name for t in c.tasks}
            operator = bus.client("operator.json5")
            done = [r for r in operator.get(K.coordinator("tasks/cancel"), payload=cancel,
                                            timeout=5) if r.ok is not None]
            assert json.loads(done[0].ok.payload.to_bytes())["state"] == "cancelled"
        assert wait(lambda: "alpha" not in c.registry.agents)  # its leaving passed too


def test_a_compromised_robot_joining_first_cannot_shut_its_species_out(bus):
    """Issue 15, finding 3: a species' reference came from its first member, so a robot
    that joined first with fake traits got its species' real robots refused, and could race
    to be first again after a coordinator restart.  With the species configured it is the
    one refused, before and after the restart, and it is told so (issue 16)."""
    bus.router()
    species = {name: dict(sp.traits) for name, sp in SPECIES.items()}
    real = SPECIES["ground"].traits
    fake = {t: 10 * v + 1 for t, v in real.items()}

    def agent(aid, traits):
        return FleetAgent("robotarium", aid, "ground", traits, advertise_every_s=0,
                          config=client_config(config_file=str(
                              configure(bus.tmp, f"agent-{aid}.json5", bus.port))))

    for _start in ("first", "after a restart"):
        config = router_config(config_file=str(configure(bus.tmp, "coordinator.json5",
                                                         bus.port)))
        with Coordinator("robotarium", TASKS, LIBRARY, config, debounce_s=0.02,
                         species=species, settle_quiet_s=ARRIVAL_QUIET_S) as c, \
                agent("beta", fake) as beta:
            assert wait(lambda: c.rejections.total >= 1), c.status()
            # it hears why, through the access control (its own refusal key only)
            assert wait(lambda: beta.refusal is not None), c.status()
            assert "reference" in beta.refusal["reason"]
            assert beta.refusal["accepted_species"] == sorted(species)
            with agent("alpha", real) as alpha:
                assert wait(lambda: alpha.assignment is not None
                            and "alpha" in c.plan.assignments, timeout=10), c.status()
                assert "beta" not in c.registry.agents
                reasons = c.status()["rejections"]
                assert any("disagree with the species' reference" in r
                           for r in reasons["recent"]), reasons


def test_the_console_and_the_recorder_work_with_the_operator_and_recorder_users(bus, tmp_path):
    config = router_config(config_file=str(configure(bus.tmp, "router.json5", bus.port)))
    with Coordinator("robotarium", TASKS, LIBRARY, config, debounce_s=0.02,
                     settle_quiet_s=ARRIVAL_QUIET_S) as c:
        rec = Recorder(bus.client("recorder.json5"), "robotarium", tmp_path / "log.mcap").start()
        try:
            with Console("robotarium", config=bus.config("operator.json5")) as console, \
                    FleetAgent("robotarium", "alpha", "ground", SPECIES["ground"].traits,
                               config=bus.config("agent-alpha.json5")), \
                    FleetAgent("robotarium", "beta", "aerial", SPECIES["aerial"].traits,
                               config=bus.config("agent-beta.json5")):
                def shown():
                    snap = console.snapshot()
                    online = {a["id"] for a in snap["agents"] if a.get("online")}
                    return online == {"alpha", "beta"} and snap["coordinator"] and \
                        snap["library"] is not None and snap["plan"]["plan"] == c.plan.number
                assert wait(lambda: len(c.plan.assignments) == 2, timeout=10)
                assert wait(shown, timeout=10), console.snapshot()  # liveliness, queries, plans
                reply = console.demonstrate({"assignment": {"move_debris": {"ground": 1},
                                                            "search_urban": {"aerial": 1}},
                                             "operator": "ada"})
                assert reply["ok"]
                time.sleep(QUIET_S)  # the demonstration reaches the recorder
        finally:
            rec.close()
    types = [m.message_type for m in logs.read(tmp_path / "log.mcap")]
    assert types.count("demonstration/1") == 1
    assert {"advertisement/1", "plan/1", "assignment/1", "ack/1"} <= set(types)


# ---------------------------------------------------------------------- on the wire
class Tap:
    """A TCP relay that keeps every byte it passes (what an eavesdropper on the link sees)."""

    def __init__(self, to_port: int) -> None:
        self.to_port, self.bytes, self.lock = to_port, bytearray(), threading.Lock()
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self) -> None:
        while True:
            try:
                a, _ = self.server.accept()
            except OSError:
                return
            b = socket.create_connection(("127.0.0.1", self.to_port))
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src, dst) -> None:
        try:
            while data := src.recv(65536):
                with self.lock:
                    self.bytes += data
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def wire(self) -> bytes:
        with self.lock:
            return bytes(self.bytes)

    def close(self) -> None:
        self.server.close()


def test_what_an_eavesdropper_sees_on_a_tcp_link(bus):
    router = bus.router()
    heard = Heard()
    router.declare_subscriber(f"{K.base}/**", heard)
    tap = Tap(bus.port)
    try:
        alpha = bus.client("agent-alpha.json5",
                           {"connect/endpoints": [f"tcp/127.0.0.1:{tap.port}"]})
        alpha.put(K.agent("alpha", "advertisement"), b"alpha's secret traits")
        assert wait(lambda: b"alpha's secret traits" in heard.payloads())
        alpha.close()
        wire = tap.wire()
        assert b"alpha-example-password" not in wire  # a challenge's HMAC, not the password
        assert b"alpha" in wire  # the user name is sent in the clear
        assert b"alpha's secret traits" in wire  # and so is every payload: TCP is not private
    finally:
        tap.close()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_tls_hides_the_link_and_clients_trust_only_their_own_authority(tmp_path):
    ports = free_port(), free_port()
    for i, port in enumerate(ports):  # our fleet, and an impostor's router with its own CA
        assert generate("--fleet", "robotarium", "--agents", "alpha", "beta", "--tls",
                        "--listen", f"tcp/127.0.0.1:{port}", "--out", str(tmp_path / str(i))) == 0
    ours = tmp_path / "0"
    sessions = []

    def open_as(path: Path, changes: dict | None = None) -> zenoh.Session:
        c = zenoh.Config.from_file(str(path))
        for key, value in (changes or {}).items():
            c.insert_json5(key, json.dumps(value))
        sessions.append(zenoh.open(c))
        return sessions[-1]

    tap = None
    try:
        router = open_as(ours / "router.json5")
        open_as(tmp_path / "1" / "router.json5")
        heard = Heard()
        router.declare_subscriber(K.agents("advertisement"), heard)
        router.declare_subscriber(K.agents("status"), heard)
        alpha = ours / "agent-alpha.json5"
        refused = {"the impostor's router": {"connect/endpoints": [f"tls/127.0.0.1:{ports[1]}"]},
                   "no authority": {"transport/link/tls/root_ca_certificate": None},
                   "plain tcp": {"connect/endpoints": [f"tcp/127.0.0.1:{ports[0]}"]},
                   "wrong password": {"transport/auth/usrpwd/password": "guess"}}
        for why, changes in refused.items():
            with pytest.raises(zenoh.ZError):
                open_as(alpha, changes)
                pytest.fail(f"{why}: opened")
        tap = Tap(ports[0])
        s = open_as(alpha, {"connect/endpoints": [f"tls/127.0.0.1:{tap.port}"]})
        s.put(K.agent("beta", "status"), b"alpha forged over tls")
        s.put(K.agent("alpha", "advertisement"), b"alpha's secret traits")
        assert wait(lambda: b"alpha's secret traits" in heard.payloads())
        time.sleep(QUIET_S)
        assert heard.payloads() == {b"alpha's secret traits"}  # the ACL still applies
        s.close()
        wire = tap.wire()
        assert len(wire) > 1000 and b"secret traits" not in wire and b"alpha" not in wire
    finally:
        if tap:
            tap.close()
        for s in reversed(sessions):
            s.close()


def test_every_command_the_security_readme_gives_parses_with_its_files_there():
    """Issue 35: examples/security/README.md said `operator` had no `--zenoh-config` (it has
    had one since docs/security.md's change was applied).  Every `coalition-fleet` command
    the README gives must parse with today's CLI, and the files it names must exist."""
    import re
    import shlex

    from coalition_fleet.cli import build_parser

    text = (HERE / "README.md").read_text()
    spans = re.findall(r"`(coalition-fleet [^`]+)`", text)
    spans += re.findall(r"^(coalition-fleet .+?)$", text.replace("\\\n", " "), re.MULTILINE)
    commands = [shlex.split(" ".join(s.split()))[1:] for s in spans]
    assert {c[0] for c in commands} >= {"coordinator", "record", "router", "operator"}, spans
    assert ["operator", "console"] in [c[:2] for c in commands]
    parser = build_parser()
    for words in commands:
        if len(words) == 1:  # a command named in prose ("`coalition-fleet record`")
            continue
        try:
            args = parser.parse_args(words)
        except SystemExit:
            raise AssertionError(f"examples/security/README.md: does not parse: {words}") \
                from None
        if getattr(args, "zenoh_config", None):
            assert (ROOT / args.zenoh_config).is_file(), args.zenoh_config


@pytest.mark.slow
def test_an_agent_may_carry_only_its_own_autopilot_link_over_the_mesh(bus):
    """The shipped rules let a robot tunnel its own autopilot (coalition_agent.tunnel:
    `@mavlink/up` from it, `@mavlink/down` to it), and no other robot's."""
    router = bus.router({"downsampling": []})  # the coordinator's side (trusted)
    up = Heard()
    for a in ("alpha", "beta"):
        router.declare_subscriber(K.mavlink(a, "up"), up)
    alpha = bus.client("agent-alpha.json5")
    down = Heard()
    alpha.declare_subscriber(K.mavlink("alpha", "down"), down)
    alpha.declare_subscriber(K.mavlink("beta", "down"), down)  # denied
    pub = alpha.declare_publisher(K.mavlink("alpha", "up"))
    assert wait(lambda: pub.matching_status.matching)  # the router told it of the subscriber
    alpha.put(K.mavlink("beta", "up"), b"alpha speaks for beta's autopilot")
    pub.put(b"alpha's heartbeat")
    assert wait(lambda: b"alpha's heartbeat" in up.payloads())
    router.put(K.mavlink("alpha", "down"), b"mission for alpha")
    router.put(K.mavlink("beta", "down"), b"mission for beta")
    assert wait(lambda: b"mission for alpha" in down.payloads())
    time.sleep(QUIET_S)  # what is denied never arrives: nothing to wait for
    assert up.payloads() == {b"alpha's heartbeat"}
    assert down.payloads() == {b"mission for alpha"}
