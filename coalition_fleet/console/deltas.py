"""What changed between two console snapshots, so that a page gets a snapshot once and then
only changes (issue 18: whole snapshots were 15-19 KB each at 13 robots, at 25 a second while
re-planning, and would not hold at 1,000 robots).

A delta is a JSON object:

    {"version": new version, "from": the version it applies to,
     "set": {key: value, ...},                  top-level keys whose value changed
     "agents": {"put": [agent, ...],            rows added or replaced (whole)
                "patch": {id: {field: value}},  rows changed: their changed fields
                "drop": [id, ...]},             rows gone
     "timeline": [entry, ...]}                  entries newer than the old snapshot's last

`apply(snapshot, delta)` gives the new snapshot again (agents sorted by id, the timeline
cut to its last TIMELINE entries), which the page's `applyDelta` mirrors.  Pure: dicts in,
dicts out.
"""

from __future__ import annotations

import copy

TIMELINE = 150  # entries a snapshot carries (server.Console.snapshot)
BY_ROW = {"agents": "id"}  # lists of records diffed row by row, keyed by this field
APPENDED = {"timeline": "seq"}  # lists that only grow at the end, ordered by this field
FIXED = ("version",)


def diff(old: dict, new: dict) -> dict:
    """The delta that turns snapshot `old` into snapshot `new`."""
    out: dict = {"version": new["version"], "from": old["version"], "set": {}}
    for key, value in new.items():
        if key in FIXED:
            continue
        if key in BY_ROW:
            rows = _rows(old.get(key, []), value, BY_ROW[key])
            if rows["put"] or rows["patch"] or rows["drop"]:
                out[key] = rows
        elif key in APPENDED:
            field = APPENDED[key]
            last = old[key][-1][field] if old.get(key) else -1
            added = [e for e in value if e[field] > last]
            if added:
                out[key] = added
        elif old.get(key) != value:
            out["set"][key] = value
    return out


def _rows(old: list[dict], new: list[dict], field: str) -> dict:
    """Rows added, changed (only their changed fields: a robot that moved costs its pose,
    not its row) and gone.  A row that lost a field is sent whole, under "put"."""
    before = {r[field]: r for r in old}
    after = {r[field]: r for r in new}
    put, patch = [], {}
    for k, r in after.items():
        b = before.get(k)
        if b is None or not set(b) <= set(r):
            put.append(r)
        elif b != r:
            patch[k] = {f: r.get(f) for f in set(r) | set(b) if r.get(f) != b.get(f)}
    return {"put": put, "patch": patch, "drop": sorted(k for k in before if k not in after)}


def apply(snapshot: dict, delta: dict) -> dict:
    """`snapshot` (at version delta["from"]) with `delta` applied; ValueError if it is for
    another version."""
    if snapshot["version"] != delta["from"]:
        raise ValueError(f"a delta from version {delta['from']} cannot apply to version "
                         f"{snapshot['version']}")
    out = copy.deepcopy(snapshot)
    out["version"] = delta["version"]
    out.update(copy.deepcopy(delta["set"]))
    for key, field in BY_ROW.items():
        if key in delta:
            rows = {r[field]: r for r in out.get(key, [])}
            for k in delta[key]["drop"]:
                rows.pop(k, None)
            rows.update({r[field]: copy.deepcopy(r) for r in delta[key]["put"]})
            for k, fields in delta[key]["patch"].items():
                rows[k] = {**rows[k], **copy.deepcopy(fields)}
            out[key] = [rows[k] for k in sorted(rows)]
    for key in APPENDED:
        if key in delta:
            out[key] = (out.get(key, []) + copy.deepcopy(delta[key]))[-TIMELINE:]
    return out
