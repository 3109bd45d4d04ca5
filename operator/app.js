// The operator console's page: renders the state the console pushes (server-sent events from
// /api/events: a snapshot, then deltas, coalition_fleet/console/deltas.py), posts
// demonstrations to /api/demonstration, and task requests to /api/tasks and
// /api/tasks/cancel (the console sends them on to the coordinator's task service).
// Everything that came from the bus is inserted as text, never as markup.
"use strict";

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c);
  return e;
}

function svg(tag, attrs = {}) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}

const fmt = (v) => (v === null || v === undefined ? "–" : Number(v).toPrecision(3).replace(/\.?0+$/, ""));

// ------------------------------------------------------------------ header
const COORDINATOR = { up: ["coordinator up", "ok"], stopped: ["coordinator stopped", "bad"],
  none: ["no coordinator", "bad"] };

function renderHeader(s) {
  $("fleet").textContent = s.fleet;
  // a console older than coordinator_state sends only `coordinator`
  const cs = s.coordinator_state || (s.coordinator ? "up" : "none");
  const [text, cls] = COORDINATOR[cs] || COORDINATOR.none;
  const c = $("coordinator");
  c.textContent = text;
  c.className = "badge " + cls;
  c.dataset.state = cs;
  const p = s.plan || {};
  const b = $("plan");
  if (!p.plan) { b.textContent = "no plan yet"; b.className = "badge"; return; }
  const coalitions = s.coalitions || [];
  const met = coalitions.length > 0 && coalitions.every((x) => x.met);
  b.textContent = `plan ${p.plan}: ${p.status}${p.relaxed ? ", relaxed" : ""}` +
    (p.status === "empty" ? " (no robots or no tasks)" : "") +
    (cs === "up" ? "" : " (the last before the coordinator stopped)");
  // green only for a plan in force that meets every task; the last plan of a stopped
  // coordinator is history (grey), an empty or short one a warning
  b.className = "badge " + (cs !== "up" ? "stale" : met && !p.relaxed ? "ok" : "warn");
}

function renderStopped(why) {
  // the console went away (it said so, or the stream broke): nothing shown is known to hold
  const bus = $("bus");
  bus.textContent = why;
  bus.className = "badge bad";
  for (const id of ["coordinator", "plan"]) {
    const b = $(id);
    if (b.className.includes("ok") || b.className.includes("warn")) b.className = "badge stale";
  }
  if ($("coordinator").dataset.state === "up") $("coordinator").textContent = "coordinator: unknown";
}

// ------------------------------------------------------------------ fleet
function vehicleText(v) {
  if (!v) return "";
  const m = v.mission || {};
  let t = v.link || "waiting";
  if (m.state && m.state !== "none") t += ` · mission ${m.state}` + (m.task ? ` (${m.task})` : "");
  if (m.state === "refused" && m.result) t += ` ${m.result}`;
  if (v.current !== null && v.current !== undefined) t += ` · item ${v.current}`;
  return t;
}

let agentsShown = "";

function renderAgents(s) {
  // the table leaves poses out: a fleet on the move changes its map, not its rows
  const key = JSON.stringify(s.agents, (k, v) => (k === "pose" || k === "position" ? undefined : v));
  if (key === agentsShown) return;
  agentsShown = key;
  const body = $("agents").tBodies[0];
  body.replaceChildren();
  const bySpecies = new Map();
  for (const a of s.agents) {
    const k = a.species || "(not advertised)";
    if (!bySpecies.has(k)) bySpecies.set(k, []);
    bySpecies.get(k).push(a);
  }
  for (const [species, agents] of [...bySpecies.entries()].sort()) {
    const online = agents.filter((a) => a.online).length;
    body.append(el("tr", { class: "species-head" },
      el("td", { colspan: "5", text: `${species}: ${online} online of ${agents.length}` })));
    for (const a of agents) {
      const traits = Object.entries(a.traits || {}).map(([k, v]) => `${k} ${fmt(v)}`).join(" · ");
      const state = a.online ? "online" : "lost";
      const row = el("tr", { class: state, "data-agent": a.id },
        el("td", { text: a.id }), el("td", { text: species }), el("td", { class: "num", text: traits }),
        el("td", {}, el("span", { class: "state " + state, text: state })),
        el("td", { class: "mavlink", text: vehicleText(a.vehicle) }));
      body.append(row);
    }
  }
}

