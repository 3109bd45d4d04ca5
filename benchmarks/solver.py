"""Race `coalition_fleet.allocate` against Gurobi and SCIP on the same instances.

    .venv/bin/python benchmarks/solver.py [--family NAME ...] [--quick] [--time-limit S]
                                          [--seed N] [--markdown FILE] [--peers NAME ...]
    .venv/bin/python benchmarks/solver.py --at 0.25 1 10 60 [--family fleet scale]

`--doc docs/solver.md` writes the summary tables into the doc's marked places
(benchmarks/doc_tables.py), so the reference's tables are this command's, not copies.
`--programs` measures what weights, must tasks and shortfall-first cost (docs/solver.md,
"Weights, must and shortfall-first"): ours alone on each team, the paper's program first,
then with weights drawn from 0.25/1/4, with those weights and the first task must, shortfall-
first, and both; per program the median wall time and nodes and the median ratio of time to
the paper's program on the same team.  Default families: paper and fleet.

`--at L ...` asks what each solver holds at each time limit L (issue 36, item 1): ours and
Gurobi 1 thread (gaps 1e-9, the one-hot form of reference.py), one after the other on each team
at each limit, shortest limits first; per limit both objectives, bounds and gaps, and who holds
the better allocation.  Both run Algorithm 1 within the limit; on the teams whose strict
program ours proved infeasible, Gurobi is also given the relaxed program alone (told).  Its
default families are `fleet` (the five documents of tests/data/fleet-scale, copied from
../shared/instances/fleet-scale) and `scale`.

Every solver runs Algorithm 1 ("auto"): the strict program (requirements Qᵀx_m ≥ ŷ_m^r) and,
only if that is infeasible, the relaxed one.  Ours does this inside `allocate`; the peers
(`coalition_fleet.allocation.reference`) are called strict first and relaxed after an infeasible
verdict, and the wall time of the whole thing (model building included) is what is reported.
All three run single-threaded in this process, one after the other, with the same time limit.

Gurobi's pip licence is size-limited (at most 2000 variables and 2000 constraints, and at most
200 variables once the model is quadratic, as this program always is).  Gurobi is given the
hull form when that fits and the compact form (fewer variables) otherwise; attempts rejected
by the licence are not timed, and an instance where neither form fits is reported as
"size limit".  SCIP always gets the hull form.

Instances are reproducible from (--seed, family, index): each family draws from its own
generator, and a --quick family is a prefix of the full one (same first instances).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere, without installing
    sys.path.insert(0, str(ROOT))

from coalition_fleet import allocate  # noqa: E402
from coalition_fleet.allocation.race import allocate_raced  # noqa: E402
from coalition_fleet.allocation.reference import PeerResult, solve_gurobi, solve_scip  # noqa: E402
from coalition_fleet.paper.instances import demonstration_strategies, numerical_design  # noqa: E402

FAMILIES = ("paper", "na40", "na240", "scale", "growth", "big", "fleet")
FAMILY_IDS = {name: i + 1 for i, name in enumerate(FAMILIES)}  # seeds the family's generator
# `fleet` is not drawn: its five teams are documents (the fleet-scale teams), so it is
# run when asked for, not by default
DEFAULT_FAMILIES = FAMILIES[:-1]
AT_FAMILIES = ("fleet", "scale")
# --at gives Gurobi the one-hot form (reference.py): the fleet-scale README's model, the one
# the allocator issue measured; its relaxation is far stronger than the compact form's
# epigraphs, and the hull form does not fit the licence at fleet scale (200 quadratic
# variables)
GUROBI_AT_FORM = "onehot"
FLEET_DIR = ROOT / "tests" / "data" / "fleet-scale"
COUNTS = {"paper": (60, 3), "na40": (20, 2), "na240": (10, 2), "scale": (10, 2),
          "big": (10, 2)}  # full, quick
# fleet scale, and a bigger fleet: (tasks, species, traits, strategies, robots per species)
FLEETS = {"scale": dict(M=8, S=10, U=6, P=5, n_min=20, n_max=100),
          "big": dict(M=12, S=16, U=8, P=5, n_min=50, n_max=500)}
NA_STRATEGIES = {"na40": 40, "na240": 240}
GROWTH: dict[str, tuple[float, ...]] = {  # one dimension varied around the paper's design
    "tasks": (3, 4, 6, 8, 12, 16),
    "species": (4, 8, 16, 32),
    "strategies": (2, 5, 10, 15, 20),
    "team size ×": (0.5, 1, 2, 4, 8),  # robots per species in [6, 33] scaled
}
GROWTH_COUNTS = (3, 1)  # instances per setting: full, quick
PEERS = ("gurobi", "gurobi-default", "scip", "ours-2cores")
DEFAULT_PEERS = ("gurobi", "gurobi-default", "scip")
PEER_NAMES = {"gurobi": "Gurobi 1 thread", "gurobi-default": "Gurobi defaults", "scip": "SCIP",
              "ours-2cores": "ours raced on 2 cores"}
# Objectives agree within the peer's own optimality gap: Gurobi's default relative MIP gap is
# 1e-4 (and it may use every core); "gurobi" runs single-threaded with the 1e-9 gaps ours proves.
PEER_TOL = {"gurobi-default": 1e-4}
DEFAULT_LIMIT, QUICK_LIMIT = 60.0, 2.0
REL_TOL = 1e-6  # objectives agree within this, relative (floor 1)
LIMIT_FRACTION = 0.9  # a phase stopped after this share of its limit ran out of time

DONE = ("optimal", "infeasible")
UNRUN = ("size limit", "error", "unavailable")
VERDICTS = ("agree", "disagree", "time limit", "size limit", "error", "unavailable")


@dataclass
class Case:
    family: str
    index: int
    Q: np.ndarray
    N: np.ndarray
    Y: list[np.ndarray]
    setting: tuple[str, float] | None = None  # growth: (dimension, value)

    @property
    def label(self) -> str:
        where = f" {self.setting[0]}={_num(self.setting[1])}" if self.setting else ""
        return f"{self.family}{where} #{self.index}"


@dataclass
class Run:
    """One solver's Algorithm 1 on one case."""

    status: str  # optimal | infeasible | time limit | size limit | error | unavailable
    relaxed: bool | None = None  # requirements dropped (strict program infeasible)
    objective: float | None = None  # as the solver reported it
    evaluated: float | None = None  # its X evaluated here, in its mode
    X: np.ndarray | None = None
    seconds: float | None = None
    nodes: int | None = None
    form: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def ran(self) -> bool:
        return self.status not in UNRUN

    @property
    def value(self) -> float | None:
        """The objective to trust: the evaluation of X when there is one."""
        if self.evaluated is not None and math.isfinite(self.evaluated):
            return self.evaluated
        return self.objective


