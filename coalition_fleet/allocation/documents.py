"""JSON documents ⇄ model records, validated against `schemas/` and then for meaning.

Every problem with an input becomes one `ValueError` with a one-line message that names the
document and the offending member (e.g. "problem: species[1].count: -1 is less than the
minimum of 0"), so the CLI can print it and exit with status 2.
"""

from __future__ import annotations

import copy
import json
import math
import re
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
from referencing import Registry, Resource

from coalition_fleet.allocation.model import Demonstration, StrategyLibrary, TaskStrategies, Team
from coalition_fleet.allocation.priorities import DEFAULT_PRIORITY, weights_and_must

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "schemas"  # the package copy of schemas/
KINDS = ("problem", "strategies", "demonstrations", "result",  # files
         "advertisement", "assignment", "ack", "task-status", "coalition", "plan",  # the bus
         "presence", "demonstration", "task-set", "mission", "explanation", "pose",
         "status",  # a reply
         "location-fix")  # derived from poses and task sites for Foxglove's Map panel


@cache
def _registry() -> Registry:
    resources = []
    for kind in KINDS:
        doc = json.loads((SCHEMA_DIR / f"{kind}.schema.json").read_text())
        resources.append((doc["$id"], Resource.from_contents(doc)))
    return Registry().with_resources(resources)


@cache
def schema(kind: str) -> dict:
    return json.loads((SCHEMA_DIR / f"{kind}.schema.json").read_text())


def bundled(kind: str) -> dict:
    """The schema of `kind` with every `$ref` into another schema file copied into its own
    `$defs` (named `<file kind>.<last pointer segment>`), so that it validates with nothing
    else at hand: what an MCAP log stores beside each channel, for readers that have only
    the log (a `demonstration/1` message once needed two other files)."""
    root = copy.deepcopy(schema(kind))
    defs: dict[str, Any] = {}  # what other files lend

    def resolve(of: str, pointer: str) -> Any:
        node: Any = schema(of)
        for part in [p for p in pointer.split("/") if p]:
            node = node[part.replace("~1", "/").replace("~0", "~")]
        return {k: v for k, v in node.items() if k not in ("$id", "$schema")}

    def rewrite(node: Any, within: str) -> Any:
        if isinstance(node, list):
            return [rewrite(v, within) for v in node]
        if not isinstance(node, dict):
            return node
        out = {k: rewrite(v, within) for k, v in node.items() if k != "$ref"}
        ref = node.get("$ref")
        if isinstance(ref, str):
            file, _, pointer = ref.partition("#")
            target = file.removesuffix(".schema.json") if file else within
            if target == kind:
                out["$ref"] = "#" + pointer  # the root's own definitions stay where they are
            else:
                name = f"{target}.{pointer.rstrip('/').split('/')[-1] or target}"
                if name not in defs:
                    defs[name] = {}  # taken before the copy: a cycle ends here
                    defs[name] = rewrite(resolve(target, pointer), target)
                out["$ref"] = f"#/$defs/{name}"
        return out

    body = rewrite({k: v for k, v in root.items() if k != "$defs"}, kind)
    own = {k: rewrite(v, kind) for k, v in schema(kind).get("$defs", {}).items()}
    return {**body, "$defs": {**own, **defs}}


def _pattern(validator, pattern: str, instance, schema):
    """`pattern` as JSON Schema means it (ECMA 262): `$` is the end of the string, where
    Python's `$` also matches before a final newline ("ground-1\\n" passed as a name)."""
    if validator.is_type(instance, "string") and \
            not re.search(re.sub(r"(?<!\\)\$$", r"\\Z", pattern), instance):
        yield jsonschema.ValidationError(f"{instance!r} does not match {pattern!r}")


@cache
def _validator(kind: str):
    cls = jsonschema.validators.validator_for(schema(kind))
    cls = jsonschema.validators.extend(cls, {"pattern": _pattern})
    return cls(schema(kind), registry=_registry())


MAX_REASON = 300  # characters: a reason quotes what was sent, it does not repeat it
MAX_DOCUMENT_BYTES = 16 * 1024 * 1024  # a JSON file (docs/limits.md); the bus caps at 64 KiB


