"""The operator console in a real headless Chromium (Debian's package, driven by Playwright),
against a live fleet: coordinator, recorder and one process per simulated robot."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import pytest
import zenoh
from coalition_agent import FleetAgent, client_config
from support.fleet import ARRIVAL_QUIET_S, FLEET, free_port, subscribed, wait
from support.fleet import SITED_TASKS as TASKS

from coalition_fleet.console.server import Console
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.demo import robotarium_library
from coalition_fleet.logs import reading as logs
from coalition_fleet.logs.recorder import Recorder
from coalition_fleet.simulation.fleet import SimulatedFleet

LIBRARY = robotarium_library()  # learned from the bundled log: it has dendrograms


@pytest.fixture
def live(tmp_path):
    """A fleet on the bus, recorded, with its console."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep]), debounce_s=0.02,
                     settle_quiet_s=ARRIVAL_QUIET_S) as c:
        session = zenoh.open(client_config([ep]))
        rec = Recorder(session, "robotarium", tmp_path / "log.mcap").start()
        try:
            with Console("robotarium", [ep]) as console, \
                    SimulatedFleet(FLEET, connect=[ep]) as fleet:
                yield c, console, fleet, rec
        finally:
            rec.close()
            session.close()


@pytest.mark.slow
def test_the_page_shows_the_live_team_follows_a_kill_and_records_a_demonstration(
        browser, live, tmp_path):
    c, console, fleet, rec = live
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(console.url)
    # the live team, by species, with traits and MAVLink state
    for aid, _ in FLEET.agents():
        page.wait_for_selector(f'tr[data-agent="{aid}"] .state.online', timeout=30_000)
    row = page.locator('tr[data-agent="ground-1"]')
    assert "payload_lb 10" in row.inner_text()
    page.wait_for_function(
        "() => document.querySelector('tr[data-agent=\"aerial-1\"] .mavlink')"
        ".textContent.includes('mission accepted')", timeout=20_000)
    # each task: strategy, members, required vs provided bars; the library with dendrograms
    assert wait(lambda: sum((c.plan.message or {}).get("team", {}).values()) == 13, 20)
    page.wait_for_function(f"() => document.body.dataset.version >= 0 && "
                           f"document.querySelector('#plan').textContent.includes("
                           f"'plan {c.plan.number}')", timeout=10_000)
    for task in LIBRARY.task_names:
        card = page.locator(f'#tasks [data-task="{task}"]')
        members = [a for a, t in c.plan.assignments.items() if t == task]
        text = card.inner_text()
        assert all(m in text for m in members) and "strategy" in text
        assert card.locator(".bar").count() == len(LIBRARY.traits)
    # the map: every robot by species, every task's site, the aerial units' waypoints
    for aid, _ in FLEET.agents():
        page.wait_for_selector(f'#map [data-robot="{aid}"][data-state="online"]',
                               timeout=20_000)
    for task in LIBRARY.task_names:
        page.wait_for_selector(f'#map [data-site="{task}"]')
    flying = next(a for a, t in c.plan.assignments.items() if a.startswith("aerial"))
    page.wait_for_selector(f'#map [data-waypoint="{flying}:2"]', timeout=20_000)
    page.wait_for_selector(f'#map [data-waypoint^="{flying}:"][data-current]', timeout=20_000)
    page.wait_for_selector("#library svg.dendrogram")
    assert page.locator("#library [data-library-task]").count() == len(LIBRARY.tasks)
    assert page.locator("#timeline li[data-kind=join]").count() >= 13
    # a robot's process is killed: the page shows it lost and the re-plan, unprompted
    before = c.plan.number
    fleet.kill("ground-3")
    page.wait_for_selector('tr[data-agent="ground-3"] .state.lost', timeout=10_000)
    page.wait_for_selector("#timeline li[data-kind=loss]:has-text('ground-3 lost')")
    page.wait_for_selector('#map [data-robot="ground-3"][data-state="lost"]')  # greyed
    assert wait(lambda: c.plan.number > before and "ground-3" not in c.plan.assignments)
    page.wait_for_function(f"() => document.querySelector('#plan').textContent.includes("
                           f"'plan {c.plan.number}')", timeout=10_000)
    shown = [m for t in page.locator("#tasks .members").all_inner_texts()
             for m in t.removeprefix("members: ").split(", ")]
    assert "ground-3" not in shown and "ground-1" in shown
    # the operator records a demonstration for the team that is left
    page.wait_for_selector("#demo-grid th:has-text('ground (4)')", timeout=10_000)
    chosen = {"move_debris": {"ground": 4}, "search_urban": {"aerial": 4},
              "retrieve_narrow": {"mini_ground": 3, "mini_aerial": 1}}
    for task, counts in chosen.items():
        for species, n in counts.items():
            page.fill(f'#demo-grid input[data-task="{task}"][data-species="{species}"]', str(n))
    page.fill("#operator", "alice")
    page.click("#save")
    page.wait_for_selector("#demo-result.ok", timeout=10_000)
    page.wait_for_selector("#timeline li[data-kind=demonstration]:has-text('alice')")
    # more robots than the team has: refused with the reason, nothing published
    page.fill('#demo-grid input[data-task="move_debris"][data-species="ground"]', "5")
    page.click("#save")
    page.wait_for_selector("#demo-result.bad", timeout=10_000)
    assert "ground" in page.inner_text("#demo-result")
    assert errors == []
    page.close()
    rec.close()
    demos = [m.data for m in logs.read(tmp_path / "log.mcap")
             if m.message_type == "demonstration/1"]
    assert len(demos) == 1
    assert demos[0]["assignment"] == chosen and demos[0]["operator"] == "alice"
    team = {s["name"]: s["count"] for s in demos[0]["species"]}
    assert team["ground"] == 4 and team["aerial"] == 4