function renderOutdated(s) {
  // robots heard on an older bus protocol: told by the coordinator which one the fleet speaks
  const out = Object.entries(s.outdated || {}).sort();
  const p = $("outdated");
  p.hidden = out.length === 0;
  p.textContent = out.length === 0 ? "" : "Outdated: " +
    out.map(([id, v]) => `${id} (protocol ${v})`).join(", ") +
    " — told which protocol the fleet speaks (docs/protocol.md, Versions)";
}

// ------------------------------------------------------------------ tasks
const clock = (t) => (t === null || t === undefined ? "" : new Date(t * 1000).toLocaleTimeString());
const ENDED = ["completed", "failed", "cancelled"];

function lifeLine(life) {
  // a task's life from its task_state/1: its state, priority and times
  const p = el("p", { class: "life", "data-life": life.state },
    el("span", { class: "task-state " + life.state, text: life.state }));
  const parts = [life.source === "request" ? `${life.priority}, submitted ${clock(life.submitted)}` : "tasks file"];
  if (life.started) parts.push(`started ${clock(life.started)}`);
  if (life.ended) parts.push(`${life.state} ${clock(life.ended)}`);
  if (life.deadline) parts.push(`deadline ${clock(life.deadline)}`);
  p.append(document.createTextNode(" " + parts.join(" · ")));
  return p;
}

let tasksShown = "";