@dataclass
class Result:
    case: Case
    ours: Run
    peers: dict[str, Run]
    verdicts: dict[str, str]


# ---------------------------------------------------------------------------------------------
# instances


def _num(v: float) -> str:
    return f"{v:g}"


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([seed, *keys])


def _no_abstraction(rng: np.random.Generator, Y: list[np.ndarray],
                    count: int) -> list[np.ndarray]:
    """Every demonstration a strategy: `count` noisy demonstrations per task, spread evenly."""
    per = math.ceil(count / max(Ym.shape[0] for Ym in Y))
    out = []
    for Ym in demonstration_strategies(rng, Y, per):
        keep = np.sort(rng.choice(Ym.shape[0], size=count, replace=False))
        out.append(Ym[keep])
    return out


def _growth_design(dim: str, value: float) -> dict[str, int]:
    if dim == "tasks":
        return {"M": int(value)}
    if dim == "species":
        return {"S": int(value)}
    if dim == "strategies":
        return {"P": int(value)}
    return {"n_min": max(1, round(6 * value)), "n_max": max(1, round(33 * value))}


def build_family(name: str, seed: int, quick: bool, cap: int | None = None,
                 dimensions: Sequence[str] | None = None) -> list[Case]:
    fid = FAMILY_IDS[name]
    if name == "fleet":
        return fleet_cases(cap)
    if name == "growth":
        cases = []
        n = min(GROWTH_COUNTS[quick], cap or GROWTH_COUNTS[quick])
        for d, (dim, values) in enumerate(GROWTH.items()):
            if dimensions is not None and dim not in dimensions:
                continue
            for v, value in enumerate(values):
                if quick and value not in (values[0], values[-1]):
                    continue
                teams = numerical_design(_rng(seed, fid, d, v), n, **_growth_design(dim, value))
                cases += [Case(name, i, t.Q, t.N, t.Y, (dim, value)) for i, t in enumerate(teams)]
        return cases
    n = min(COUNTS[name][quick], cap or COUNTS[name][quick])
    if name in FLEETS:
        teams = numerical_design(_rng(seed, fid), n, **FLEETS[name])
    else:
        teams = numerical_design(_rng(seed, fid), n)
    Y = teams[0].Y  # the team set shares one strategy library
    if name in NA_STRATEGIES:  # its own generator, so quick is a prefix of full
        Y = _no_abstraction(_rng(seed, fid, 1), Y, NA_STRATEGIES[name])
    return [Case(name, i, t.Q, t.N, Y) for i, t in enumerate(teams)]


def fleet_cases(cap: int | None = None) -> list[Case]:
    """The fleet-scale teams (tests/data/fleet-scale/team-*.json), in order."""
    from coalition_fleet.allocation.documents import load_json, parse_problem

    cases = []
    for i, path in enumerate(sorted(FLEET_DIR.glob("team-*.json"))[:cap]):
        team, library, _, _ = parse_problem(load_json(str(path)))
        cases.append(Case("fleet", i, team.Q, team.N, library.requirements()))
    return cases


# ---------------------------------------------------------------------------------------------
# running


def evaluate(case: Case, X: np.ndarray | None, strict: bool) -> float | None:
    """Σ_m min_r ‖ŷ_m^r − Qᵀx_m‖² over the strategies X meets (strict), ∞ if X is infeasible."""
    if X is None:
        return None
    X = np.asarray(X, np.int64)
    if (X < 0).any() or (X.sum(axis=0) > case.N).any():
        return math.inf
    scale = max(1.0, float(np.abs(case.Q).max()), max(float(np.abs(Ym).max()) for Ym in case.Y))
    total = 0.0
    for m, Ym in enumerate(case.Y):
        supply = X[m] @ case.Q
        cost = ((Ym - supply) ** 2).sum(axis=1)
        if strict:
            cost = np.where((Ym <= supply + 1e-9 * scale).all(axis=1), cost, np.inf)
        total += float(cost.min())
    return total


def run_ours(case: Case, limit: float, solver=allocate) -> Run:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        a = solver(case.Q, case.N, case.Y, mode="auto", time_limit_s=limit)
        seconds = time.perf_counter() - t0
    notes = list(a.notes)
    notes += sorted({f"{w.category.__name__}: {w.message} ({Path(w.filename).name}:{w.lineno})"
                     for w in caught})
    status = "time limit" if a.status == "time_limit" else a.status
    if a.relaxed and any("time limit" in n for n in a.notes):
        status = "time limit"  # strict infeasibility not proven: the strict phase ran out
    return Run(status, a.relaxed, a.objective, evaluate(case, a.X, not a.relaxed), a.X, seconds,
               a.nodes, notes=notes)


Solve = Callable[..., PeerResult]


def _size_limited(res: PeerResult) -> bool:
    return res.status.startswith("error") and ("size-limited" in res.status
                                               or "too large" in res.status)


