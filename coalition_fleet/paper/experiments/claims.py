"""Does the paper's claim hold?  The rows of docs/results.md's claims table, computed from a
multi-seed run (`seeds.across` and each seed's summary), never typed by hand.

Issue 38, item 1: the table used to count a seed as "ours lower" whenever a two-sided test
was significant, so a seed where the other method was the lower one counted for ours.  Every
count here keeps the direction apart (`stats.Comparison.direction`): per comparison, on how
many seeds ours is significantly lower, how many higher, and the verdict follows from both.
`run_seeds` writes `claims.md` and `claims.json` beside `seeds.md`; the lead pastes (or a
script copies) the rows into docs/results.md, and tests/test_claims.py recomputes them from
the rows.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coalition_fleet.paper.experiments.report import LABELS
from coalition_fleet.paper.stats import HIGHER, LOWER


@dataclass(frozen=True)
class Directional:
    """The paper claims ours is `want` (lower/higher) than each of `against` in `metrics`,
    at p < `paper_p` where the paper gives a threshold."""

    paper: str
    metrics: tuple[str, ...]
    against: tuple[str, ...]
    want: str = LOWER
    paper_p: float | None = None


@dataclass(frozen=True)
class Ranked:
    """The paper claims `method` has the highest (or lowest) success rate of all."""

    paper: str
    method: str
    highest: bool


@dataclass(frozen=True)
class Rates:
    """The paper's success rates per method (%), against the medians over seeds."""

    paper: str
    rates: dict


@dataclass(frozen=True)
class Timing:
    """The paper's time per instance: `slow` far slower than ours."""

    paper: str
    slow: str


@dataclass(frozen=True)
class Recovery:
    """Learning finds the strategies the demonstrations come from (the paper's premise)."""

    paper: str


@dataclass(frozen=True)
class Replication:
    """How many distinct allocations ours sent over the seeds: a deterministic allocator
    meets every trial of a seed with one, so its seeds replicate allocations, not trials."""

    paper: str


@dataclass(frozen=True)
class CheckAgreement:
    """How often the capability check (the paper's table) and the simulation agree."""

    paper: str


@dataclass(frozen=True)
class Reliable:
    """The demonstrations are expert plays that win: their win rate on fresh battles."""

    paper: str


@dataclass(frozen=True)
class Stopped:
    """How many teams' searches stopped at the node limit (counted with their best
    allocation where the experiment says so, else left out)."""

    paper: str


CLAIMS: dict[str, tuple] = {
    "numerical": (
        Directional("ours has lower E_min and E_exact than NH, NC, NA and BC, p < 1e-5",
                    ("e_min", "e_exact"), ("NH", "NC", "NA", "BC", "RA"), LOWER, 1e-5),
        Directional("(the paper's reference, circular for ours: each method against the "
                    "inferred strategies) ours lower", ("e_exact_inferred",),
                    ("NH", "NC", "NA", "BC", "RA"), LOWER),
        Timing("NA costs far more time: 1067.7 ± 441.5 s against 11.12 ± 26.94 s per "
               "instance", "NA"),
        Recovery("learning finds the 3 strategies planted per task"),
    ),
    "grid": (
        Directional("the errors \"follow similar trends\" with 2–10 species and 2–5 tasks, "
                    "against RA, NH and NC", ("e_min", "e_exact"), ("NH", "NC", "RA"), LOWER),
    ),
    "starcraft": (
        Ranked("ours has the highest success rate", "ours", True),
        Ranked("NH the lowest success rate", "NH", False),
        Directional("ours succeeds more often than each baseline", ("sr",),
                    ("NH", "NC", "NA", "RA"), HIGHER),
        Directional("ours' errors lower than NH's and NC's, p < 0.01", ("e_min", "e_exact"),
                    ("NH", "NC"), LOWER, 0.01),
        Reliable("the demonstrations are expert plays that win"),
        Stopped("(every team counts)"),
        Recovery("learning finds the paper's inferred strategies (3)"),
    ),
    "robotarium": (
        Rates("ours 100 %, NC 35.7 %, RA 19.7 %, NH 0 % success",
              {"ours": 100.0, "NC": 35.7, "RA": 19.7, "NH": 0.0}),
        Directional("ours succeeds more often than NH, NC and RA", ("sr",),
                    ("NH", "NC", "RA"), HIGHER),
        Replication("(the seeds as replicates: ours' allocations)"),
        CheckAgreement("(success as the table's capability check: a coalition that meets a "
                       "strategy succeeds)"),
        Recovery("learning finds the paper's strategies (2 per task)"),
    ),
}


