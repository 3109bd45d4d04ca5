"""One experiment under several seeds, and what holds across them (issue 17, item 2).

A verdict drawn from one seed rests on one draw of the planted strategies, the expert
demonstrations and the target teams.  `run_seeds` runs the experiment once per seed, each
into `<out>/seed-<k>/` (every file a single run writes), then summarises across the seeds in
`<out>/seeds.json` and `<out>/seeds.md`: per method and metric, the median of the per-seed
medians with their range; per comparison of ours against another method, the range of the
p-values and, per seed, which way ours differs: lower, higher or no difference (p ≥ 0.05).
A two-sided test's "significant" is not "ours lower": the counts keep the two apart.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from coalition_fleet.paper.experiments.report import (
    INFERRED,
    LABELS,
    METRICS,
    p_text,
    resummarize,
)
from coalition_fleet.paper.stats import ALPHA, HIGHER, LOWER, NONE


def across(summaries: dict[int, dict]) -> dict:
    """What holds across seeds, from each seed's summary (report.summarize)."""
    seeds = sorted(summaries)
    methods = [m for m in summaries[seeds[0]]["methods"]  # those with finished runs throughout
               if all(summaries[s]["methods"].get(m, {}).get("teams") for s in seeds)]
    out: dict = {"seeds": seeds, "alpha": ALPHA, "methods": {}, "ours_vs": {}}
    for m in methods:
        entry = {}
        for k in METRICS + INFERRED:
            meds = np.array([summaries[s]["methods"][m][k]["median"] for s in seeds])
            entry[k] = {"median": float(np.median(meds)), "min": float(meds.min()),
                        "max": float(meds.max()), "per_seed": meds.tolist()}
        srs = [summaries[s]["methods"][m].get("sr") for s in seeds]
        if all(v is not None for v in srs):  # experiments with an outcome: the success rate
            entry["sr"] = {"median": float(np.median(srs)), "min": float(min(srs)),
                           "max": float(max(srs)), "per_seed": srs}
        entry["limit_teams"] = [summaries[s]["methods"][m]["limit_teams"] for s in seeds]
        out["methods"][m] = entry
    if "ours" in methods:
        for other in (m for m in methods if m != "ours"):
            per = {}
            for k in METRICS + INFERRED:
                tests = [summaries[s]["tests"].get(k, {}) for s in seeds]
                ps = [t.get("dunn_bh", {}).get("ours", {}).get(other) for t in tests]
                ds = [t.get("ours_direction", {}).get(other) if p is not None else None
                      for t, p in zip(tests, ps)]
                got = [p for p in ps if p is not None]
                per[k] = {"min": min(got) if got else None, "max": max(got) if got else None,
                          "significant": sum(p < ALPHA for p in got), "of": len(got),
                          "per_seed": ps, **_directions(ds)}
            srs = [summaries[s]["tests"].get("sr", {}).get(other) for s in seeds]
            if all(t is not None for t in srs):  # success, paired by trial
                ps = [t["p"] for t in srs]
                per["sr"] = {"min": min(ps), "max": max(ps), "of": len(ps),
                             "significant": sum(p < ALPHA for p in ps), "per_seed": ps,
                             **_directions([t.get("direction") for t in srs])}
            out["ours_vs"][other] = per
    return out


def _directions(per_seed: list[str | None]) -> dict:
    """Per seed, which way ours differs, and on how many seeds each way."""
    return {"direction_per_seed": per_seed, "lower": per_seed.count(LOWER),
            "higher": per_seed.count(HIGHER), "no_difference": per_seed.count(NONE)}


def directed_text(c: dict) -> str:
    """A comparison across seeds as the tables print it: "lower 3, higher 1 of 5"."""
    return f"lower {c['lower']}, higher {c['higher']} of {c['of']}"