@pytest.mark.slow
def test_a_page_gets_a_snapshot_then_deltas_that_rebuild_it(live):
    """The event stream: one whole snapshot, then deltas only; applied in order they give
    exactly the snapshots the console made (poses keep it changing)."""
    from coalition_fleet.console import deltas

    c, console, fleet, _ = live
    kept = console.http._history
    got: list[tuple[str, dict]] = []
    checked, mismatched = [], []
    state = None
    with urllib.request.urlopen(console.url + "api/events", timeout=30) as stream:
        kind = None
        for raw in stream:
            line = raw.decode().rstrip("\n")
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: "):
                msg = json.loads(line[6:])
                got.append((kind, msg))
                state = msg if kind == "snapshot" else deltas.apply(state, msg)
                expected = kept.get(state["version"])
                if expected is not None:
                    same = json.loads(json.dumps(expected, default=float)) == state
                    (checked if same else mismatched).append(state["version"])
                if len(checked) >= 20 or len(got) >= 400:
                    break
    assert [k for k, _ in got[:1]] == ["snapshot"]
    assert {k for k, _ in got[1:]} == {"delta"}, [k for k, _ in got]
    assert mismatched == [] and len(checked) >= 20
    sizes = [len(json.dumps(m)) for _, m in got]
    assert max(sizes[1:]) < sizes[0]  # a delta is smaller than the whole


def test_the_console_serves_only_its_own_files_and_refuses_foreign_posts(live):
    _, console, _, _ = live

    def get(path):
        try:
            with urllib.request.urlopen(console.url.rstrip("/") + path, timeout=5) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    assert get("/")[0] == 200 and get("/app.js")[0] == 200
    for path in ("/../pyproject.toml", "/%2e%2e/README.md", "/console.py", "/api/nothing"):
        assert get(path)[0] == 404, path
    state = json.loads(get("/api/state")[1])
    assert state["fleet"] == "robotarium" and "agents" in state

    def post(body: bytes, origin: str | None = None):
        req = urllib.request.Request(console.url + "api/demonstration", data=body,
                                     headers={"Content-Type": "application/json",
                                              **({"Origin": origin} if origin else {})})
        try:
            with urllib.request.urlopen(req, timeout=5) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())

    assert post(b'{"assignment": {}}', "http://evil.example")[0] == 403
    code, reply = post(b"{not json")
    assert code == 400 and reply["error"]
    code, reply = post(b'{"assignment": {"move_debris": {"ground": 1}}, "operator": 5}')
    assert code == 400 and "operator" in reply["error"]
    assert console.rejections.total == 2