function renderTasks(s) {
  // drawn anew only when what the cards show changed: not with every pose, so a card's
  // Cancel button stays the same element under the pointer between press and release
  const key = JSON.stringify([s.tasks, s.coalitions, s.explanation, s.progress, s.task_lives]);
  if (key === tasksShown) return;
  tasksShown = key;
  const box = $("tasks");
  box.replaceChildren();
  const lives = new Map((s.task_lives || []).map((l) => [l.task, l]));
  const expl = s.explanation || {};
  $("summary").textContent = expl.summary || "";
  const why = new Map((expl.tasks || []).map((t) => [t.task, t]));
  const coalitions = new Map((s.coalitions || []).map((c) => [c.task, c]));
  for (const task of s.tasks) {
    const c = coalitions.get(task.name);
    const card = el("div", { class: "task", "data-task": task.name });
    let head = task.name;
    if (task.state && task.state !== "active") head += ` (${task.state})`;
    const badges = el("span");
    if (c && c.strategy !== null && c.strategy !== undefined) {
      const needs = Object.entries(c.required || {}).filter(([, v]) => v > 0).map(([k, v]) => `${k} ${fmt(v)}`).join(" · ");
      badges.append(el("span", { class: "badge", text: `strategy ${c.strategy}`, title: `needs ${needs}` }));
      const p = (s.progress || {})[task.name];
      if (p !== undefined) badges.append(el("span", { class: "badge", "data-progress": String(p), text: `${Math.round(100 * p)} % done` }));
      badges.append(el("span", { class: "badge " + (c.met ? "ok" : "warn"),
        text: c.met ? "requirements met" : "relaxed" }));
    }
    const life = lives.get(task.name);
    const live = life ? !ENDED.includes(life.state) : task.state === "active";
    card.append(el("h3", { text: head + " " }, badges));
    const cancel = live ? el("button", { type: "button", class: "cancel", "data-cancel": task.name, text: "Cancel" }) : null;
    if (life || cancel) {
      const line = life ? lifeLine(life) : el("p", { class: "life" });
      if (cancel) line.prepend(cancel);
      card.append(line);
    }
    if (!c) { card.append(el("p", { class: "muted", text: "no coalition" })); box.append(card); continue; }
    card.append(el("p", { class: "members", text: "members: " + ((c.members || []).join(", ") || "none") }));
    if (c.required) {
      const bars = el("div", { class: "bars" });
      for (const t of Object.keys(c.required)) {
        const req = c.required[t], got = (c.provided || {})[t] || 0;
        // short by the plan's own rule: its shortfall, never a tolerance of the page's (a copy
        // disagreed with the plan at the edge); a coordinator too old to send one: short only
        // where the coalition is not met and the trait is below its requirement
        const short = c.shortfall ? (c.shortfall[t] || 0) > 0 : !c.met && got < req;
        const top = Math.max(req, got, 1e-9);
        const bar = el("div", { class: "bar", "data-trait": t,
          title: `${t}: required ${fmt(req)}, provided ${fmt(got)}` });
        const p = el("div", { class: "provided" + (short ? " short" : "") });
        p.style.width = `${(100 * got) / top}%`;
        const r = el("div", { class: "required" });
        r.style.left = `calc(${(100 * req) / top}% - 1px)`;
        bar.append(p, r);
        bars.append(el("span", { text: t }), bar, el("span", { class: "num", text: `${fmt(got)} / ${fmt(req)}` }));
      }
      card.append(bars);
    }
    const w = why.get(task.name);
    if (w) {
      const parts = [];
      const alts = (w.alternatives || []).filter((a) => a.extra_cost !== null && a.extra_cost !== undefined);
      if (alts.length) parts.push(alts.map((a) => `strategy ${a.strategy} would cost ${fmt(a.extra_cost)} more`).join("; "));
      if (w.short && Object.keys(w.short).length) parts.push("short of " + Object.entries(w.short).map(([k, v]) => `${k} by ${fmt(v)}`).join(", "));
      if (w.binding && w.binding.length) parts.push("binding: " + w.binding.join(", "));
      if (parts.length) card.append(el("p", { class: "explanation muted", text: parts.join(". ") }));
    }
    box.append(card);
  }
  // requested tasks that ended and left the task set: the last few, with their times
  const shown = new Set(s.tasks.map((t) => t.name));
  const ended = (s.task_lives || []).filter((l) => ENDED.includes(l.state) && !shown.has(l.task))
    .sort((a, b) => (b.ended || 0) - (a.ended || 0)).slice(0, 5);
  $("tasks-ended").textContent = ended.length ? "ended: " + ended.map((l) =>
    `${l.task} ${l.state} ${clock(l.ended)}` + (l.started ? ` (active ${fmt(l.ended - l.started)} s)` : "")).join(" · ") : "";
}

async function postJSON(path, body) {
  const r = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body) });
  let reply = {};
  try { reply = await r.json(); } catch (e) { /* not JSON: the status says it */ }
  if (!r.ok) throw new Error(reply.error || r.statusText || `HTTP ${r.status}`);
  return reply;
}

async function cancelTask(ev) {
  const b = ev.target.closest("button[data-cancel]");
  if (!b) return;
  const out = $("task-result");
  b.disabled = true;
  try {
    const t = await postJSON("/api/tasks/cancel", { name: b.dataset.cancel });
    out.className = "ok";
    out.textContent = `${t.task}: ${t.state}`;
  } catch (e) {
    out.className = "bad";
    out.textContent = `not cancelled: ${e.message}`;
    b.disabled = false;
  }
}

// ------------------------------------------------------------------ the task form
// Priorities come from the service's schema (the snapshot's task_service), so one added
// there appears here; "strategies of" copies a library task's strategies into the field.
let priorityKey = "", reuseKey = "";
let picked = null; // {lat, lon}: where the operator clicked the map