def one_line(reason: str) -> str:
    """A reason as one short line, whatever names and values it quotes."""
    reason = " ".join(reason.splitlines())
    return reason if len(reason) <= MAX_REASON else reason[:MAX_REASON - 1] + "…"


def _path(parts) -> str:
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:  # names with line breaks or other unprintables are quoted
            p = p if isinstance(p, str) and p.isprintable() and p else repr(p)
            out += f".{p}" if out else p
    return out


def validate(doc: Any, kind: str) -> None:
    """Schema check first (shape and ranges), then values JSON cannot rule out (NaN, ±inf,
    integers beyond 64 bits)."""
    if not isinstance(doc, dict):
        raise ValueError(f"{kind}: expected a JSON object, got {type(doc).__name__}")
    _sizes_first(doc, kind)
    try:
        _finite(doc, kind, [])
        error = jsonschema.exceptions.best_match(_validator(kind).iter_errors(doc))
    except RecursionError:
        raise ValueError(f"{kind}: nested too deeply") from None
    if error is not None:
        where = _path(error.absolute_path)
        raise ValueError(one_line(f"{kind}: {where + ': ' if where else ''}{error.message}"))


def _sizes_first(doc: dict, kind: str) -> None:
    """The schema's maxItems on top-level arrays, checked before anything walks them: a
    million tasks took 14 s of schema validation to end in a 10 MB error line."""
    for key, sub in schema(kind).get("properties", {}).items():
        limit, value = sub.get("maxItems"), doc.get(key)
        if limit is not None and isinstance(value, list) and len(value) > limit:
            raise ValueError(f"{kind}: {key}: {len(value)} items, at most {limit} are allowed "
                             "(docs/limits.md)")


def _finite(value: Any, kind: str, at: list) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(one_line(f"{kind}: {_path(at)}: {value} is not a finite number"))
    if isinstance(value, int) and not isinstance(value, bool) and \
            not -2**63 <= value < 2**63:
        raise ValueError(one_line(f"{kind}: {_path(at)}: integer beyond 64 bits"))
    if isinstance(value, dict):
        for k, v in value.items():
            _finite(v, kind, at + [k])
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _finite(v, kind, at + [i])


def load_json(path: str | Path) -> Any:
    """Read a JSON file; unreadable or malformed files become one-line ValueErrors."""
    try:
        size = Path(path).stat().st_size
        if size > MAX_DOCUMENT_BYTES:
            raise ValueError(f"{path}: {size} bytes, at most {MAX_DOCUMENT_BYTES} are allowed "
                             "(docs/limits.md)")
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ValueError(f"{path}: cannot read: {reason}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc.msg} (line {exc.lineno}, column "
                         f"{exc.colno})") from None
    except RecursionError:
        raise ValueError(f"{path}: not valid JSON: nested too deeply") from None
    except ValueError as exc:  # an integer of thousands of digits
        raise ValueError(one_line(f"{path}: not valid JSON: {exc}")) from None


def _unique(names: list[str], what: str, kind: str) -> None:
    seen = set()
    for n in names:
        if n in seen:
            raise ValueError(f"{kind}: duplicate {what} name {n!r}")
        seen.add(n)


def _team(species: list[dict], traits: tuple[str, ...], kind: str, at: str) -> Team:
    _unique([s["name"] for s in species], "species", kind)
    for i, s in enumerate(species):
        if len(s["traits"]) != len(traits):
            raise ValueError(f"{kind}: {at}species[{i}].traits has {len(s['traits'])} values, "
                             f"expected {len(traits)} (one per trait)")
    return Team(tuple(s["name"] for s in species), traits,
                np.array([s["traits"] for s in species], float),
                np.array([int(s["count"]) for s in species], np.int64))