def _verdict(lower: int, higher: int, of: int, want: str) -> str:
    good, bad = (lower, higher) if want == LOWER else (higher, lower)
    if good == of and of:
        return "holds"
    if bad:
        return f"reversed on {bad}/{of}"
    return "seed-dependent" if good else "no difference"


def directional(claim: Directional, agg: dict) -> tuple[str, str]:
    """What was measured, and the verdict per method, from the seeds' directions."""
    measured, verdicts = [], {}
    for k in claim.metrics:
        cells = []
        for m in claim.against:
            c = agg["ours_vs"].get(m, {}).get(k)
            if c is None:
                continue
            low, high, of = c["lower"], c["higher"], c["of"]
            cell = f"{m} lower {low}, higher {high} of {of}"
            if claim.paper_p is not None:
                hit = sum(p is not None and p < claim.paper_p and d == claim.want
                          for p, d in zip(c["per_seed"], c["direction_per_seed"]))
                cell += f" (p < {claim.paper_p:g}: {hit})"
            cells.append(cell)
            verdicts.setdefault(_verdict(low, high, of, claim.want), []).append(
                f"{m} ({LABELS[k].split(' ')[0]})")
        measured.append(f"{LABELS[k].split(' ')[0]}: " + "; ".join(cells))
    order = ("holds", "seed-dependent", "no difference")
    keys = sorted(verdicts, key=lambda v: (order.index(v) if v in order else 3, v))
    verdict = "; ".join(f"{v}: {', '.join(verdicts[v])}" for v in keys)
    return " — ".join(measured), verdict


def ranked(claim: Ranked, agg: dict) -> tuple[str, str]:
    srs = {m: e["sr"]["per_seed"] for m, e in agg["methods"].items() if "sr" in e}
    n = len(agg["seeds"])
    pick = max if claim.highest else min
    hits = sum(srs[claim.method][s] == pick(v[s] for v in srs.values()) for s in range(n))
    medians = ", ".join(f"{m} {np.median(v):.1f}" for m, v in srs.items())
    word = "highest" if claim.highest else "lowest"
    return (f"SR median % {medians}; {claim.method} {word} (or tied) on {hits} of {n} seeds",
            "holds" if hits == n else ("seed-dependent" if hits else "does not hold"))


def rates(claim: Rates, agg: dict) -> tuple[str, str]:
    cells = []
    for m, paper in claim.rates.items():
        e = agg["methods"].get(m, {}).get("sr")
        if e is not None:
            cells.append(f"{m} {e['median']:.1f} [{e['min']:.1f}, {e['max']:.1f}] "
                         f"(paper {paper:g})")
    off = [m for m, paper in claim.rates.items() if m in agg["methods"]
           and abs(agg["methods"][m]["sr"]["median"] - paper) > 10]
    return ("SR median % [range over seeds]: " + ", ".join(cells),
            "holds within 10 points" if not off else
            f"off by more than 10 points: {', '.join(off)}")


