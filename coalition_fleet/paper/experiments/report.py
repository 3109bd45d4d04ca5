"""What every experiment writes: per-instance rows (CSV), a summary (JSON and Markdown with
medians, IQRs and BH-adjusted p-values), box plots (PNG), and each method's time and memory."""

from __future__ import annotations

import csv
import json
import math
import time
import tracemalloc
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from coalition_fleet.paper.baselines import Outcome
from coalition_fleet.paper.metrics import min_mismatch, score_tasks
from coalition_fleet.paper.stats import ALPHA, compare, paired_success

METRICS = ("e_min", "e_exact", "ru")
INFERRED = ("e_min_inferred", "e_exact_inferred")  # the same, against the learned strategies
LABELS = {"e_min": "E_min (%)", "e_exact": "E_exact (%)", "ru": "RU (%)", "sr": "SR (%)",
          "e_min_inferred": "E_min (%)", "e_exact_inferred": "E_exact (%)"}


@dataclass
class Row:
    """One task of one team under one method."""

    team: int
    method: str
    task: str
    e_min: float
    e_exact: float
    ru: float
    met: bool
    e_min_own: float  # E_min against the strategies the method itself pursued (NaN: none)
    # against the strategies learned from the demonstrations (the paper's reference, which
    # ours optimises against: circular for ours; see docs/results.md)
    e_min_inferred: float
    e_exact_inferred: float
    met_inferred: bool
    success: bool | None  # the task's outcome where the experiment has one (else None)
    relaxed: bool
    status: str
    violations: int  # per team (BC), repeated on its tasks
    seconds: float  # per team, repeated on its tasks
    peak_mib: float  # per method: peak Python heap of one team's call (tracemalloc)


def measured(call: Callable[[], Outcome]) -> tuple[Outcome, float]:
    """Run a method, returning its outcome and the peak of Python heap it allocated (MiB).

    tracemalloc sees Python allocations (numpy arrays included) but not native solver heaps.
    """
    tracemalloc.start()
    try:
        out = call()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return out, peak / 2**20


def rows_for(team: int, method: str, tasks: Sequence[str], out: Outcome, peak_mib: float,
             Q, N, reference: list[np.ndarray], inferred: list[np.ndarray],
             success: Sequence[bool] | None = None) -> list[Row]:
    """One row per task, scored against `reference` (the planted or known strategies) and
    against `inferred` (the strategies learned from the demonstrations)."""
    scores = score_tasks(out.X, Q, N, reference)
    by_inferred = score_tasks(out.X, Q, N, inferred)
    own = [min_mismatch(out.X[m], Q, out.requirements[m]) if out.requirements else float("nan")
           for m in range(len(tasks))]
    return [Row(team, method, t, s.e_min, s.e_exact, s.ru, s.met, own[m],
                by_inferred[m].e_min, by_inferred[m].e_exact, by_inferred[m].met,
                None if success is None else bool(success[m]), out.relaxed, out.status,
                out.violations, out.seconds, peak_mib)
            for m, (t, s) in enumerate(zip(tasks, scores))]


def _q(xs: np.ndarray, p: float) -> float:
    return float(np.percentile(xs, p)) if len(xs) else float("nan")


LIMITS = ("node_limit", "time_limit")  # a search that stopped before its proof