function renderTaskForm(s) {
  const svc = s.task_service || { priorities: ["normal"], default_priority: "normal" };
  const pk = JSON.stringify(svc.priorities);
  if (pk !== priorityKey) {
    priorityKey = pk;
    const sel = $("task-priority"), was = sel.value;
    sel.replaceChildren(...svc.priorities.map((p) => el("option", { value: p, text: p })));
    sel.value = svc.priorities.includes(was) ? was : svc.default_priority;
  }
  const lib = s.library;
  const rk = lib ? JSON.stringify(lib.tasks.map((t) => t.name)) : "";
  if (lib && rk !== reuseKey) {
    reuseKey = rk;
    const sel = $("task-reuse"), was = sel.value;
    sel.replaceChildren(el("option", { value: "", text: "(give them below)" }),
      ...lib.tasks.map((t) => el("option", { value: t.name, text: t.name })));
    sel.value = was;
    $("task-strategies").placeholder = `[[${lib.traits.join(", ")}], …]; empty: the library's task of that name`;
  }
}

function reuseStrategies() {
  const name = $("task-reuse").value;
  const t = state && state.library && state.library.tasks.find((x) => x.name === name);
  $("task-strategies").value = t ? JSON.stringify(t.strategies) : "";
}

function pick(ev) {
  const m = ev.target.closest("svg.map");
  if (!m || !mapView) return;
  const r = m.getBoundingClientRect();
  const x = ((ev.clientX - r.left) * mapView.W) / r.width, y = ((ev.clientY - r.top) * mapView.H) / r.height;
  picked = mapView.invert(x, y);
  $("task-where").textContent = `at ${picked.lat.toFixed(5)}, ${picked.lon.toFixed(5)}`;
  if (state) renderMap(state);
}

let requestId = null; // kept until answered: a click again is the same request

async function submitTask(ev) {
  ev.preventDefault();
  const out = $("task-result");
  out.className = "";
  const doc = { name: $("task-name").value.trim(), priority: $("task-priority").value };
  try {
    const raw = $("task-strategies").value.trim();
    if (raw) {
      try { doc.strategies = JSON.parse(raw); } catch (e) { throw new Error("strategies must be JSON: [[v, …], …]"); }
    }
    if (picked) doc.location = { lat: picked.lat, lon: picked.lon };
    const dl = $("task-deadline").value;
    if (dl) doc.deadline = new Date(dl).getTime() / 1000;
    requestId = requestId || (crypto.randomUUID ? crypto.randomUUID() : `${Date.now()}-${Math.random()}`);
    doc.request_id = requestId;
    out.textContent = "submitting…";
    $("task-submit").disabled = true;
    const t = await postJSON("/api/tasks", doc);
    requestId = null;
    out.className = "ok";
    out.textContent = `submitted ${t.task}: ${t.state}`;
  } catch (e) {
    requestId = null;
    out.className = "bad";
    out.textContent = `refused: ${e.message}`;
  } finally {
    $("task-submit").disabled = false;
  }
}

// ------------------------------------------------------------------ library
let libraryShown = null;

function dendrogram(d) {
  const xs = d.icoord.flat(), ys = d.dcoord.flat();
  const W = 400, H = 170, pad = 14;
  const x0 = Math.min(...xs), x1 = Math.max(...xs);
  const y1 = Math.max(...ys, d.cut) * 1.1 || 1;
  const X = (x) => pad + ((x - x0) / Math.max(x1 - x0, 1e-9)) * (W - 2 * pad);
  const Y = (y) => H - 18 - (y / y1) * (H - 28);
  const s = svg("svg", { class: "dendrogram", viewBox: `0 0 ${W} ${H}`, role: "img" });
  d.icoord.forEach((ic, i) => {
    const pts = ic.map((x, j) => `${X(x)},${Y(d.dcoord[i][j])}`).join(" ");
    s.append(svg("polyline", { points: pts }));
  });
  s.append(svg("line", { class: "cut", x1: 0, x2: W, y1: Y(d.cut), y2: Y(d.cut) }));
  d.labels.forEach((label, i) => {
    const t = svg("text", { x: X(5 + 10 * i), y: H - 4, "text-anchor": "middle" });
    t.textContent = label;
    s.append(t);
  });
  return s;
}