def timing(claim: Timing, summaries: Sequence[dict]) -> tuple[str, str]:
    ratio = [s["methods"][claim.slow]["seconds"]["mean"] / s["methods"]["ours"]["seconds"]["mean"]
             for s in summaries if s["methods"].get(claim.slow, {}).get("teams")]
    stopped = [s["methods"][claim.slow]["limit_teams"] for s in summaries
               if claim.slow in s["methods"]]
    if not ratio:
        return "—", "—"
    return (f"{claim.slow}'s mean time per team {min(ratio):.0f}–{max(ratio):.0f}× ours' "
            f"(per seed; this machine's seconds, measures.csv); {claim.slow} stopped at its "
            f"node limit on {min(stopped)}–{max(stopped)} teams a seed",
            "holds" if min(ratio) > 1 else "does not hold")


def recovery(claim: Recovery, summaries: Sequence[dict]) -> tuple[str, str]:
    """Per seed, the strategies learned per task, and the farthest planted strategy's
    distance to its nearest learned one (relative to its norm), per task."""
    cells, exact = [], 0
    for s in summaries:
        meta = s["meta"]
        if "recovery" in meta:  # numerical: planted strategies
            rec = meta["recovery"]
            found = [r["learned"] for r in rec]
            far = [max(r["relative_distance"]) for r in rec]
            exact += all(r["learned"] == r["planted"] for r in rec)
            if all("demonstrated_distance" in r for r in rec):
                floor = [max(x for x in r["demonstrated_distance"] if x is not None)
                         for r in rec]
                cells.append(f"({', '.join(map(str, found))}) at ≤ "
                             f"({', '.join(f'{d:.2f}' for d in far)}), floor "
                             f"({', '.join(f'{d:.2f}' for d in floor)})")
                continue
        elif "paper_table_to_learned" in meta:  # starcraft: the paper's table
            found = [meta["learned_strategies"]]
            far = [max(meta["paper_table_to_learned"])]
            exact += found == [3]
        else:
            continue
        cells.append(f"({', '.join(map(str, found))}) at ≤ "
                     f"({', '.join(f'{d:.2f}' for d in far)})")
    if not cells:
        return "—", "—"
    return ("strategies learned per task, seed by seed, and the farthest reference "
            "strategy's distance to the nearest learned one, relative to its norm (floor: to "
            "the mean of the demonstrations aimed at it, what a perfect clustering gives): "
            + "; ".join(cells),
            f"the count is right on {exact} of {len(cells)} seeds"
            if exact < len(cells) else "holds")


def replication(claim: Replication, summaries: Sequence[dict]) -> tuple[str, str]:
    per_seed = [s["meta"].get("distinct_allocations", {}).get("ours") for s in summaries]
    seen = {tuple(a) for s in summaries for a in s["meta"].get("allocations", {}).get("ours", [])}
    if None in per_seed:
        return "—", "—"
    one = all(n == 1 for n in per_seed) and len(seen) == 1
    return (f"ours' distinct allocations per seed: {', '.join(map(str, per_seed))}; over "
            f"the {len(summaries)} seeds: {len(seen) if seen else 'more than 3 a seed'}",
            "one allocation on every seed: its SR comparisons are of that allocation under "
            "execution noise, not replicated over seeds" if one else
            f"{len(seen)} allocations over the seeds")


def check_agreement(claim: CheckAgreement, summaries: Sequence[dict]) -> tuple[str, str]:
    tot = {"rows": 0, "agree": 0, "met_not_done": 0, "late": 0, "short": 0, "done_not_met": 0}
    per_task: dict[str, list[int]] = {}
    for s in summaries:
        c = s["meta"].get("check_against_simulation")
        if c is None:
            return "—", "—"
        for k in tot:
            tot[k] += c["all"][k]
        for t, v in c.items():
            if t != "all":
                d = per_task.setdefault(t, [0, 0])
                d[0] += v["met_not_done"]
                d[1] += v["done_not_met"]
    tasks = "; ".join(f"{t} {a} / {b}" for t, (a, b) in per_task.items())
    return (f"the check agrees with the simulation on {tot['agree']} of {tot['rows']} (trial, "
            f"task, method) rows; met but not done {tot['met_not_done']} (late "
            f"{tot['late']}, short {tot['short']}), done but not met {tot['done_not_met']}; "
            f"per task (met not done / done not met): {tasks}",
            "holds" if tot["agree"] == tot["rows"] else "; ".join(
                ([f"stricter than the simulation on {tot['done_not_met']} rows (a strategy "
                  "names counts of one kind the work does not need)"]
                 if tot["done_not_met"] else [])
                + ([f"looser on {tot['met_not_done']} ({tot['late']} late: the robots "
                    f"arrive too late to finish; {tot['short']} short)"]
                   if tot["met_not_done"] else [])))