def test_the_console_takes_a_robot_s_identity_from_its_key(tmp_path):
    """One robot could add ghost rows by naming other ids in its advertisements (issue 15):
    the key says who speaks, and a payload naming anyone else is refused and counted."""
    import msgpack

    from coalition_fleet.protocol import Keys

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys("robotarium")
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep]), debounce_s=0.02,
                     settle_quiet_s=ARRIVAL_QUIET_S), \
            Console("robotarium", [ep]) as console, zenoh.open(client_config([ep])) as s:
        assert subscribed(s, keys.agent("ground-1", "advertisement"))
        for i in range(50):
            s.put(keys.agent("ground-1", "advertisement"), msgpack.packb(
                {"schema": "advertisement/1", "id": f"ghost-{i}", "species": "ground",
                 "traits": {"payload_lb": 10.0}}),
                congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait(lambda: console.rejections.total >= 50)
        assert not [a for a in console.agents if a.startswith("ghost")]


@pytest.mark.slow
def test_the_page_draws_short_exactly_what_the_plan_s_coalition_says_is_short(browser):
    """At the tolerance's edge the page and the plan agree (issue 33, item 4).  One robot
    provides payload tol/2 below its requirement (met), coverage 2·tol below (short) and
    speed above it.  The page had its own 1e-9 and drew payload short while the plan said it
    was met; now a bar is short exactly when the coalition/1 on the bus has a shortfall."""
    import numpy as np
    from coalition_agent import FleetAgent

    from coalition_fleet.allocation.model import StrategyLibrary, TaskStrategies
    from coalition_fleet.allocation.requirements import FEAS_TOL, tolerance
    from coalition_fleet.fleets import TaskSpec
    from coalition_fleet.protocol import Keys, decode

    traits = ("payload", "coverage", "speed")
    given = {"payload": 10.0, "coverage": 10.0, "speed": 1.0}
    edge = FEAS_TOL * 10.0  # the tolerance, to a hair: the problem's unit is about 10
    needs = np.array([[10.0 + edge / 2, 10.0 + 2 * edge, 0.5]])
    tol = tolerance(np.array([list(given.values())]), [needs])
    assert needs[0, 0] - 10.0 < tol < needs[0, 1] - 10.0  # one within, one beyond
    assert 10.0 + 1e-9 < needs[0, 0]  # where the page's own rule drew payload short
    library = StrategyLibrary(traits, (TaskStrategies("lift", needs),))
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys("edge")
    seen: list[dict] = []
    with Coordinator("edge", [TaskSpec("lift")], library, router_config([ep]),
                     debounce_s=0.02, settle_quiet_s=ARRIVAL_QUIET_S) as c, \
            zenoh.open(client_config([ep])) as watch, zenoh.open(client_config([ep])) as probe:
        watch.declare_subscriber(keys.task("lift"), lambda sample: seen.append(
            decode(sample.payload.to_bytes(), "coalition/1")))
        assert subscribed(probe, keys.task("lift"))  # the router has watch's subscription
        with Console("edge", [ep]) as console:
            assert subscribed(probe, keys.plan)  # and the console's, before any plan
            with FleetAgent("edge", "g1", "ground", given, connect=[ep],
                            advertise_every_s=0):
                def final() -> dict | None:
                    msg = c.plan.message or {}
                    if msg.get("improving") or msg.get("team") != {"ground": 1}:
                        return None
                    return next((m for m in seen if m["plan"] == msg["plan"]), None)
                assert wait(lambda: final() is not None, 20)
                sent = final()
                page = browser.new_page()
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(console.url)
                page.wait_for_function(f"() => document.querySelector('#plan').textContent"
                                       f".includes('plan {sent['plan']}')", timeout=10_000)
                card = page.locator('#tasks [data-task="lift"]')
                card.locator(".bar").nth(len(traits) - 1).wait_for(timeout=10_000)
                # one look at the card, in one call: the page redraws it as the plan's explanation
                # arrives, and a bar read apart from the others may be one already replaced
                look = card.evaluate(
                    "c => Object.fromEntries([...c.querySelectorAll('.bar[data-trait]')]"
                    ".map(b => { const p = b.querySelector('.provided'); return [b.dataset"
                    ".trait, [p.classList.contains('short'), getComputedStyle(p)"
                    ".backgroundColor]]; }))")
                drawn = {t: look[t][0] for t in traits}
                colour = {t: look[t][1] for t in traits}
                page.close()
    assert sent["members"] == ["g1"] and sent["relaxed"] and not sent["met"]
    assert sent["provided"] == given and sent["shortfall"]["payload"] == 0.0
    assert sent["shortfall"]["coverage"] == needs[0, 1] - 10.0 > tol
    assert drawn == {t: sent["shortfall"][t] > 0 for t in traits}
    assert drawn == {"payload": False, "coverage": True, "speed": False}
    assert colour["coverage"] != colour["payload"] == colour["speed"]  # drawn, not just named
    assert errors == []


def test_deltas_rebuild_every_snapshot_whatever_changes():
    """diff/apply over 400 random steps: rows moved, added, dropped, shrunk; the timeline
    growing past its cut; top-level values changing; through JSON, as a page gets them."""
    import random

    from coalition_fleet.console import deltas

    rng = random.Random(1)
    agents = sorted(({"id": f"a{i}", "online": True, "pose": {"lat": 1.0, "lon": 2.0}}
                     for i in range(20)), key=lambda a: a["id"])
    prev = {"version": 0, "fleet": "f", "plan": {"plan": 0}, "agents": agents, "timeline": []}
    seq, kinds = 0, set()
    for v in range(1, 400):
        agents = [dict(a) for a in prev["agents"]]
        for _ in range(rng.randrange(5)):
            k = rng.randrange(len(agents))
            agents[k] = {**agents[k], "pose": {"lat": rng.random(), "lon": 2.0}}
        if rng.random() < 0.1 and agents:
            agents.pop(rng.randrange(len(agents)))
        if rng.random() < 0.1:
            agents = sorted(agents + [{"id": f"b{v}", "online": False}], key=lambda a: a["id"])
        if rng.random() < 0.05 and agents:
            k = rng.randrange(len(agents))
            agents[k] = {"id": agents[k]["id"]}  # a row that lost fields
        timeline = prev["timeline"]
        if rng.random() < 0.5:
            seq += 1
            timeline = (timeline + [{"seq": seq, "text": str(v)}])[-deltas.TIMELINE:]
        new = {"version": v, "fleet": "f", "plan": {"plan": v // 3}, "agents": agents,
               "timeline": timeline}
        d = json.loads(json.dumps(deltas.diff(prev, new)))
        kinds |= {k for k in ("put", "patch", "drop") if d.get("agents", {}).get(k)}
        assert deltas.apply(prev, d) == new, v
        prev = new
    assert kinds == {"put", "patch", "drop"} and seq > deltas.TIMELINE
    with pytest.raises(ValueError, match="cannot apply"):
        deltas.apply(prev, {"version": 5, "from": 3, "set": {}})


OVERLAPS = """() => {
  const boxes = [...document.querySelectorAll('#map svg text')].map((t) => {
    const r = t.getBoundingClientRect();
    return { name: t.textContent, x: r.x, y: r.y, w: r.width, h: r.height };
  });
  const out = [];
  for (let i = 0; i < boxes.length; i++) for (let j = i + 1; j < boxes.length; j++) {
    const a = boxes[i], b = boxes[j];
    const dx = Math.min(a.x + a.w, b.x + b.w) - Math.max(a.x, b.x);
    const dy = Math.min(a.y + a.h, b.y + b.h) - Math.max(a.y, b.y);
    if (dx > 0.5 && dy > 0.5) out.push([a.name, b.name]);
  }
  return { overlaps: out, labels: boxes.length };
}"""
COLOURS = """() => Object.fromEntries([...document.querySelectorAll('#map circle.robot.online')]
  .map((c) => [c.dataset.species, c.getAttribute('fill')]))"""


PLACES = """() => ({
  tasks: document.querySelector('#tasks-section').getBoundingClientRect().top,
  cards: [...document.querySelectorAll('#tasks .task')]
    .map((c) => c.getBoundingClientRect().bottom),
  timeline: document.querySelector('#timeline-section').getBoundingClientRect().top })"""


def _png_size(path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


@pytest.mark.slow
def test_the_console_layout_at_two_sizes_tasks_in_view_labels_apart_colours_kept(
        browser, live, tmp_path):
    """Issue 35: at 1400×1000 the tasks and the timeline were below the fold, map labels
    overlapped where robots cluster (the depot, each task's site), and a species joining
    shifted every colour.  At 1400×1000 and 1024×768, screenshots taken: no two labels'
    boxes overlap; at 1400×1000 every task card and the timeline's top are in view, at
    1024×768 the tasks' top; a species joining later leaves the others' colours alone."""
    c, console, fleet, rec = live
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(console.url)
    for aid, _ in FLEET.agents():
        page.wait_for_selector(f'#map [data-robot="{aid}"][data-state="online"]',
                               timeout=30_000)
    assert wait(lambda: c.plan.message and c.plan.message.get("coalitions"), 30)
    page.wait_for_selector("#tasks .task .bar", timeout=20_000)
    page.wait_for_selector("#map [data-waypoint]", timeout=30_000)  # missions flown
    before = page.evaluate(COLOURS)
    assert len(set(before.values())) == len(before) == len(FLEET.species), before
    if (c.plan.message or {}).get("idle"):  # idle robots: the page says why, in its terms
        page.wait_for_function("() => /idle: \\d+ \\w+: one more on \\w+/.test("
                               "document.querySelector('#summary').textContent)",
                               timeout=20_000)
    for width, height in ((1400, 1000), (1024, 768)):
        page.set_viewport_size({"width": width, "height": height})
        for _ in range(3):  # robots move: the map is drawn anew with each change
            v = int(page.evaluate("document.body.dataset.version"))
            page.wait_for_function(f"() => Number(document.body.dataset.version) > {v}",
                                   timeout=20_000)
            got = page.evaluate(OVERLAPS)
            assert got["overlaps"] == [], (width, got)
            assert got["labels"] >= len(TASKS) + 5, got  # sites and robots still labelled
        shot = tmp_path / f"console-{width}x{height}.png"
        page.screenshot(path=str(shot))
        assert _png_size(shot) == (width, height)
        # measured at one instant (the cards are drawn anew with each change)
        at = page.evaluate(PLACES)
        assert at["tasks"] < height, (width, at)
        if width == 1400:
            assert len(at["cards"]) == len(TASKS) and max(at["cards"]) <= height, at
            assert at["timeline"] < height, at
    # a species sorted before the others joins: theirs stay as they were
    ep = console.config.get_json("connect/endpoints")
    newcomer = FleetAgent("robotarium", "aardvark-1", "aardvark", dict(FLEET.species[0].traits),
                          connect=json.loads(ep))
    with newcomer:
        depot = FLEET.depot
        newcomer.report_pose(depot["lat"], depot["lon"])
        page.wait_for_selector('#map [data-robot="aardvark-1"]', timeout=20_000)
        after = page.evaluate(COLOURS)
        assert {sp: after[sp] for sp in before} == before, (before, after)
        assert after["aardvark"] not in before.values()
    assert errors == []


# a task two aerial units meet (twice what one brings): moving them there gains more than
# any task loses by it, so a plan gives it a coalition (tests/test_task_service.py)
AERIAL = next(sp for sp in FLEET.species if sp.name == "aerial")
SURVEY = [[2.0 * AERIAL.traits[t] for t in LIBRARY.traits]]


def _post(console, path: str, body: bytes, content_type: str = "application/json",
          origin: str | None = None) -> tuple[int, dict]:
    """A POST to the console: its status and its JSON reply."""
    req = urllib.request.Request(console.url + path.lstrip("/"), data=body, headers={
        "Content-Type": content_type, **({"Origin": origin} if origin else {})})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_the_console_s_task_routes_carry_requests_to_the_coordinator_and_refusals_back():
    """POST /api/tasks and /api/tasks/cancel are queries to the coordinator's task service:
    its acceptance and its one-line refusals come back as they are, and the task's life
    (task_state/1 on the bus) is in the snapshot.  The console's own checks come first:
    Origin, Content-Type, size, rate; each refusal is one line and counted.  With no
    coordinator, 503."""
    from coalition_fleet.allocation.documents import schema
    from coalition_fleet.protocol import Keys

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys("robotarium")
    with zenoh.open(router_config([ep])):  # the bus outlives the coordinator
        c = Coordinator("robotarium", TASKS, LIBRARY, client_config([ep]), debounce_s=0.02,
                        settle_quiet_s=ARRIVAL_QUIET_S).start()
        try:
            with Console("robotarium", [ep]) as console:
                assert subscribed(c._publishing or c.session, keys.task_state("survey"))
                assert wait(lambda: console.snapshot()["coordinator_state"] == "up", 20)
                # the bucket's clock is the test's: a second passes before each request
                # (the bucket full again), until the rate is what is tested
                http, now = console.http, [0.0]
                http.clock = lambda: now[0]

                def post(*args, **kw):
                    now[0] += 1.0
                    return _post(console, *args, **kw)

                snap = console.snapshot()
                enum = schema("task-request")["properties"]["priority"]["enum"]
                assert snap["task_service"]["priorities"] == enum
                # the coordinator's refusal, relayed in one line
                code, reply = post("/api/tasks", json.dumps(
                    {"name": "unknown_task", "request_id": "r-0"}).encode())
                assert code == 400 and "strategy library" in reply["error"], reply
                assert "\n" not in reply["error"]
                code, reply = post("/api/tasks", json.dumps(
                    {"name": "survey", "strategies": SURVEY, "priority": enum[-1],
                     "location": {"lat": 33.776, "lon": -84.396}}).encode())
                assert code == 200 and reply["task"] == "survey", reply
                assert reply["state"] == "queued" and reply["request_id"]  # the console's id
                assert wait(lambda: any(d["task"] == "survey" for d in
                                        console.snapshot()["task_lives"]), 20)
                code, reply = post("/api/tasks/cancel", b'{"name": "survey"}')
                assert code == 200 and reply["state"] == "cancelled", reply
                assert wait(lambda: any(
                    e.get("task") == "survey" and e.get("state") == "cancelled"
                    for e in console.snapshot()["timeline"]), 20)
                life = next(d for d in console.snapshot()["task_lives"]
                            if d["task"] == "survey")
                assert life["state"] == "cancelled" and life["ended"] is not None
                code, reply = post("/api/tasks/cancel", b'{"name": "nothing"}')
                assert (code, reply) == (400, {"error": "no live task 'nothing'"})
                # the console's own checks, before any query
                refused = console.rejections.total
                assert post("/api/tasks", b'{"name": "x"}',
                             origin="http://evil.example")[0] == 403
                code, reply = post("/api/tasks", b'{"name": "x"}', "text/plain")
                assert code == 400 and "Content-Type" in reply["error"]
                code, reply = post("/api/tasks/cancel", b'{"name": 1}')
                assert code == 400 and "cancel" in reply["error"]
                code, reply = post("/api/tasks", b"{")
                assert code == 400
                code, reply = post("/api/tasks", b"[" * 60_000)
                assert code == 400 and "\n" not in reply["error"]
                # the rate: the clock stands still, so the bucket holds exactly its burst
                now[0] += 1.0
                given = int(http.limits.task_requests_per_s)
                codes = [_post(console, "/api/tasks/cancel", b'{"name": "nothing"}')[0]
                         for _ in range(given + 1)]
                assert codes == [400] * given + [429], codes
                assert console.rejections.total == refused + 4 + given + 1
        finally:
            c.close()
        with Console("robotarium", [ep]) as alone:  # no coordinator on the bus
            code, reply = _post(alone, "/api/tasks", b'{"name": "survey"}')
            assert code == 503 and "no coordinator" in reply["error"], reply


@pytest.mark.slow
def test_an_operator_submits_a_task_from_the_map_sees_it_active_cancels_it_and_a_refusal(
        browser, live, tmp_path):
    """Issue 34, item 3: a task submitted from the console's form, placed by a click on the
    map, goes to the coordinator's task service; the timeline shows it queued, then active
    with its coalition (the plan's own), then cancelled from its card's button; a request
    the service refuses is shown as one line.  Screenshots at 1400×1000 (into
    $CONSOLE_SHOTS, when set: docs/ keeps them)."""
    import os
    from pathlib import Path

    from coalition_fleet.allocation.documents import schema

    c, console, fleet, rec = live
    shots = Path(os.environ.get("CONSOLE_SHOTS") or tmp_path)
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(console.url)
    for aid, _ in FLEET.agents():
        page.wait_for_selector(f'#map [data-robot="{aid}"][data-state="online"]',
                               timeout=30_000)
    assert wait(lambda: c.plan.message and c.plan.message.get("coalitions") and
                not c.plan.message.get("improving"), 30)
    # the priority control offers exactly the schema's priorities
    enum = schema("task-request")["properties"]["priority"]["enum"]
    page.wait_for_function(f"() => document.querySelectorAll('#task-priority option')"
                           f".length === {len(enum)}", timeout=10_000)
    assert page.eval_on_selector_all("#task-priority option", "os => os.map(o => o.value)") \
        == enum
    # "strategies of" copies a library task's strategies into the field
    page.wait_for_selector("#task-reuse option[value=move_debris]", state="attached",
                           timeout=20_000)
    page.select_option("#task-reuse", "move_debris")
    copied = json.loads(page.input_value("#task-strategies"))
    assert len(copied) == len(LIBRARY.tasks[0].requirements) and \
        len(copied[0]) == len(LIBRARY.traits)
    # the form: a name, its strategies, the highest priority, a deadline, a click on the map
    page.fill("#task-name", "survey")
    page.fill("#task-strategies", json.dumps(SURVEY))
    page.select_option("#task-priority", enum[-1])
    page.fill("#task-deadline", "2031-01-02T03:04")
    # where the map is, read in one call (it is drawn anew with each change; its place holds)
    x, y, w, h = page.evaluate("() => { const r = document.querySelector('#map svg.map')"
                               ".getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; }")
    page.mouse.click(x + w * 0.8, y + h * 0.2)
    page.wait_for_selector("#map [data-picked]")
    where = page.inner_text("#task-where")
    lat, lon = (float(v) for v in where.removeprefix("at ").split(", "))
    before = c.plan.number
    page.click("#task-submit")
    page.wait_for_selector("#task-result.ok:has-text('submitted survey')", timeout=20_000)
    page.wait_for_selector('#timeline li[data-task="survey"][data-state="queued"]',
                           timeout=20_000)
    # the coordinator took it where it was clicked, and a plan gives it its coalition
    site = next(t for t in c.tasks if t.name == "survey")
    assert abs(site.location["lat"] - lat) < 1e-5 and abs(site.location["lon"] - lon) < 1e-5
    assert wait(lambda: c.plan.number > before and "survey" in c.plan.assignments.values(),
                30)
    active = page.locator('#timeline li[data-task="survey"][data-state="active"]').first
    active.wait_for(timeout=20_000)
    held = sorted(a for a, t in c.plan.assignments.items() if t == "survey")
    life = next(d for d in console.snapshot()["task_lives"] if d["task"] == "survey")
    assert life["state"] == "active" and sorted(life["coalition"]) == held
    assert life["priority"] == enum[-1] and life["deadline"] is not None
    assert all(a in active.inner_text() for a in held), active.inner_text()
    card = page.locator('#tasks [data-task="survey"]')
    card.locator(".life[data-life=active]").wait_for(timeout=20_000)
    page.wait_for_selector('#map [data-site="survey"]', timeout=20_000)
    page.screenshot(path=str(shots / "console-task-active-1400x1000.png"))
    assert _png_size(shots / "console-task-active-1400x1000.png") == (1400, 1000)
    # a request the service refuses: one line, under the form
    page.fill("#task-name", TASKS[0].name)  # a live task already
    page.fill("#task-strategies", "")
    page.click("#task-submit")
    page.wait_for_selector("#task-result.bad", timeout=20_000)
    refusal = page.inner_text("#task-result")
    assert "exists already" in refusal and "\n" not in refusal, refusal
    # cancelled from its card: the timeline says so, with how long it was active
    card.locator("button[data-cancel]").click()
    page.wait_for_selector('#timeline li[data-task="survey"][data-state="cancelled"]',
                           timeout=20_000)
    assert "s active" in page.inner_text(
        '#timeline li[data-task="survey"][data-state="cancelled"]')
    page.wait_for_selector("#tasks-ended:has-text('survey cancelled')", timeout=20_000)
    assert wait(lambda: "survey" not in c.plan.assignments.values(), 30)
    page.screenshot(path=str(shots / "console-task-cancelled-1400x1000.png"))
    assert errors == []
    page.close()


def test_the_console_keeps_each_task_s_life_bounded_and_tells_it_with_its_times():
    """task_state/1 off the bus (decoded and checked as every message): each task's latest
    life in the snapshot, each change a timeline entry marked with its task and state, with
    how long it waited or ran; the same message again adds nothing; at most MAX_TASK_LIVES
    lives, the ended ones forgotten before any live one."""
    from coalition_fleet.console import server
    from coalition_fleet.protocol import Keys, encode

    console = server.Console("robotarium")  # not started: fed as its thread would be
    keys = Keys("robotarium")

    def state(task: str, st: str, **kw) -> None:
        msg = {"schema": "task_state/1", "task": task, "state": st, "why": kw.pop("why", ""),
               "source": "request", "priority": "normal", "request_id": f"r-{task}",
               "submitted": 100.0, "started": None, "ended": None, "coalition": [],
               "deadline": None, **kw}
        console._on_sample(keys.task_state(task), encode(msg), True)

    state("survey", "queued", why="submitted")
    state("survey", "queued", why="submitted")  # again: nothing new
    state("survey", "active", started=102.5, coalition=["aerial-1", "aerial-2"])
    state("survey", "completed", started=102.5, ended=132.5, why="reported by aerial-1")
    entries = [e for e in console.snapshot()["timeline"] if e["kind"] == "task"]
    assert [(e["task"], e["state"]) for e in entries] == \
        [("survey", "queued"), ("survey", "active"), ("survey", "completed")]
    assert entries[0]["text"] == "survey queued (priority normal): submitted"
    assert entries[1]["text"] == "survey active: aerial-1, aerial-2 (after 2.5 s queued)"
    assert entries[2]["text"] == "survey completed after 30.0 s active: reported by aerial-1"
    lives = console.snapshot()["task_lives"]
    assert [(d["task"], d["state"], d["ended"]) for d in lives] == [("survey", "completed",
                                                                     132.5)]
    state("live", "queued")
    for k in range(server.MAX_TASK_LIVES + 5):
        state(f"t{k}", "cancelled", ended=101.0)
    lives = {d["task"]: d for d in console.snapshot()["task_lives"]}
    assert len(lives) == server.MAX_TASK_LIVES and "live" in lives and "survey" not in lives
    assert console.rejections.total == 0
    console._on_sample(keys.task_state("bad"), b"\x93garbage", True)  # counted, not kept
    assert console.rejections.total == 1 and "bad" not in {
        d["task"] for d in console.snapshot()["task_lives"]}