def summarize(rows: Sequence[Row], methods: Sequence[str], meta: dict) -> dict:
    """Per method: median and IQR of each metric (in %), SR, time and memory per team; per
    metric: Kruskal–Wallis and Dunn (BH) p-values between methods (none where
    `meta["errors_tested"]` is False: the rows repeat one allocation per method).

    No headline number is built from unfinished searches (issue 17, item 5): a method's
    rows on teams where its search stopped at a limit are left out of its medians and of
    the tests, and summarised apart ("stopped": how many, and their errors)."""
    out: dict = {"meta": meta, "methods": {}, "tests": {}}
    every = rows
    # `meta["stopped_counted"]`: a stopped search plays its best allocation and counts
    # (StarCraft's battles, issue 38: leaving the largest teams out moved the verdict);
    # it is still counted apart ("stopped")
    rows = list(every) if meta.get("stopped_counted") else \
        [r for r in every if r.status not in LIMITS]
    for m in methods:
        stopped = [r for r in every if r.method == m and r.status in LIMITS]
        rs = [r for r in rows if r.method == m]
        if not rs and not stopped:
            continue
        if not rs:  # every search of this method stopped: nothing to headline
            out["methods"][m] = {"teams": 0, "stopped": _stopped(stopped)}
            continue
        per_team = {r.team: r for r in rs}  # time and memory are per team
        entry: dict = {"tasks_scored": len(rs), "teams": len(per_team)}
        for k in METRICS + INFERRED:
            xs = 100.0 * np.array([getattr(r, k) for r in rs])
            entry[k] = {"median": _q(xs, 50), "q25": _q(xs, 25), "q75": _q(xs, 75),
                        "mean": float(xs.mean())}
        if any(r.success is not None for r in rs):
            wins = [r.success for r in rs if r.success is not None]
            entry["sr"] = 100.0 * sum(wins) / len(wins)
        entry["requirements_met_pct"] = 100.0 * np.mean([r.met for r in rs])
        entry["inferred_met_pct"] = 100.0 * np.mean([r.met_inferred for r in rs])
        secs = np.array([r.seconds for r in per_team.values()])
        entry["seconds"] = {"mean": float(secs.mean()), "sd": float(secs.std()),
                            "median": _q(secs, 50), "max": float(secs.max())}
        entry["peak_mib"] = float(max(r.peak_mib for r in per_team.values()))
        entry["relaxed_teams"] = sum(r.relaxed for r in per_team.values())
        entry["violations"] = int(sum(r.violations for r in per_team.values()))
        entry["stopped"] = _stopped(stopped)
        entry["limit_teams"] = entry["stopped"]["teams"]
        out["methods"][m] = entry
    present = [m for m in methods if out["methods"].get(m, {}).get("teams")]
    # where every row of a method is one allocation repeated (the Robotarium's trials), a
    # test on its errors would compare copies: the experiment says so (meta) and none is made
    if len(present) >= 2 and meta.get("errors_tested", True):
        for k in METRICS + INFERRED:
            c = compare(k, {m: np.array([getattr(r, k) for r in rows if r.method == m])
                            for m in present})
            out["tests"][k] = {
                "kruskal_h": c.kruskal_h, "kruskal_p": c.kruskal_p,
                "dunn_bh": {a: {b: (None if a == b or math.isnan(c.p(a, b)) else c.p(a, b))
                                for b in present} for a in present},
                "mean_rank": dict(zip(present, c.mean_ranks.tolist()))}
            if "ours" in present:  # which way ours differs (stats.Comparison.direction)
                out["tests"][k]["ours_direction"] = {
                    b: c.direction("ours", b, ALPHA) for b in present if b != "ours"}
    judged = {m: {(r.team, r.task): r.success for r in rows if r.method == m
                  and r.success is not None} for m in present}
    if "ours" in present and judged["ours"] and any(judged[m] for m in present if m != "ours"):
        out["tests"]["sr"] = {m: {**asdict(v), "direction": v.direction(ALPHA)}
                              for m, v in paired_success(
            judged["ours"], {m: judged[m] for m in present if m != "ours" and judged[m]}).items()}
    return out


def _stopped(rs: Sequence[Row]) -> dict:
    """The runs that stopped at their limit: how many teams, and their errors (%)."""
    entry: dict = {"teams": len({r.team for r in rs})}
    for k in ("e_min", "e_exact"):
        xs = 100.0 * np.array([getattr(r, k) for r in rs])
        entry[k] = {"median": _q(xs, 50), "q25": _q(xs, 25), "q75": _q(xs, 75)}
    wins = [r.success for r in rs if r.success is not None]
    if wins:  # an experiment with an outcome: what their best allocations won
        entry["won"], entry["judged"] = int(sum(wins)), len(wins)
    return entry


def _fmt(v: float, digits: int = 2) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def p_text(v) -> str:
    """A p-value as the tables print it (— for none)."""
    return "—" if v is None else (f"{v:.1e}" if v < 1e-3 else f"{v:.3f}")