def _phase(solve: Solve, forms: Sequence[str], case: Case, strict: bool,
           limit: float) -> tuple[PeerResult, str | None, float]:
    """The first form the licence accepts: (result, form, wall seconds of that attempt)."""
    res = PeerResult("error: no form", None, None, 0.0)
    for form in forms:
        t0 = time.perf_counter()
        res = solve(case.Q, case.N, case.Y, strict, limit, form=form)
        seconds = time.perf_counter() - t0
        if not _size_limited(res):
            return res, form, seconds
    return res, None, 0.0


def _normalise(res: PeerResult, limit: float, peer: str, notes: list[str]) -> PeerResult:
    """Read a "time_limit" that came well before the limit for what it is."""
    if res.status != "time_limit" or res.seconds >= LIMIT_FRACTION * limit:
        return res
    if res.X is None:
        # reference.py reads every solution-less stop but INFEASIBLE as a time limit; Gurobi's
        # presolve answers INF_OR_UNBD, and the objective (a sum of squares) is bounded.
        notes.append(f"{PEER_NAMES[peer]} stopped without a solution after {res.seconds:.3g} s: "
                     "read as infeasible (INF_OR_UNBD)")
        return PeerResult("infeasible", None, None, res.seconds)
    # e.g. SCIP's gap limit (1e-9): optimal for our purposes
    notes.append(f"{PEER_NAMES[peer]} stopped with a solution after {res.seconds:.3g} s, before "
                 "its time limit: read as optimal")
    return PeerResult("optimal", res.objective, res.X, res.seconds)


def run_peer(peer: str, case: Case, limit: float) -> Run:
    """Algorithm 1 with a general-purpose solver: strict, relaxed after an infeasible verdict
    (or ours on two cores, `allocate_raced`, as a peer of ours on one)."""
    if peer == "ours-2cores":
        return run_ours(case, limit, allocate_raced)
    solve: Solve = {"gurobi": solve_gurobi, "scip": solve_scip,
                    "gurobi-default": partial(solve_gurobi, defaults=True)}[peer]
    forms = ("hull", "compact") if peer.startswith("gurobi") else ("hull",)
    notes: list[str] = []
    res, form, seconds = _phase(solve, forms, case, True, limit)
    res = _normalise(res, limit, peer, notes)
    relaxed = False
    if form is not None and res.status == "infeasible":
        relaxed = True  # Algorithm 1: the strict program is infeasible, drop the requirements
        rest = max(limit - seconds, 0.5)
        res, form, more = _phase(solve, forms, case, False, rest)
        res = _normalise(res, rest, peer, notes)
        seconds += more
    if form is None:
        return Run("size limit", notes=[res.status])
    if res.status.startswith("error"):
        return Run("error", form=form, seconds=seconds, notes=[res.status])
    status = "time limit" if res.status == "time_limit" else res.status
    return Run(status, relaxed, res.objective, evaluate(case, res.X, not relaxed), res.X,
               seconds, form=form, notes=notes)


def _close(a: float, b: float, tol: float = REL_TOL) -> bool:
    return abs(a - b) <= tol * max(1.0, abs(a), abs(b))


def _values(run: Run) -> list[float]:
    return [v for v in (run.objective, run.evaluated) if v is not None and math.isfinite(v)]


def _beats(a: Run, b: Run, tol: float = REL_TOL) -> bool:
    """Run a holds a solution strictly better than b's proven optimum, or b wrongly relaxed."""
    if b.status != "optimal" or a.value is None or not math.isfinite(a.value):
        return False
    if b.relaxed and not a.relaxed:  # a meets every requirement, b claimed nothing does
        return True
    return a.relaxed == b.relaxed and b.value is not None and a.value < b.value and not _close(
        a.value, b.value, tol)


def verdict(ours: Run, peer: Run, tol: float = REL_TOL) -> str:
    """agree | disagree | time limit[, ours/peer better] | size limit | error | unavailable."""
    if not peer.ran:
        return peer.status
    if ours.status in DONE and peer.status in DONE:
        if ours.status != peer.status or ours.relaxed != peer.relaxed:
            return "disagree"
        if ours.status == "infeasible":
            return "agree"
        same = any(_close(a, b, tol) for a in _values(ours) for b in _values(peer))
        return "agree" if same else "disagree"
    # one of them stopped at its limit: only a contradiction of a proof counts against it
    if _beats(peer, ours, tol) or _beats(ours, peer, tol):
        return "disagree"
    a, b = ours.value, peer.value
    if a is None or b is None or ours.relaxed != peer.relaxed or _close(a, b, tol):
        return "time limit"
    return f"time limit, {'ours' if a < b else 'peer'} better"


def _fastest(first: Run, again: Run) -> Run:
    """`first` with the shorter of the two runs' times (the same search twice: only the
    machine's noise differs, and the fastest run is the least disturbed; timeit's rule)."""
    if again.seconds is not None and (first.seconds is None or again.seconds < first.seconds):
        first.seconds = again.seconds
    return first


def run_case(case: Case, limit: float, peers: Sequence[str], available: dict[str, bool],
             repeat: int = 1) -> Result:
    """Every solver on the case, `repeat` times in turn (ours, the peers, ours, ...), each
    with its fastest time."""
    ours = run_ours(case, limit)
    runs = {p: run_peer(p, case, limit) if available[p] else Run("unavailable") for p in peers}
    for _ in range(repeat - 1):
        ours = _fastest(ours, run_ours(case, limit))
        for p in peers:
            if available[p] and runs[p].ran:
                runs[p] = _fastest(runs[p], run_peer(p, case, limit))
    return Result(case, ours, runs, {p: verdict(ours, r, PEER_TOL.get(p, REL_TOL))
                                     for p, r in runs.items()})