function renderLibrary(s) {
  const lib = s.library;
  const key = lib && JSON.stringify([lib.traits, lib.tasks]);
  if (!lib || libraryShown === key) return;
  const box = $("library");
  box.replaceChildren();
  const learning = lib.learning || {};
  if (learning.method) {
    box.append(el("p", { class: "muted", text: `learned: ${learning.method}, ${learning.linkage} linkage` }));
  }
  for (const task of lib.tasks) {
    const card = el("div", { class: "task", "data-library-task": task.name });
    const n = (learning.n_demonstrations || {})[task.name];
    card.append(el("h3", { text: `${task.name}: ${task.strategies.length} strategies` + (n ? ` from ${n} demonstrations` : "") }));
    const t = el("table");
    t.append(el("tr", {}, el("th", { text: "strategy" }), ...lib.traits.map((x) => el("th", { text: x })), el("th", { text: "support" })));
    task.strategies.forEach((row, r) => {
      t.append(el("tr", {}, el("td", { text: String(r) }), ...row.map((v) => el("td", { class: "num", text: fmt(v) })),
        el("td", { class: "num", text: task.support ? String(task.support[r]) : "" })));
    });
    card.append(t);
    const d = (lib.dendrograms || {})[task.name];
    if (d) card.append(dendrogram(d));
    else card.append(el("p", { class: "muted", text: "no dendrogram (hand-written or a single demonstration)" }));
    box.append(card);
  }
  libraryShown = key;
}

// ------------------------------------------------------------------ timeline
function renderTimeline(s) {
  const list = $("timeline");
  list.replaceChildren();
  for (const e of [...s.timeline].reverse()) {
    const bad = (e.kind === "mission" && /refused|failed|lost/.test(e.text)) ||
      (e.kind === "task" && (e.state === "failed" || e.state === "cancelled"));
    const t = new Date(e.t * 1000).toLocaleTimeString();
    const about = e.task ? { "data-task": e.task, "data-state": e.state } : {};
    list.append(el("li", { "data-kind": e.kind, ...about }, el("time", { text: t }),
      el("span", { class: "kind " + (bad ? "mission-bad" : e.kind === "task" ? "task-life" : e.kind), text: e.kind }),
      document.createTextNode(e.text)));
  }
}

// ------------------------------------------------------------------ demonstrations
let gridKey = "";

function renderDemoGrid(s) {
  const team = Object.entries(s.team).map(([name, count]) => ({ name, count }));
  const species = team.map((t) => `${t.name}:${t.count}`).join(",");
  const key = species + "|" + s.tasks.map((t) => t.name).join(",");
  if (key === gridKey) return; // keep what the operator typed while the team holds
  gridKey = key;
  const grid = $("demo-grid");
  grid.tHead.replaceChildren(el("tr", {}, el("th", { text: "task" }),
    ...team.map((t) => el("th", { text: `${t.name} (${t.count})` }))));
  const body = grid.tBodies[0];
  body.replaceChildren();
  for (const task of s.tasks) {
    body.append(el("tr", {}, el("td", { text: task.name }), ...team.map((t) => el("td", {},
      el("input", { type: "number", min: "0", max: String(t.count), value: "0",
        "data-task": task.name, "data-species": t.name, "aria-label": `${task.name} ${t.name}` })))));
  }
}

async function saveDemonstration(ev) {
  ev.preventDefault();
  const assignment = {};
  for (const input of $("demo-grid").querySelectorAll("input")) {
    const n = parseInt(input.value || "0", 10);
    if (!n) continue;
    const task = input.dataset.task;
    (assignment[task] = assignment[task] || {})[input.dataset.species] = n;
  }
  const out = $("demo-result");
  out.className = "";
  out.textContent = "saving…";
  try {
    const r = await fetch("/api/demonstration", {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ assignment, operator: $("operator").value || null }),
    });
    const reply = await r.json();
    if (!r.ok) throw new Error(reply.error || r.statusText);
    out.className = "ok";
    out.textContent = `saved: demonstration for ${reply.tasks.join(", ")}`;
  } catch (e) {
    out.className = "bad";
    out.textContent = `not saved: ${e.message}`;
  }
}