def markdown(summary: dict, title: str) -> str:
    meths = [m for m, e in summary["methods"].items() if e.get("teams")]
    lines = [f"# {title}", ""]
    meta = summary["meta"]
    lines.append(", ".join(f"{k}: {v}" for k, v in meta.items() if not isinstance(v, dict | list)))
    lines += ["", "Medians over (team, task) pairs, [IQR]; lower is better for E, RU is the "
              "share of the team recruited.", ""]
    head = ["method"] + [LABELS[k] for k in METRICS] + ["requirements met (%)"]
    has_sr = any("sr" in e for e in summary["methods"].values())
    if has_sr:
        head.append("SR (%)")
    head += ["s per team (mean ± sd)", "peak MiB", "relaxed teams",
             "stopped (counted)" if meta.get("stopped_counted") else "stopped (left out)",
             "BC violations"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for m in meths:
        e = summary["methods"][m]
        cells = [m] + [f"{_fmt(e[k]['median'])} [{_fmt(e[k]['q25'])}, {_fmt(e[k]['q75'])}]"
                       for k in METRICS]
        cells.append(_fmt(e["requirements_met_pct"], 1))
        if has_sr:
            cells.append(_fmt(e.get("sr", float("nan")), 1))
        cells += [f"{e['seconds']['mean']:.3g} ± {e['seconds']['sd']:.2g}",
                  _fmt(e["peak_mib"], 1), str(e["relaxed_teams"]), str(e["limit_teams"]),
                  str(e["violations"]) if m == "BC" else "—"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += _tests(summary, METRICS, meths)
    lines += _success_tests(summary)
    stopped = {m: e["stopped"] for m, e in summary["methods"].items() if e["stopped"]["teams"]}
    if stopped:
        counted = meta.get("stopped_counted")
        lines += ["", "## Runs stopped at their limit", "",
                  ("Counted in every figure above and below, each with the best allocation "
                   "its search had found" if counted else
                   "Left out of every figure above and below (no headline number comes from "
                   "an unfinished search)")
                  + ": how many teams, and their errors against the reference strategies, "
                  "median [IQR] (%), and the battles their allocations won.", "",
                  "| method | teams | E_min (%) | E_exact (%) | won |", "|---|---|---|---|---|"]
        for m, e in stopped.items():
            lines.append(f"| {m} | {e['teams']} | " + " | ".join(
                f"{_fmt(e[k]['median'])} [{_fmt(e[k]['q25'])}, {_fmt(e[k]['q75'])}]"
                for k in ("e_min", "e_exact"))
                + (f" | {e['won']} of {e['judged']} |" if "judged" in e else " | — |"))
    lines += ["", "## Against the inferred strategies", "",
              "The same errors scored against the strategies learned from the "
              "demonstrations, as the paper's formulas score them. Ours optimises against "
              "exactly these strategies, so this reference favours it by construction; the "
              "table above scores every method against the planted (true) strategies "
              "instead (docs/results.md, \"Two references\").", ""]
    head = ["method"] + [LABELS[k] for k in INFERRED] + ["requirements met (%)"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for m in meths:
        e = summary["methods"][m]
        cells = [m] + [f"{_fmt(e[k]['median'])} [{_fmt(e[k]['q25'])}, {_fmt(e[k]['q75'])}]"
                       for k in INFERRED] + [_fmt(e["inferred_met_pct"], 1)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += _tests(summary, INFERRED, meths)
    return "\n".join(lines) + "\n"


def _tests(summary: dict, metrics: Sequence[str], meths: list[str]) -> list[str]:
    """The p-values of ours against each method, for `metrics`."""
    if not summary["meta"].get("errors_tested", True):
        return ["", "No test on these errors: each method's rows repeat its allocations "
                "(summary.json, `distinct_allocations`), so a p-value would compare copies."]
    if not all(k in summary["tests"] for k in metrics) or "ours" not in meths:
        return []
    lines = ["", "Kruskal–Wallis across methods, then Dunn's test with Benjamini–Hochberg "
             f"adjustment: p-values of ours against each method, and where p < {ALPHA} "
             "whether ours is lower or higher (by mean rank).", ""]
    others = [m for m in meths if m != "ours"]
    lines.append("| metric | Kruskal–Wallis p | " + " | ".join(f"vs {m}" for m in others) + " |")
    lines.append("|" + "---|" * (2 + len(others)))
    for k in metrics:
        t = summary["tests"][k]
        lines.append(f"| {LABELS[k]} | {p_text(t['kruskal_p'])} | "
                     + " | ".join(_directed(t["dunn_bh"]["ours"][m],
                                            t.get("ours_direction", {}).get(m))
                                  for m in others) + " |")
    return lines


def _directed(p, direction: str | None) -> str:
    """A p-value with the way ours differs, where it does ("2.1e-06, ours lower")."""
    return p_text(p) if direction in (None, "no difference") else \
        f"{p_text(p)}, ours {direction}"


def _success_tests(summary: dict) -> list[str]:
    """Ours against each method on success, paired by trial (stats.paired_success)."""
    sr = summary["tests"].get("sr")
    if not sr:
        return []
    lines = ["", "Success, paired by trial (every method meets the same trials): exact "
             "McNemar test, BH-adjusted; ours higher or lower where p < "
             f"{ALPHA}.", "",
             "| vs | trials | ours won, it lost | it won, ours lost | p | ours |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {m} | {t['pairs']} | {t['ours_only']} | {t['other_only']} | {p_text(t['p'])} "
              f"| {t.get('direction', '—')} |" for m, t in sr.items()]
    return lines


def box_plots(rows: Sequence[Row], methods: Sequence[str], path: Path, title: str) -> None:
    """E_min, E_exact and RU per method, side by side, as in the paper's figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meths = [m for m in methods if any(r.method == m for r in rows)]
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.6))
    for ax, k in zip(axes, METRICS):
        data = [100.0 * np.array([getattr(r, k) for r in rows if r.method == m]) for m in meths]
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(range(1, len(meths) + 1), meths)
        ax.set_title(LABELS[k])
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def success_plot(summary: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meths = [m for m, e in summary["methods"].items() if "sr" in e]
    if not meths:
        return
    fig, ax = plt.subplots(figsize=(1.2 * len(meths) + 2, 3.4))
    ax.bar(meths, [summary["methods"][m]["sr"] for m in meths], color="tab:blue")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def read_rows(out: Path) -> list[Row]:
    """The rows a run wrote (rows.csv, with measures.csv's times and memory)."""
    kinds = {fl.name: fl.type for fl in fields(Row)}

    def value(name: str, text: str):
        kind = kinds[name]
        if "bool" in kind:
            return None if text == "" else text == "True"
        return int(text) if kind == "int" else float(text) if kind == "float" else text

    with open(out / "rows.csv", newline="") as f, open(out / "measures.csv", newline="") as g:
        got = [{k: value(k, v) for k, v in row.items()} for row in csv.DictReader(f)]
        measures = [{k: value(k, v) for k, v in row.items() if k in ("seconds", "peak_mib")}
                    for row in csv.DictReader(g)]
    return [Row(**r, **m) for r, m in zip(got, measures, strict=True)]


def resummarize(out: Path) -> dict:
    """A run's summary with its figures and tests recomputed from its rows by this code
    (the rest of summary.json, the experiment's own additions, kept); written back."""
    summary = json.loads((out / "summary.json").read_text())
    rows = read_rows(out)
    methods = list(dict.fromkeys(r.method for r in rows))
    fresh = summarize(rows, methods, summary["meta"])
    summary.update(methods=fresh["methods"], tests=fresh["tests"])
    save_json(out, summary)
    return summary


def save_json(out: Path, summary: dict) -> None:
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def write(out: Path, name: str, rows: Sequence[Row], methods: Sequence[str], meta: dict
          ) -> dict:
    """Write rows.csv, measures.csv, summary.json, summary.md and the plots into `out`; return
    the summary."""
    out.mkdir(parents=True, exist_ok=True)
    # rows.csv holds the results, a function of the seed alone (every solve is bounded by
    # nodes); times and memory, which depend on the machine, go to measures.csv
    measures = ("seconds", "peak_mib")
    names = [fl.name for fl in fields(Row)]
    with open(out / "rows.csv", "w", newline="") as f, \
            open(out / "measures.csv", "w", newline="") as g:
        w, m = csv.writer(f), csv.writer(g)
        w.writerow([n for n in names if n not in measures])
        m.writerow(["team", "method", "task", *measures])
        for r in rows:
            d = asdict(r)
            w.writerow([d[n] for n in names if n not in measures])
            m.writerow([r.team, r.method, r.task, *(d[n] for n in measures)])
    summary = summarize(rows, methods, {"experiment": name, **meta,
                                        "written": time.strftime("%Y-%m-%d %H:%M:%S")})
    save_json(out, summary)
    (out / "summary.md").write_text(markdown(summary, f"Experiment: {name}"))
    box_plots(rows, methods, out / "metrics.png", name)
    success_plot(summary, out / "success.png", name)
    return summary