def warm_up(peers: Sequence[str], available: dict[str, bool]) -> None:
    """Every solver once on a paper-design team, untimed: the first call of each pays for
    imports (scipy.optimize, on ours' first MILP) and licence checks, about 0.1 s, which
    otherwise landed on whichever instance came first (the growth table's 3 tasks)."""
    import scipy.optimize  # noqa: F401  (ours imports it on its first MILP, lazily)

    case = build_family("paper", 0, True)[0]
    run_ours(case, QUICK_LIMIT)
    for p in peers:
        if available[p]:
            run_peer(p, case, QUICK_LIMIT)


# ---------------------------------------------------------------------------------------------
# reporting


def _t(v: float | None) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:.3f}"


def _ratio(a: float | None, b: float | None) -> str:
    return "—" if a is None or b is None or b <= 0 else f"{a / b:.2f}×"


def _median(xs: Sequence[float]) -> float | None:
    return float(np.median(xs)) if len(xs) else None


def _status(run: Run) -> str:
    s = run.status
    if run.relaxed and s in ("optimal", "time limit"):
        s += " (relaxed)"
    if run.form and run.form != "hull":
        s += f" [{run.form}]"
    return s


def _counts(verdicts: Sequence[str]) -> str:
    """"k/n" instances agreeing, then what the others were."""
    c = Counter(v.split(",")[0] for v in verdicts)
    rest = ", ".join(f"{c[v]} {'DISAGREE' if v == 'disagree' else v}" for v in VERDICTS[1:]
                     if c[v])
    better = Counter(v.split(", ")[1] for v in verdicts if v.startswith("time limit, "))
    if better:  # at a limit: who held the better allocation
        rest += "; at the limit " + ", ".join(f"{k} {better[k]}" for k in
                                              ("ours better", "peer better") if better[k])
    return f"{c['agree']}/{len(verdicts)}" + (f" ({rest})" if rest else "")


@dataclass
class Summary:
    """One row of a summary table: a family or a growth setting."""

    key: list[str]
    n: int
    ours: float | None
    nodes: float | None
    peer: dict[str, float | None]  # median over the instances the peer ran
    ratio: dict[str, str]  # median of ours / median of the peer, over those same instances
    agree: dict[str, str]
    forms: str
    limits: str


def summarize(key: list[str], results: Sequence[Result], peers: Sequence[str]) -> Summary:
    ours = [r.ours.seconds or 0.0 for r in results]
    nodes = [float(r.ours.nodes) for r in results if r.ours.nodes is not None]
    med, ratio, agree = {}, {}, {}
    for p in peers:
        ran = [r for r in results if r.peers[p].ran]
        med[p] = _median([r.peers[p].seconds or 0.0 for r in ran])
        ratio[p] = _ratio(_median([r.ours.seconds or 0.0 for r in ran]), med[p])
        agree[p] = _counts([r.verdicts[p] for r in results])
    forms = Counter(r.peers["gurobi"].form for r in results
                    if "gurobi" in r.peers and r.peers["gurobi"].form)
    limits = [sum(r.ours.status == "time limit" for r in results)]
    limits += [sum(r.peers[p].status == "time limit" for r in results) for p in peers]
    return Summary(key, len(results), _median(ours), _median(nodes), med, ratio, agree,
                   ", ".join(f"{f} {k}" for f, k in forms.most_common()) or "—",
                   " / ".join(map(str, limits)))