// ------------------------------------------------------------------ map
// Robots by species (lost ones grey), task sites with their coalitions, aerial missions'
// waypoints with the item being flown; plain SVG, projected equirectangularly (a site is a
// few hundred metres across).
const PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"];

function where(a) {
  if (a.pose) return a.pose;
  const p = a.vehicle && a.vehicle.position;
  return p || null;
}

// A species keeps its colour for the page's life: the first free one from its name's hash
// (by index in the sorted species, a species joining shifted every colour after it).
const COLOURS = new Map();

function speciesColour(sp) {
  if (!COLOURS.has(sp)) {
    let h = 0;
    for (const ch of sp) h = (h * 31 + ch.codePointAt(0)) >>> 0;
    const taken = new Set(COLOURS.values());
    let i = h % PALETTE.length;
    for (let k = 0; k < PALETTE.length && taken.has(PALETTE[i]); k++) i = (i + 1) % PALETTE.length;
    COLOURS.set(sp, PALETTE[i]);
  }
  return COLOURS.get(sp);
}

// Labels are placed so that none overlaps another: sites first, then robots, each at the
// first free place around its point; a robot whose every place is taken goes unlabelled
// (its dot's tooltip names it). Boxes are in the map's own units (its viewBox).
function placeLabels(m, labels) {
  const boxes = [...m.querySelectorAll("text.scale-label")].map((t) => {
    const b = t.getBBox();
    return { x: b.x, y: b.y, w: b.width, h: b.height };
  });
  const free = (b) => b.x >= 0 && b.y >= 0 && b.x + b.w <= 600 && b.y + b.h <= 360 &&
    boxes.every((o) => b.x >= o.x + o.w || o.x >= b.x + b.w || b.y >= o.y + o.h || o.y >= b.y + b.h);
  for (const { text, x, y, places } of labels) {
    const w = text.getComputedTextLength() + 1, h = 14; // the glyphs' whole box, and a margin
    let spot = null;
    for (const [dx, dy] of places(w)) {
      const b = { x: x + dx, y: y + dy - 11, w, h };
      if (free(b)) { spot = [x + dx, y + dy, b]; break; }
    }
    if (!spot) { text.remove(); continue; }
    text.setAttribute("x", spot[0]);
    text.setAttribute("y", spot[1]);
    boxes.push(spot[2]);
  }
}

let mapView = null; // the last map's projection, to place a click