def reliable(claim: Reliable, summaries: Sequence[dict]) -> tuple[str, str]:
    rates, ok, n = [], 0, 0
    for s in summaries:
        search = s["meta"].get("demonstration_search", {})
        fresh = search.get("fresh_battles")
        if not fresh:
            return "—", "—"
        wins = [e["fresh_wins"] for e in search["experts"]]
        rates += [w / fresh for w in wins]
        ok += s["meta"]["demonstrations_reliable"]
        n += len(wins)
    return (f"each demonstration wins {100 * min(rates):.0f}–{100 * max(rates):.0f} % "
            f"(median {100 * float(np.median(rates)):.0f} %) of its fresh battles; "
            f"{ok} of {n} reach 90 %", "holds" if ok == n else f"holds for {ok} of {n}")


def stopped(claim: Stopped, agg: dict, summaries: Sequence[dict]) -> tuple[str, str]:
    counted = all(s["meta"].get("stopped_counted") for s in summaries)
    cells = []
    for m, e in agg["methods"].items():
        won = [s["methods"][m]["stopped"].get("won", 0) for s in summaries]
        judged = [s["methods"][m]["stopped"].get("judged", 0) for s in summaries]
        cells.append(f"{m} {', '.join(map(str, e['limit_teams']))}"
                     + (f" (won {sum(won)} of {sum(judged)})" if sum(judged) else ""))
    return ("teams whose search stopped at the node limit, per seed: " + "; ".join(cells),
            "counted, with the best allocation found" if counted else "left out")


def rows(name: str, agg: dict, summaries: Sequence[dict]) -> list[tuple[str, str, str, str]]:
    """The claims table's rows for one experiment: (experiment, the paper, measured, verdict)."""
    out = []
    for claim in CLAIMS.get(name, ()):
        if isinstance(claim, Directional):
            got = directional(claim, agg)
        elif isinstance(claim, Ranked):
            got = ranked(claim, agg)
        elif isinstance(claim, Rates):
            got = rates(claim, agg)
        elif isinstance(claim, Timing):
            got = timing(claim, summaries)
        elif isinstance(claim, Replication):
            got = replication(claim, summaries)
        elif isinstance(claim, CheckAgreement):
            got = check_agreement(claim, summaries)
        elif isinstance(claim, Reliable):
            got = reliable(claim, summaries)
        elif isinstance(claim, Stopped):
            got = stopped(claim, agg, summaries)
        else:
            got = recovery(claim, summaries)
        out.append((name, claim.paper, *got))
    return out


HEAD = ["| experiment | the paper | measured here | verdict |", "|---|---|---|---|"]


def markdown(table: list[tuple[str, str, str, str]]) -> str:
    return "\n".join(HEAD + [f"| {' | '.join(r)} |" for r in table]) + "\n"


def write(out: Path, name: str, agg: dict, summaries: Sequence[dict], meta: dict) -> list:
    """claims.md and claims.json into `out` (`meta`: the command and the commit)."""
    table = rows(name, agg, summaries)
    (out / "claims.json").write_text(json.dumps({**meta, "rows": table}, indent=2) + "\n")
    note = ", ".join(f"{k}: {v}" for k, v in meta.items())
    (out / "claims.md").write_text(f"<!-- {note} -->\n" + markdown(table))
    return table