def time_rows(rows: Sequence[Summary], peers: Sequence[str],
              key_names: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    head = [*key_names, "n", "ours median s", "ours nodes median"]
    for p in peers:
        head += [f"{PEER_NAMES[p]} median s", f"ours / {PEER_NAMES[p]}"]
    body = []
    for s in rows:
        row = [*s.key, str(s.n), _t(s.ours), "—" if s.nodes is None else f"{s.nodes:.0f}"]
        for p in peers:
            row += [_t(s.peer[p]), s.ratio[p]]
        body.append(row)
    return head, body


def agreement_rows(rows: Sequence[Summary], peers: Sequence[str],
                   key_names: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    head = [*key_names, "n"] + (["Gurobi form"] if "gurobi" in peers else [])
    head += [f"agree with {PEER_NAMES[p]}" for p in peers]
    head.append("time limits hit (" + " / ".join(["ours"] + [PEER_NAMES[p] for p in peers]) + ")")
    body = []
    for s in rows:
        row = [*s.key, str(s.n)] + ([s.forms] if "gurobi" in peers else [])
        body.append(row + [s.agree[p] for p in peers] + [s.limits])
    return head, body


def rich_table(title: str, head: Sequence[str], body: Sequence[Sequence[str]]) -> Table:
    table = Table(title=title, title_justify="left")
    for h in head:
        numeric = h in ("#", "n", "nodes", "objective") or "median" in h or h.endswith(" s") \
            or h.startswith("ours / ")
        table.add_column(h, justify="right" if numeric else "left")
    for row in body:
        table.add_row(*[f"[bold red]{c}[/]" if "disagree" in c.lower() else c for c in row])
    return table


def markdown_table(head: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines)


def instance_table(family: str, results: Sequence[Result], peers: Sequence[str]) -> Table:
    head = ["#"] + (["setting"] if family == "growth" else [])
    head += ["ours", "objective", "nodes", "ours s"]
    for p in peers:
        head += [PEER_NAMES[p], f"{PEER_NAMES[p]} s", "agree"]
    body = []
    for r in results:
        row = [str(r.case.index)]
        if r.case.setting:
            row.append(f"{r.case.setting[0]}={_num(r.case.setting[1])}")
        row += [_status(r.ours), "—" if r.ours.objective is None else f"{r.ours.objective:.6g}",
                str(r.ours.nodes), _t(r.ours.seconds)]
        for p in peers:
            run = r.peers[p]
            row += [_status(run), _t(run.seconds) if run.ran else "—", r.verdicts[p]]
        body.append(row)
    return rich_table(f"{family}: per instance", head, body)


def _array(a: np.ndarray) -> str:
    return np.array2string(np.asarray(a), separator=", ", threshold=sys.maxsize,
                           max_line_width=100, floatmode="unique")


def disagreement_report(r: Result, peer: str, seed: int) -> str:
    run, c = r.peers[peer], r.case
    lines = [f"{c.label} (seed {seed}): ours {_status(r.ours)} objective {r.ours.objective!r} "
             f"(X evaluates to {r.ours.evaluated!r}), {PEER_NAMES[peer]} {_status(run)} "
             f"objective {run.objective!r} (X evaluates to {run.evaluated!r})",
             f"ours X = {_array(r.ours.X) if r.ours.X is not None else None}",
             f"{PEER_NAMES[peer]} X = {_array(run.X) if run.X is not None else None}",
             f"Q = {_array(c.Q)}", f"N = {_array(c.N)}"]
    lines += [f"Y[{m}] = {_array(Ym)}" for m, Ym in enumerate(c.Y)]
    lines += [f"note: {n}" for n in r.ours.notes + run.notes]
    return "\n".join(lines)


def growth_plot(groups: dict[tuple[str, float], list[Result]], peers: Sequence[str],
                limit: float, path: Path) -> None:
    """Median wall seconds against each growth dimension, every solver on the same log axes;
    a hollow marker where the median run stopped at the time limit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dims = [d for d in GROWTH if any(k[0] == d for k in groups)]
    fig, axes = plt.subplots(1, len(dims), figsize=(5.5 * len(dims), 4.2), squeeze=False)
    solvers: list[tuple[str, Callable[[Result], Run]]] = [("ours", lambda r: r.ours)]
    solvers += [(PEER_NAMES[p], lambda r, p=p: r.peers[p]) for p in peers]
    for ax, dim in zip(axes[0], dims):
        keys = sorted(k for k in groups if k[0] == dim)
        for name, get in solvers:
            xs, ys, capped = [], [], []
            for k in keys:
                runs = sorted((get(r) for r in groups[k] if get(r).ran),
                              key=lambda run: run.seconds or 0.0)
                if not runs:
                    continue
                mid = runs[len(runs) // 2]
                xs.append(k[1])
                ys.append(max(float(np.median([run.seconds or 0.0 for run in runs])), 1e-3))
                capped.append(mid.status == "time limit")
            if not xs:
                continue
            line, = ax.plot(xs, ys, marker="o", label=name)
            hit = [i for i, c in enumerate(capped) if c]
            ax.plot([xs[i] for i in hit], [ys[i] for i in hit], "o", markersize=11,
                    markerfacecolor="none", color=line.get_color())
        ax.axhline(limit, ls=":", color="grey", label=f"time limit ({limit:g} s)")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks([k[1] for k in keys], [_num(k[1]) for k in keys])
        ax.set_xlabel(dim)
        ax.set_ylabel("median wall seconds (Algorithm 1)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Growth around the paper's design (hollow: median run at its time limit)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _versions(peers: Sequence[str]) -> tuple[dict[str, bool], list[str]]:
    available, versions = {}, []
    for p in peers:
        try:
            if p.startswith("gurobi"):
                import gurobipy

                versions.append(f"{PEER_NAMES[p]}: Gurobi "
                                + ".".join(map(str, gurobipy.gurobi.version())))
            elif p == "scip":
                import pyscipopt

                versions.append(f"SCIP {pyscipopt.Model().version()} "
                                f"(PySCIPOpt {pyscipopt.__version__})")
            available[p] = True
        except Exception as exc:  # a peer that is not installed is reported, not fatal
            available[p] = False
            versions.append(f"{PEER_NAMES[p]} unavailable ({exc})")
    return available, versions


# ---------------------------------------------------------------------------------------------
# --at: what each solver holds at equal time limits


@dataclass
class AtRun:
    """One solver's Algorithm 1 stopped at a time limit: what it holds and what it proved."""

    status: str  # optimal | infeasible | time limit | size limit | error
    relaxed: bool | None
    value: float | None  # its allocation evaluated here, in its mode (None: no allocation)
    bound: float | None  # its proven lower bound (in the mode it ended in)
    seconds: float  # wall seconds, model building included
    strict_seconds: float | None = None  # Gurobi: its strict phase (the infeasibility proof)
    proved_relaxed: bool = False  # ours: the strict program proved infeasible

    @property
    def gap(self) -> float | None:
        if self.value is None or self.bound is None or not math.isfinite(self.bound):
            return None
        return max(0.0, self.value - self.bound) / max(abs(self.value), 1e-12)


def ours_at(case: Case, limit: float) -> AtRun:
    t0 = time.perf_counter()
    a = allocate(case.Q, case.N, case.Y, mode="auto", time_limit_s=limit)
    seconds = time.perf_counter() - t0
    status = {"time_limit": "time limit"}.get(a.status, a.status)
    proved = any(n.startswith("requirements cannot all be met") for n in a.notes)
    return AtRun(status, a.relaxed, evaluate(case, a.X, not a.relaxed), float(a.bound), seconds,
                 proved_relaxed=proved)


def gurobi_at(case: Case, limit: float, told_relaxed: bool = False) -> AtRun:
    """Gurobi 1 thread, Algorithm 1 within one limit: the strict program, and, once Gurobi has
    proved it infeasible, the relaxed one with what is left of the limit (at least 10 ms, so
    that it is asked at all).  `told_relaxed`: the relaxed program alone, with the whole
    limit (Gurobi told what ours proved: the strict program is infeasible).  The one-hot form
    (`GUROBI_AT_FORM`)."""
    t0 = time.perf_counter()
    notes: list[str] = []
    if told_relaxed:
        res = _normalise(solve_gurobi(case.Q, case.N, case.Y, False, limit, form=GUROBI_AT_FORM),
                         limit, "gurobi", notes)
        seconds = time.perf_counter() - t0
        status = {"time_limit": "time limit"}.get(res.status, res.status)
        return AtRun(status, True, evaluate(case, res.X, False), res.bound, seconds)
    res = solve_gurobi(case.Q, case.N, case.Y, True, limit, form=GUROBI_AT_FORM)
    res = _normalise(res, limit, "gurobi", notes)
    strict_seconds = time.perf_counter() - t0
    relaxed = False
    if res.status == "infeasible":
        relaxed = True
        rest = max(limit - strict_seconds, 0.01)
        res = solve_gurobi(case.Q, case.N, case.Y, False, rest, form=GUROBI_AT_FORM)
        res = _normalise(res, rest, "gurobi", notes)
    seconds = time.perf_counter() - t0
    if res.status.startswith("error"):
        return AtRun("size limit" if _size_limited(res) else "error", None, None, None, seconds)
    status = {"time_limit": "time limit"}.get(res.status, res.status)
    return AtRun(status, relaxed, evaluate(case, res.X, not relaxed), res.bound, seconds,
                 strict_seconds if relaxed else None)


def holder(ours: AtRun, peer: AtRun, tol: float = REL_TOL) -> str:
    """Who holds the better allocation, by Algorithm 1's preference: an allocation over none,
    one that meets every requirement over a relaxed one, then the lower objective (equal
    within `tol`, relative)."""
    if ours.value is None or peer.value is None:
        return "neither" if ours.value is None and peer.value is None else \
            ("Gurobi" if ours.value is None else "ours")
    if ours.relaxed != peer.relaxed:
        return "Gurobi" if ours.relaxed else "ours"
    if _close(ours.value, peer.value, tol):
        return "equal"
    return "ours" if ours.value < peer.value else "Gurobi"


def _v(v: float | None) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:,.1f}"


def _g(run: AtRun) -> str:
    return "—" if run.gap is None else f"{100 * run.gap:.2f} %"


def _at_status(run: AtRun) -> str:
    return run.status + (" (relaxed)" if run.relaxed and run.status != "infeasible" else "")


def _excess(ours: AtRun, peer: AtRun) -> str:
    """Ours' objective above (+) or below (−) Gurobi's, relative, like with like only."""
    if ours.value is None or peer.value is None or ours.relaxed != peer.relaxed:
        return "—"
    return f"{100 * (ours.value - peer.value) / max(abs(peer.value), 1e-12):+.2f} %"


AT_HEAD = ["team", "ours", "ours objective", "ours bound", "ours gap", "ours s",
           "Gurobi 1 thread", "Gurobi objective", "Gurobi bound", "Gurobi gap", "Gurobi s",
           "ours − Gurobi", "better", "Gurobi told relaxed: objective", "bound", "s",
           "better"]


def at_row(case: Case, ours: AtRun, peer: AtRun, told: AtRun | None) -> list[str]:
    row = [case.label, _at_status(ours), _v(ours.value), _v(ours.bound), _g(ours),
           f"{ours.seconds:.2f}", _at_status(peer), _v(peer.value), _v(peer.bound), _g(peer),
           f"{peer.seconds:.2f}" + ("" if peer.strict_seconds is None else
                                    f" (strict {peer.strict_seconds:.2f})"),
           _excess(ours, peer), holder(ours, peer)]
    if told is None:
        return row + ["—"] * 4
    return row + [_v(told.value) + ("" if told.status in DONE else " (limit)"), _v(told.bound),
                  f"{told.seconds:.2f}", holder(ours, told)]


def at_summary(limit: float, family: str,
               pairs: Sequence[tuple[AtRun, AtRun]], told: Sequence[tuple[AtRun, AtRun]]
               ) -> list[str]:
    """Per limit and family: how often ours is at least as good (the issue's target), and,
    where both proved their optimum, ours' median time over Gurobi's; then the same against
    Gurobi told relaxed, on the teams whose strict program ours proved infeasible."""
    told_who = Counter(holder(o, p) for o, p in told)
    told_done = [(o.seconds, p.seconds) for o, p in told
                 if o.status in DONE and p.status in DONE]
    told_ratio = _ratio(_median([a for a, _ in told_done]), _median([b for _, b in told_done]))
    who = Counter(holder(o, p) for o, p in pairs)
    proved = [(o.seconds, p.seconds) for o, p in pairs
              if o.status in DONE and p.status in DONE]
    ratio = _ratio(_median([a for a, _ in proved]), _median([b for _, b in proved]))
    done = f"{sum(o.status in DONE for o, _ in pairs)} / {sum(p.status in DONE for _, p in pairs)}"
    return [_num(limit), family, str(len(pairs)),
            f"{who['ours'] + who['equal'] + who['neither']}/{len(pairs)}",
            str(who["ours"]), str(who["equal"]), str(who["Gurobi"]),
            done, ratio if proved else "—",
            f"{told_who['ours'] + told_who['equal']}/{len(told)}" if told else "—",
            f"{sum(o.status in DONE for o, _ in told)} / {sum(p.status in DONE for _, p in told)}"
            if told else "—", told_ratio if told_done else "—"]


AT_SUMMARY_HEAD = ["limit s", "family", "n", "ours at least as good", "ours better", "equal",
                   "Gurobi better", "proved (ours / Gurobi)", "ours / Gurobi s, both proved",
                   "vs Gurobi told relaxed: ours at least as good", "proved (ours / told)",
                   "ours / told s, both proved"]


def main_at(args, console: Console) -> int:
    """The `--at` mode: every team at every limit, shortest limits first."""
    available, versions = _versions(["gurobi"])
    if not available["gurobi"]:
        console.print(f"--at needs Gurobi: {versions[0]}")
        return 2
    families = [f for f in FAMILIES if f in (args.family or AT_FAMILIES)]
    cases = {f: build_family(f, args.seed, args.quick, args.instances) for f in families}
    header = (f"--at {' '.join(map(_num, args.at))} s, seed {args.seed}, families "
              f"{', '.join(families)}; {versions[0]}, {GUROBI_AT_FORM} form, 1 thread, gaps 1e-9")
    console.print(header)
    warm_up(["gurobi"], available)
    t_start = time.perf_counter()
    per_limit: list[tuple[str, list[str], list[list[str]]]] = []
    summary: list[list[str]] = []
    for limit in sorted(args.at):
        body = []
        for family in families:
            pairs, told_pairs = [], []
            for case in cases[family]:
                ours, peer = ours_at(case, limit), gurobi_at(case, limit)
                told = gurobi_at(case, limit, told_relaxed=True) if ours.proved_relaxed \
                    else None
                pairs.append((ours, peer))
                if told is not None:
                    told_pairs.append((ours, told))
                body.append(at_row(case, ours, peer, told))
                console.print(f"  {limit:g} s {case.label}: ours {_v(ours.value)} "
                              f"({_at_status(ours)}), Gurobi {_v(peer.value)} "
                              f"({_at_status(peer)}): {holder(ours, peer)}"
                              + ("" if told is None else
                                 f"; told relaxed {_v(told.value)} ({_at_status(told)}): "
                                 f"{holder(ours, told)}"), highlight=False)
            summary.append(at_summary(limit, family, pairs, told_pairs))
        per_limit.append((f"At {_num(limit)} s", AT_HEAD, body))
        console.print(rich_table(f"At {_num(limit)} s", AT_HEAD, body))
    console.print(rich_table("Per limit: who holds the better allocation", AT_SUMMARY_HEAD,
                             summary))
    console.print(f"total {time.perf_counter() - t_start:.1f} s")
    if args.markdown:
        parts = [f"Benchmark: {header}.", ""]
        for title, head, body in [*per_limit,
                                  ("Per limit: who holds the better allocation",
                                   AT_SUMMARY_HEAD, summary)]:
            parts += [f"**{title}**", "", markdown_table(head, body), ""]
        parts += ["Objectives are each allocation evaluated here in its own mode; gaps are "
                  "(objective − bound) / objective; better: Algorithm 1's preference (an "
                  "allocation that meets every requirement over a relaxed one), then the lower "
                  f"objective, equal within {REL_TOL:g} relative.", ""]
        args.markdown.write_text("\n".join(parts) + "\n")
        console.print(f"wrote {args.markdown}")
    if args.doc:
        write_doc(args, console, [("Per limit: who holds the better allocation",
                                   AT_SUMMARY_HEAD, summary)])
    return 0


PROGRAMS = {  # name → (weighted, first task must, objective)
    "paper": (False, False, "mismatch"),
    "weighted": (True, False, "mismatch"),
    "must": (True, True, "mismatch"),
    "shortfall-first": (False, False, "shortfall-first"),
    "must + shortfall-first": (True, True, "shortfall-first"),
}


def main_programs(args, console: Console, limit: float) -> int:
    """`--programs` (module docstring): the cost of weights, must and shortfall-first."""
    families = args.family or ["paper", "fleet"]
    rows = []
    for family in families:
        cases = build_family(family, args.seed, args.quick, args.instances, args.dimensions)
        runs: dict[str, list[tuple[float, int, str, float]]] = {p: [] for p in PROGRAMS}
        for case in cases:
            rng = np.random.default_rng([args.seed, FAMILY_IDS[family], case.index])
            w = rng.choice([0.25, 1.0, 4.0], len(case.Y))
            must = np.zeros(len(case.Y), bool)
            must[0] = True
            for name, (weighted, first_must, objective) in PROGRAMS.items():
                t0 = time.perf_counter()
                a = allocate(case.Q, case.N, case.Y, "auto", limit,
                             weights=w if weighted else None,
                             must=must if first_must else None, objective=objective)
                gap = a.gap if a.gap is not None else math.inf  # lexicographic: the last level's
                runs[name].append((time.perf_counter() - t0, a.nodes, a.status, gap))
        base = [t for t, *_ in runs["paper"]]
        for name, got in runs.items():
            ratios = [t / max(b, 1e-9) for (t, *_), b in zip(got, base)]
            rows.append([family, name, str(len(got)),
                         f"{_median([t for t, *_ in got]):.3g}",
                         f"{_median(ratios):.2f}", f"{max(ratios):.2f}",
                         f"{_median([n for _, n, *_ in got]):.0f}",
                         str(sum(st == 'optimal' for _, _, st, _ in got)),
                         f"{_median([g for *_, g in got]):.2%}"])
    head = ["family", "program", "teams", "median s", "median ×paper", "max ×paper",
            "median nodes", "optimal", "median gap"]
    console.print(rich_table(f"Weights, must and shortfall-first: seed {args.seed}, time "
                             f"limit {limit:g} s", head, rows))
    if args.markdown:
        args.markdown.write_text(markdown_table(head, rows) + "\n")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--family", nargs="+", choices=FAMILIES, default=None,
                    help=f"default: {' '.join(DEFAULT_FAMILIES)} (with --at: "
                         f"{' '.join(AT_FAMILIES)})")
    ap.add_argument("--at", nargs="+", type=float, default=None, metavar="S",
                    help="what ours and Gurobi 1 thread hold at each of these time limits")
    ap.add_argument("--programs", action="store_true",
                    help="ours alone: the cost of weights, must tasks and shortfall-first "
                         "against the paper's program (default families paper, fleet)")
    ap.add_argument("--quick", action="store_true",
                    help=f"2–3 instances per family, time limit {QUICK_LIMIT:g} s by default")
    ap.add_argument("--instances", type=int, default=None, metavar="N",
                    help="at most N instances per family (per setting for growth)")
    ap.add_argument("--time-limit", type=float, default=None,
                    help=f"per solver and instance, seconds (default {DEFAULT_LIMIT:g})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--peers", nargs="+", choices=PEERS, default=list(DEFAULT_PEERS),
                    help="ours-2cores: ours raced on two cores (allocate_raced), as a peer")
    ap.add_argument("--markdown", type=Path, default=None, help="write the summaries here")
    ap.add_argument("--doc", type=Path, default=None,
                    help="write the summaries into this doc's marked tables (doc_tables.py)")
    ap.add_argument("--dimensions", nargs="+", choices=list(GROWTH), default=None,
                    help="growth: only these dimensions (default all)")
    ap.add_argument("--repeat", type=int, default=1, metavar="K",
                    help="run every solver K times per instance, in turn, and keep each "
                         "one's fastest time (default 1)")
    ap.add_argument("--plot", type=Path, default=None,
                    help="growth: a log-scale plot of median time per setting, all solvers")
    args = ap.parse_args(argv)
    limit = args.time_limit or (QUICK_LIMIT if args.quick else DEFAULT_LIMIT)
    peers = [p for p in PEERS if p in args.peers]
    probe = Console()
    console = probe if probe.is_terminal else Console(width=max(probe.width, 180))
    if args.at:
        return main_at(args, console)
    if args.programs:
        return main_programs(args, console, limit)
    available, versions = _versions(peers)
    header = (f"seed {args.seed}, time limit {limit:g} s per solver and instance"
              f"{', quick' if args.quick else ''}"
              f"{f', fastest of {args.repeat} runs' if args.repeat > 1 else ''}; "
              f"{'; '.join(versions)}")
    console.print(header)

    results: dict[str, list[Result]] = {}
    disagreements: list[str] = []
    t_start = time.perf_counter()
    warm_up(peers, available)
    for family in [f for f in FAMILIES if f in (args.family or DEFAULT_FAMILIES)]:
        cases = build_family(family, args.seed, args.quick, args.instances, args.dimensions)
        out: list[Result] = []
        with console.status("") as status:
            for k, case in enumerate(cases):
                status.update(f"{case.label} ({k + 1}/{len(cases)})")
                out.append(run_case(case, limit, peers, available, max(1, args.repeat)))
        results[family] = out
        console.print(instance_table(family, out, peers))
        for r in out:
            for p in peers:
                if r.verdicts[p] == "disagree":
                    disagreements.append(disagreement_report(r, p, args.seed))

    fam = [summarize([f], rs, peers) for f, rs in results.items() if f != "growth"]
    tables: list[tuple[str, list[str], list[list[str]]]] = []
    if fam:
        tables.append(("Per family: median wall seconds", *time_rows(fam, peers, ["family"])))
        tables.append(("Per family: agreement", *agreement_rows(fam, peers, ["family"])))
    if "growth" in results:
        groups: dict[tuple[str, float], list[Result]] = {}
        for r in results["growth"]:
            assert r.case.setting is not None
            groups.setdefault(r.case.setting, []).append(r)
        grow = [summarize([dim, _num(v)], rs, peers) for (dim, v), rs in groups.items()]
        keys = ["dimension", "setting"]
        tables.append(("Growth, one dimension varied around the paper's design: median wall "
                       "seconds", *time_rows(grow, peers, keys)))
        tables.append(("Growth: agreement", *agreement_rows(grow, peers, keys)))
        if args.plot:
            growth_plot(groups, peers, limit, args.plot)
            console.print(f"wrote {args.plot}")
    for title, head, body in tables:
        console.print(rich_table(title, head, body))
    notes = sorted({n for rs in results.values() for r in rs for n in r.ours.notes
                    if "Warning" in n})
    for n in notes:
        console.print(f"[yellow]ours warned[/]: {n}")
    if disagreements:
        console.print(f"[bold red]{len(disagreements)} disagreement(s):[/]")
        for d in disagreements:
            console.print(d, markup=False, highlight=False)
    else:
        console.print("No disagreements.")
    console.print(f"total {time.perf_counter() - t_start:.1f} s")

    if args.markdown:
        parts = [f"Benchmark: {header}.", ""]
        for title, head, body in tables:
            parts += [f"**{title}**", "", markdown_table(head, body), ""]
        parts += ["Times are wall seconds of the whole of Algorithm 1 (model building included); "
                  "a run stopped by its time limit counts as the limit.  Ratios are medians "
                  "over the instances the peer could run.", ""]
        if disagreements:
            parts += ["**Disagreements**", ""] + [f"```\n{d}\n```" for d in disagreements]
        args.markdown.write_text("\n".join(parts) + "\n")
        console.print(f"wrote {args.markdown}")
    if args.doc:
        write_doc(args, console, tables)
    return 1 if disagreements else 0