def markdown(name: str, agg: dict) -> str:
    seeds = agg["seeds"]
    lines = [f"# Experiment: {name}, {len(seeds)} seeds ({seeds[0]}–{seeds[-1]})", "",
             "Each cell: the median over seeds of the per-seed medians (%), and their range "
             "(SR: of the per-seed success rates). "
             "Each seed's own tables are in `seed-<k>/summary.md`.", ""]
    # the success rate (one number per seed, not a median) beside the first table's errors
    sr = ("sr",) if agg["methods"] and all("sr" in e for e in agg["methods"].values()) else ()
    for title, keys, shown in (("Against the planted (true) strategies", METRICS, METRICS + sr),
                               ("Against the inferred (learned) strategies", INFERRED,
                                INFERRED)):
        lines += [f"## {title}", "", "| method | " + " | ".join(LABELS[k] for k in shown)
                  + " | teams stopped at the limit, per seed |", "|" + "---|" * (len(shown) + 2)]
        for m, e in agg["methods"].items():
            lines.append(f"| {m} | " + " | ".join(
                f"{e[k]['median']:.2f} [{e[k]['min']:.2f}, {e[k]['max']:.2f}]" for k in shown)
                + f" | {', '.join(map(str, e['limit_teams']))} |")
        if agg["ours_vs"]:
            lines += ["", f"Ours against each method (Dunn, BH-adjusted; SR: exact McNemar "
                      f"paired by trial, BH-adjusted): the range of p over "
                      f"the seeds, and on how many seeds ours is significantly lower and "
                      f"on how many higher (p < {agg['alpha']}, two-sided, the direction "
                      f"by mean rank; SR by discordant trials).", "",
                      "| metric | " + " | ".join(f"vs {m}" for m in agg["ours_vs"]) + " |",
                      "|" + "---|" * (len(agg["ours_vs"]) + 1)]
            paired = keys == METRICS and all("sr" in per for per in agg["ours_vs"].values())
            for k in keys + (("sr",) if paired else ()):
                cells = []
                for per in agg["ours_vs"].values():
                    c = per[k]
                    span = f"{p_text(c['min'])}–{p_text(c['max'])}"
                    cells.append("—" if c["min"] is None else
                                 f"{span} ({directed_text(c)})")
                lines.append(f"| {LABELS[k]} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


COMPLETE = "complete.json"  # written into a seed's directory once its run has finished


def run_seeds(run_one: Callable[[Path, int], dict], name: str, out: Path,
              seeds: Sequence[int], params: dict | None = None, resume: bool = False
              ) -> dict:
    """Run `run_one(dir, seed)` for each seed into `out/seed-<k>`, then summarise across.

    A full sweep runs for hours, so each finished seed is marked (`COMPLETE`, with `params`:
    the command's experiment, quick and regime).  With `resume`, a seed whose directory is
    marked with the same parameters is read back instead of run again: every result is a
    function of the seed and the code (the searches are bounded by nodes), so a rerun would
    write the same rows.  An unmarked or differently marked directory is run afresh.
    """
    made = provenance(name, params, seeds)  # before the run: the code that ran it
    summaries = {}
    for s in seeds:
        where = out / f"seed-{s}"
        mark = {**(params or {}), "seed": s}
        marker = where / COMPLETE
        if resume and marker.is_file() and _read_json(marker) == mark and \
                (where / "summary.json").is_file():
            # its figures and tests recomputed from its rows by this code (the rows are a
            # function of the seed and the experiment's code; the statistics may be newer)
            summaries[s] = resummarize(where)
            continue
        marker.unlink(missing_ok=True)
        summaries[s] = run_one(where, s)
        marker.write_text(json.dumps(mark, sort_keys=True) + "\n")
    agg = across(summaries)
    out.mkdir(parents=True, exist_ok=True)
    (out / "seeds.json").write_text(json.dumps({"experiment": name, **made, **agg}, indent=2)
                                    + "\n")
    (out / "seeds.md").write_text(markdown(name, agg))
    from coalition_fleet.paper.experiments import claims

    claims.write(out, name, agg, [summaries[s] for s in seeds], made)
    return agg


def provenance(name: str, params: dict | None, seeds: Sequence[int]) -> dict:
    """The command that made a run, and the commit of the code that ran it ("+ changes"
    when the checkout had uncommitted changes; "unknown" outside a git checkout)."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here,
                                capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True,
                               check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", ""
    p = params or {}
    command = (f"coalition-fleet experiment {name} --out DIR --seed {seeds[0]} "
               f"--seeds {len(seeds)}" + (" --quick" if p.get("quick") else "")
               + (f" --regime {p['regime']}" if p.get("regime") else ""))
    return {"command": command, "commit": commit + (" + changes" if dirty else "")}


def _read_json(path: Path) -> object:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