function renderMap(s) {
  const box = $("map");
  const sites = s.tasks.filter((t) => t.location && t.location.lat !== undefined);
  const robots = s.agents.map((a) => [a, where(a)]).filter(([, p]) => p);
  const pts = [...sites.map((t) => t.location), ...robots.map(([, p]) => p)];
  for (const [a] of robots) for (const it of (a.vehicle && a.vehicle.items) || []) pts.push({ lat: it[0], lon: it[1] });
  if (picked) pts.push(picked);
  if (!pts.length) {
    mapView = null;
    box.replaceChildren(el("p", { class: "muted", text: "no positions yet: tasks without locations, robots without poses" }));
    return;
  }
  const W = 600, H = 360, pad = 28;
  const lat0 = pts.reduce((m, p) => m + p.lat, 0) / pts.length;
  const k = Math.cos((lat0 * Math.PI) / 180);
  const xs = pts.map((p) => p.lon * k), ys = pts.map((p) => p.lat);
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const span = Math.max(x1 - x0, y1 - y0, 2e-4); // degrees (of latitude), at least ~20 m
  const scale = Math.min(W - 2 * pad, H - 2 * pad) / span;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const X = (p) => W / 2 + (p.lon * k - cx) * scale;
  const Y = (p) => H / 2 - (p.lat - cy) * scale;
  mapView = { W, H, invert: (x, y) => ({ lat: cy - (y - H / 2) / scale, lon: ((x - W / 2) / scale + cx) / k }) };
  const m = svg("svg", { class: "map", viewBox: `0 0 ${W} ${H}`, role: "img", "aria-label": "map of the fleet" });
  // a scale bar: the largest round length under a fifth of the width
  const mPerPx = 110540 / scale;
  const bar = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000].filter((d) => d / mPerPx < W / 5).pop() || 1;
  m.append(svg("line", { class: "scale", x1: 10, x2: 10 + bar / mPerPx, y1: H - 10, y2: H - 10 }));
  const st = svg("text", { x: 12 + bar / mPerPx, y: H - 6, class: "scale-label" });
  st.textContent = `${bar} m`;
  m.append(st);
  const species = [...new Set(s.agents.map((a) => a.species || "?"))].sort();
  const colour = speciesColour;
  const siteOf = new Map(sites.map((t) => [t.name, t.location]));
  const taskOf = new Map();
  for (const c of s.coalitions || []) for (const id of c.members || []) taskOf.set(id, c.task);
  // coalitions: a thin line from each member to its task's site
  for (const [a, p] of robots) {
    const site = siteOf.get(taskOf.get(a.id));
    if (site) m.append(svg("line", { class: "assigned", x1: X(p), y1: Y(p), x2: X(site), y2: Y(site), "data-link": a.id }));
  }
  // aerial missions: their waypoints, the current item ringed
  for (const [a, p] of robots) {
    const v = a.vehicle;
    if (!v || !(v.items || []).length) continue;
    const items = v.items.map((it) => ({ lat: it[0], lon: it[1] }));
    m.append(svg("polyline", { class: "mission", points: [p, ...items].map((q) => `${X(q)},${Y(q)}`).join(" ") }));
    items.forEach((q, i) => {
      const current = v.current === i;
      m.append(svg("circle", { class: "waypoint" + (current ? " current" : ""), cx: X(q), cy: Y(q), r: current ? 7 : 3,
        "data-waypoint": `${a.id}:${i}`, ...(current ? { "data-current": "true" } : {}) }));
    });
  }
  const labels = [];
  for (const t of sites) {
    const p = t.location, c = (s.coalitions || []).find((x) => x.task === t.name);
    const g = svg("g", { class: "site", "data-site": t.name });
    g.append(svg("rect", { x: X(p) - 7, y: Y(p) - 7, width: 14, height: 14, class: c && c.met ? "met" : c ? "short" : "" }));
    const label = svg("text", { x: X(p) + 10, y: Y(p) - 8, class: "site-label" });
    const prog = (s.progress || {})[t.name];
    label.textContent = `${t.name}` + (c ? ` · ${(c.members || []).length} robots` : "") + (prog !== undefined ? ` · ${Math.round(100 * prog)} %` : "");
    g.append(label);
    m.append(g);
    labels.push({ text: label, x: X(p), y: Y(p), places: (w) => [[10, -8], [10, 16], [-10 - w, -8], [-10 - w, 16], [-w / 2, -12], [-w / 2, 22]] });
  }
  const labelled = robots.length <= 40;
  for (const [a, p] of robots) {
    const state = a.online ? "online" : "lost";
    const dot = svg("circle", { cx: X(p), cy: Y(p), r: 5, class: "robot " + state, fill: a.online ? colour(a.species || "?") : "#aab",
      "data-robot": a.id, "data-state": state, "data-species": a.species || "?" });
    const tip = svg("title");
    tip.textContent = `${a.id} (${a.species}) ${state}` + (taskOf.has(a.id) ? `, on ${taskOf.get(a.id)}` : "");
    dot.append(tip);
    m.append(dot);
    if (labelled) {
      const t = svg("text", { x: X(p) + 6, y: Y(p) + 12, class: "robot-label", "data-label": a.id });
      t.textContent = a.id;
      m.append(t);
      labels.push({ text: t, x: X(p), y: Y(p), places: (w) => [[7, 4], [-7 - w, 4], [-w / 2, -8], [-w / 2, 16], [7, 16], [7, -8], [-7 - w, 16], [-7 - w, -8]] });
    }
  }
  if (picked) {
    const g = svg("g", { class: "picked", "data-picked": `${picked.lat},${picked.lon}` });
    g.append(svg("circle", { cx: X(picked), cy: Y(picked), r: 8 }),
      svg("line", { x1: X(picked) - 11, x2: X(picked) + 11, y1: Y(picked), y2: Y(picked) }),
      svg("line", { x1: X(picked), x2: X(picked), y1: Y(picked) - 11, y2: Y(picked) + 11 }));
    m.append(g);
  }
  const swatch = (c) => { const i = el("i"); i.style.background = c; return i; }; // CSSOM: the CSP forbids style attributes
  const legend = el("p", { class: "legend" }, ...species.map((sp) => el("span", {}, swatch(colour(sp)), document.createTextNode(sp))),
    el("span", {}, swatch("#aab"), document.createTextNode("lost")));
  box.replaceChildren(m, legend);
  placeLabels(m, labels); // measured once drawn: the text's length is the browser's
}