def _tasks(tasks: list[dict], traits: tuple[str, ...], kind: str) -> tuple[TaskStrategies, ...]:
    _unique([t["name"] for t in tasks], "task", kind)
    out = []
    for i, t in enumerate(tasks):
        for j, y in enumerate(t["strategies"]):
            if len(y) != len(traits):
                raise ValueError(f"{kind}: tasks[{i}].strategies[{j}] has {len(y)} values, "
                                 f"expected {len(traits)} (one per trait)")
        P = len(t["strategies"])
        support = tuple(int(c) for c in t.get("support", ()))
        if support and len(support) != P:
            raise ValueError(f"{kind}: tasks[{i}].support has {len(support)} values, "
                             f"expected {P} (one per strategy)")
        spread = t.get("spread")
        if spread is not None and (len(spread) != P or any(len(v) != len(traits) for v in spread)):
            raise ValueError(f"{kind}: tasks[{i}].spread must be {P} vectors of {len(traits)}")
        out.append(TaskStrategies(t["name"], np.array(t["strategies"], float), support,
                                  None if spread is None else np.array(spread, float)))
    return tuple(out)


def parse_problem(doc: Any) -> tuple[Team, StrategyLibrary, str, float]:
    """A problem document as (team, strategy library, mode, time limit)."""
    validate(doc, "problem")
    traits = tuple(doc["traits"])
    team = _team(doc["species"], traits, "problem", "")
    library = StrategyLibrary(traits, _tasks(doc["tasks"], traits, "problem"))
    return team, library, doc.get("mode", "auto"), float(doc.get("time_limit_s", 10.0))


def parse_priorities(doc: Any) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """A problem document's (weights, must flags, objective) for `allocate`: from each task's
    optional priority and weight (None where they change nothing) and the optional objective.
    The document is validated first, as by `parse_problem`."""
    validate(doc, "problem")
    tasks = doc["tasks"]
    weights, must = weights_and_must([t.get("priority", DEFAULT_PRIORITY) for t in tasks],
                                     [t.get("weight") for t in tasks])
    return weights, must, doc.get("objective", "mismatch")


def parse_strategies(doc: Any) -> StrategyLibrary:
    validate(doc, "strategies")
    traits = tuple(doc["traits"])
    return StrategyLibrary(traits, _tasks(doc["tasks"], traits, "strategies"),
                           dict(doc.get("learning", {})))


def parse_demonstrations(doc: Any) -> tuple[tuple[str, ...], tuple[str, ...], list[Demonstration]]:
    """(traits, task names, demonstrations); checks each assignment against its own team."""
    kind = "demonstrations"
    validate(doc, kind)
    traits, tasks = tuple(doc["traits"]), tuple(doc["tasks"])
    out = []
    for i, d in enumerate(doc["demonstrations"]):
        team = _team(d["species"], traits, kind, f"demonstrations[{i}].")
        X = np.zeros((len(tasks), len(team.species)), np.int64)
        covered = np.zeros(len(tasks), bool)
        for task, counts in d["assignment"].items():
            if task not in tasks:
                raise ValueError(f"{kind}: demonstrations[{i}].assignment: unknown task {task!r}")
            m = tasks.index(task)
            covered[m] = True
            for sp, c in counts.items():
                if sp not in team.species:
                    raise ValueError(f"{kind}: demonstrations[{i}].assignment.{task}: unknown "
                                     f"species {sp!r}")
                X[m, team.species.index(sp)] = int(c)
        total = X.sum(axis=0, dtype=object)  # Python ints: counts near 2**63 must not wrap
        over = np.array([int(t) > int(n) for t, n in zip(total, team.N)], bool)
        if over.any():
            s = int(np.flatnonzero(over)[0])
            raise ValueError(f"{kind}: demonstrations[{i}] assigns {int(total[s])} "
                             f"{team.species[s]!r} robots but the team has {int(team.N[s])}")
        out.append(Demonstration(team, X, covered))
    return traits, tasks, out


def library_document(library: StrategyLibrary) -> dict:
    """STRATEGIES.json: the problem's "traits" and "tasks" members plus support and spread."""
    tasks = []
    for t in library.tasks:
        item: dict[str, Any] = {"name": t.name, "strategies": _round(t.requirements)}
        if t.support:
            item["support"] = list(t.support)
        if t.spread is not None:
            item["spread"] = _round(t.spread)
        tasks.append(item)
    doc: dict[str, Any] = {"traits": list(library.traits), "tasks": tasks}
    if library.info:
        doc["learning"] = library.info
    return doc


def _round(a: np.ndarray) -> list:
    return [[float(round(v, 10)) for v in row] for row in np.asarray(a, float)]
