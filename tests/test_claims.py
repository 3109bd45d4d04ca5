"""The claims table ("does the paper's claim hold?") counts seeds by direction, and is
recomputed from the rows (issue 38, item 1): a headline that counts a seed where the other
method is the lower one as "ours lower" fails here."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from coalition_fleet.paper.experiments import claims, seeds
from coalition_fleet.paper.stats import ALPHA, HIGHER, LOWER, NONE, compare, paired_success


def test_a_significant_difference_has_a_direction():
    rng = np.random.default_rng(0)
    low, high = rng.normal(0, 1, 80), rng.normal(3, 1, 80)
    c = compare("e", {"ours": high, "X": low, "Y": rng.normal(3, 1, 80)})
    assert c.p("ours", "X") < ALPHA
    assert c.direction("ours", "X", ALPHA) == HIGHER  # significant, but ours is the higher
    assert c.direction("X", "ours", ALPHA) == LOWER
    assert c.direction("ours", "Y", ALPHA) == NONE


def test_paired_success_has_a_direction():
    ours = {k: k < 5 for k in range(60)}  # ours wins 5 trials, the other 40
    other = {k: k < 40 for k in range(60)}
    t = paired_success(ours, {"X": other})["X"]
    assert t.p < ALPHA and t.direction(ALPHA) == LOWER
    t = paired_success(other, {"X": ours})["X"]
    assert t.direction(ALPHA) == HIGHER
    assert paired_success(ours, {"X": ours})["X"].direction(ALPHA) == NONE


def _summary(ours: np.ndarray, other: np.ndarray) -> dict:
    c = compare("e_min", {"ours": ours, "NA": other})
    return {"methods": {m: {"teams": 1, "limit_teams": 0,
                            **{k: {"median": 0.0} for k in
                               ("e_min", "e_exact", "ru", "e_min_inferred",
                                "e_exact_inferred")}} for m in ("ours", "NA")},
            "tests": {"e_min": {"dunn_bh": {"ours": {"NA": c.p("ours", "NA")}},
                                "ours_direction": {"NA": c.direction("ours", "NA", ALPHA)}}},
            "meta": {}}


def test_a_seed_where_the_other_is_lower_counts_against_the_claim():
    """Issue 38: against NA, a seed counted as "ours lower" was one where NA was lower."""
    rng = np.random.default_rng(1)
    per_seed = {0: _summary(rng.normal(3, 1, 50), rng.normal(0, 1, 50)),  # NA lower
                1: _summary(rng.normal(0, 1, 50), rng.normal(0, 1, 50)),  # no difference
                2: _summary(rng.normal(0, 1, 50), rng.normal(3, 1, 50))}  # ours lower
    agg = seeds.across(per_seed)
    c = agg["ours_vs"]["NA"]["e_min"]
    assert (c["lower"], c["higher"], c["no_difference"]) == (1, 1, 1)
    assert c["significant"] == 2  # what the old headline counted as "ours lower"
    claim = claims.Directional("ours lower", ("e_min",), ("NA",), LOWER)
    measured, verdict = claims.directional(claim, agg)
    assert "NA lower 1, higher 1 of 3" in measured
    assert verdict == "reversed on 1/3: NA (E_min)"


def _recount(seed_dir, metric: str, other: str) -> str | None:
    """Ours against `other` in `metric` on one seed, computed from rows.csv alone: Dunn's
    test (BH over every pair, as scikit-posthocs adjusts it) over the finished searches,
    the direction by mean rank of the pooled sample."""
    import pandas as pd
    import scikit_posthocs as sp

    rows = [r for r in csv.DictReader(open(seed_dir / "rows.csv"))
            if r["status"] not in ("node_limit", "time_limit")]
    frame = pd.DataFrame({"method": [r["method"] for r in rows],
                          "value": [float(r[metric]) for r in rows]})
    methods = list(dict.fromkeys(frame["method"]))
    if frame["value"].nunique() == 1:
        return NONE
    p = sp.posthoc_dunn(frame, val_col="value", group_col="method", p_adjust="fdr_bh")
    ranks = frame.assign(rank=frame["value"].rank()).groupby("method")["rank"].mean()
    assert set(methods) >= {"ours", other}
    if not p.loc["ours", other] < ALPHA:
        return NONE
    return LOWER if ranks["ours"] < ranks[other] else HIGHER


@pytest.mark.slow
def test_the_claims_table_is_recomputed_from_the_rows(tmp_path):
    """Two quick seeds of the numerical experiment: every "lower a, higher b of n" of the
    claims table written by the command is what the rows give."""
    from coalition_fleet.paper.experiments import run_many

    run_many("numerical", tmp_path, seeds=2, quick=True)
    table = json.loads((tmp_path / "claims.json").read_text())
    assert table["command"].startswith("coalition-fleet experiment numerical")
    assert table["commit"]
    assert (tmp_path / "claims.md").read_text().count("| numerical |") == len(table["rows"])
    row = next(r for r in table["rows"] if "p < 1e-5" in r[1])
    for metric, text in zip(("e_min", "e_exact"), row[2].split(" — ")):
        for other in ("NH", "NC", "NA", "BC", "RA"):
            got = [_recount(tmp_path / f"seed-{s}", metric, other) for s in (0, 1)]
            expected = f"{other} lower {got.count(LOWER)}, higher {got.count(HIGHER)} of 2"
            assert expected in text, (metric, other, text)
    # and resuming recomputes the same table from the rows alone
    before = (tmp_path / "claims.md").read_text()
    run_many("numerical", tmp_path, seeds=2, quick=True, resume=True)
    assert (tmp_path / "claims.md").read_text() == before
    assert re.search(r"learned per task", before)


RECORDS = sorted((Path(__file__).parent.parent / "benchmarks" / "history"
                  / "paper-runs").glob("*/claims.json"))


@pytest.mark.parametrize("record", RECORDS, ids=[r.parent.name for r in RECORDS])
def test_the_recorded_claims_are_the_rows_and_docs_show_them(record, tmp_path):
    """A recorded five-seed run (benchmarks/history/paper-runs/<run>/: each seed's rows and
    summary, gzipped, and the claims the command wrote): the claims recomputed from the
    rows by this code are the recorded ones, and docs/results.md's claims table shows each
    of them as recorded."""
    import gzip
    import shutil

    from coalition_fleet.paper.experiments.report import resummarize

    run = record.parent
    saved = json.loads(record.read_text())
    name = run.name.split("-")[0]
    summaries = {}
    for seed_dir in sorted(run.glob("seed-*")):
        where = tmp_path / seed_dir.name
        where.mkdir()
        for f in seed_dir.iterdir():
            if f.suffix == ".gz":
                with gzip.open(f) as src, open(where / f.stem, "wb") as dst:
                    shutil.copyfileobj(src, dst)
            else:
                shutil.copy(f, where / f.name)
        summaries[int(seed_dir.name.split("-")[1])] = resummarize(where)
    agg = seeds.across(summaries)
    again = claims.rows(name, agg, [summaries[s] for s in sorted(summaries)])
    assert [list(r) for r in again] == saved["rows"]
    doc = (Path(__file__).parent.parent / "docs" / "results.md").read_text()
    for row in saved["rows"]:
        assert f"| {' | '.join(row)} |" in doc, row[1]