// ------------------------------------------------------------------ deltas
function applyDelta(s, d) {
  const out = { ...s, ...d.set, version: d.version };
  if (d.agents) {
    const rows = new Map(s.agents.map((a) => [a.id, a]));
    for (const id of d.agents.drop) rows.delete(id);
    for (const a of d.agents.put) rows.set(a.id, a);
    for (const [id, fields] of Object.entries(d.agents.patch)) rows.set(id, { ...rows.get(id), ...fields });
    out.agents = [...rows.keys()].sort().map((id) => rows.get(id));
  }
  if (d.timeline) out.timeline = [...s.timeline, ...d.timeline].slice(-150);
  return out;
}

// ------------------------------------------------------------------ wiring
let state = null;
let drawing = false;

function later(s) {
  // deltas that arrive before the next frame are drawn once, in that frame
  state = s;
  if (drawing) return;
  drawing = true;
  requestAnimationFrame(() => { drawing = false; render(state); });
}

function render(s) {
  state = s;
  renderHeader(s);
  renderMap(s);
  renderAgents(s);
  renderOutdated(s);
  renderTasks(s);
  renderLibrary(s);
  renderTimeline(s);
  renderDemoGrid(s);
  renderTaskForm(s);
  document.body.dataset.version = s.version;
}

function connect() {
  const bus = $("bus");
  const events = new EventSource("/api/events");
  events.onopen = () => { bus.textContent = "live"; bus.className = "badge ok"; };
  events.addEventListener("snapshot", (m) => render(JSON.parse(m.data)));
  events.addEventListener("delta", (m) => {
    const d = JSON.parse(m.data);
    if (state && state.version === d.from) later(applyDelta(state, d));
    else fetch("/api/state").then((r) => r.json()).then(render); // cannot happen: resync
  });
  let closed = false; // the console said it stopped: not worth "reconnecting…"
  events.addEventListener("closed", () => { closed = true; renderStopped("console stopped"); });
  events.addEventListener("snapshot", () => { closed = false; });
  events.onerror = () => renderStopped(closed ? "console stopped" : "reconnecting…");
}

$("demonstrate").addEventListener("submit", saveDemonstration);
$("task-form").addEventListener("submit", submitTask);
$("task-reuse").addEventListener("change", reuseStrategies);
$("task-strategies").addEventListener("input", () => { $("task-reuse").value = ""; });
$("tasks").addEventListener("click", cancelTask);
$("map").addEventListener("click", pick);
fetch("/api/state").then((r) => r.json()).then(render).finally(connect);