DOC_TABLES = {  # a summary's title → the name of its marks in the doc (doc_tables.py)
    "Per limit: who holds the better allocation": "solver --at",
    "Per family: median wall seconds": "solver families: time",
    "Per family: agreement": "solver families: agreement",
    "Growth, one dimension varied around the paper's design: median wall seconds":
        "solver growth: time",
    "Growth: agreement": "solver growth: agreement",
}


def write_doc(args, console, tables) -> None:
    """The summaries into `args.doc`'s marks (benchmarks/doc_tables.py), with the command
    that made them; a summary the doc has no marks for is said, not an error."""
    sys.path.insert(0, str(Path(__file__).parent))
    from doc_tables import embed

    if args.markdown is None:
        console.print("[red]--doc needs --markdown FILE (kept in benchmarks/history/): the run "
                      "the doc's tables come from[/]")
        return
    argv = [a for a in sys.argv[1:] if a not in (str(args.doc), str(args.markdown),
                                                  "--doc", "--markdown")]
    command = f"benchmarks/solver.py {' '.join(argv)} (run: {args.markdown})"
    for title, head, body in tables:
        name = DOC_TABLES.get(title)
        try:
            embed(args.doc, name or title, markdown_table(head, body), command)
            console.print(f"{args.doc}: table {name!r} written")
        except ValueError as exc:
            console.print(f"[yellow]{exc}[/]")


if __name__ == "__main__":
    raise SystemExit(main())
