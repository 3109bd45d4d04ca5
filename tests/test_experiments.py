"""Each experiment's --quick run writes its files; ours meets the requirements (E_min = 0)
wherever the strict program is feasible."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from coalition_fleet.cli import main
from coalition_fleet.paper.experiments import EXPERIMENTS, run

# one worker runs them all, so the quick runs of `results` are made once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("experiments")]


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = {}
    for name in EXPERIMENTS:
        d = tmp_path_factory.mktemp(name)
        out[name] = (d, run(name, d, seed=0, quick=True))
    return out


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_quick_run_writes_rows_summary_and_plots(results, name):
    d, summary = results[name]
    for f in ("rows.csv", "summary.json", "summary.md", "metrics.png"):
        assert (d / f).stat().st_size > 0, f
    assert json.loads((d / "summary.json").read_text())["methods"].keys() == \
        summary["methods"].keys()
    rows = list(csv.DictReader(open(d / "rows.csv")))
    assert {r["method"] for r in rows} == set(summary["methods"])
    for r in rows:  # every metric is a finite percentage-able number
        assert all(np.isfinite(float(r[k])) for k in ("e_min", "e_exact", "ru"))
    md = (d / "summary.md").read_text()
    assert "ours" in md
    if summary["meta"].get("errors_tested", True):
        assert "Kruskal–Wallis" in md
    else:  # the Robotarium: one allocation repeated per method, no test on copies
        assert "No test on these errors" in md and "Kruskal–Wallis" not in md
    assert "## Against the inferred strategies" in md  # both references (issue 17, item 3)
    for r in rows:
        assert all(np.isfinite(float(r[k])) for k in ("e_min_inferred", "e_exact_inferred"))


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_ours_meets_every_requirement_when_the_program_is_strictly_feasible(results, name):
    """E_min against the strategies ours pursued (learned ones, where learning is part of
    the experiment) is 0 on every team the strict program could staff."""
    d, _ = results[name]
    rows = [r for r in csv.DictReader(open(d / "rows.csv")) if r["method"] == "ours"]
    strict = [r for r in rows if r["relaxed"] == "False" and r["status"] == "optimal"]
    assert strict or name == "starcraft"  # starcraft's quick teams may all be short
    for r in strict:
        assert float(r["e_min_own"]) == 0.0


def test_robotarium_success_is_simulated_and_ours_succeeds_most(results):
    _, summary = results["robotarium"]
    sr = {m: e["sr"] for m, e in summary["methods"].items()}
    assert sr["ours"] >= 80.0 and sr["ours"] >= max(sr["NH"], sr["NC"], sr["RA"]), sr
    assert "simulated execution" in summary["meta"]["success"]


def test_starcraft_demonstrations_are_coalitions_that_win_in_the_simulator(results):
    """Issue 17, item 6: the demonstrations are searched for in the simulator, not derived
    from the paper's table.  Each found coalition wins every one of its expert's battles,
    one unit fewer does not, and learning is then measured against the paper's table."""
    from coalition_fleet.paper.experiments import skirmish, starcraft
    from coalition_fleet.paper.scenarios import load

    _, summary = results["starcraft"]
    meta = summary["meta"]
    sc = load("starcraft")
    species = skirmish.species_of(sc)
    names = [s.name for s in species]
    enemy = starcraft.counts(sc["enemy"], names)
    rng = np.random.default_rng([0, 3])  # the run's stream: the experts' seeds come first
    experts = [starcraft.Expert(mix, float(rng.uniform(*starcraft.SHARE)) if len(mix) > 1
                                else 1.0,
                                tuple(int(s) for s in rng.integers(2**62,
                                                                   size=starcraft.DEMO_BATTLES)))
               for mix in starcraft.MIXES for _ in range(starcraft.EXPERTS)]
    found = meta["demonstration_search"]["experts"]
    assert len(found) == meta["demonstrations"] == 9
    for e, f in zip(experts, found):
        assert tuple(f["mix"]) == e.mix and f["share"] == e.share
        n = sum(f["coalition"].values())
        assert f["coalition"] == e.coalition(n)
        both = np.array([starcraft.counts(e.coalition(size), names)
                         for size in (n, n - 1) for _ in e.seeds])
        won = skirmish.fight(species, both, enemy, list(e.seeds) * 2).won.reshape(2, -1)
        assert won[0].sum() >= starcraft.DEMO_WINS > won[1].sum(), f
        # issue 38: reliable on battles no expert saw, not just on its own
        assert f["fresh_wins"] >= starcraft.RELIABLE * starcraft.FRESH_BATTLES - 3, f
    assert meta["demonstrations_reliable"] == sum(
        f["fresh_wins"] >= starcraft.RELIABLE * starcraft.FRESH_BATTLES for f in found)
    # every team counts: a stopped search's rows are in the figures, and counted apart
    assert meta["stopped_counted"]
    for m, e in summary["methods"].items():
        assert e["teams"] == meta["target_teams"], m
    assert meta["learned_strategies"] >= 1
    assert len(meta["paper_table_to_learned"]) == 3  # the distances are reported
    assert all(d >= 0 for d in meta["paper_table_to_learned"])
    assert 0 <= meta["model_agreement_pct"] <= 100
    assert "simulator" in meta["success"]
    rows = list(csv.DictReader(open(results["starcraft"][0] / "rows.csv")))
    assert {r["success"] for r in rows} <= {"True", "False"}  # every battle was fought


def test_a_teams_battles_are_independent_draws(results):
    """The four battles of a team are four seeds (the audit found four copies of one
    battle): pairwise distinct, and the simulator places the enemy differently in each."""
    from coalition_fleet.paper.experiments import skirmish
    from coalition_fleet.paper.scenarios import load

    _, summary = results["starcraft"]
    seeds = summary["meta"]["battle_seeds"]
    assert len(seeds) == summary["meta"]["target_teams"]
    flat = [s for team in seeds for s in team]
    assert all(len(team) == 4 for team in seeds) and len(set(flat)) == len(flat)
    sc = load("starcraft")
    species = skirmish.species_of(sc)
    enemy = np.array([sc["enemy"].get(s.name, 0) for s in species])
    placed = skirmish.Battles(species, np.repeat(enemy[None], 4, 0), enemy, seeds[0]).enemy.pos
    assert all(not np.allclose(placed[0], placed[k]) for k in range(1, 4))


@pytest.mark.parametrize("name", ["numerical", "starcraft"])
def test_an_experiment_gives_the_same_rows_on_a_loaded_machine(results, tmp_path, name):
    """Every solve is bounded by nodes, not seconds, and every battle by simulated time:
    the same seed gives the same rows.csv byte for byte, with a CPU-bound process beside the
    second run (issue 17)."""
    import subprocess
    import sys

    first, _ = results[name]
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        run(name, tmp_path, seed=0, quick=True)
    finally:
        hog.kill()
        hog.wait()
    assert (tmp_path / "measures.csv").exists()
    if name == "numerical":  # no quick search stops at its limit
        assert (tmp_path / "rows.csv").read_bytes() == (first / "rows.csv").read_bytes()
        return
    # StarCraft's quick design has a team on which NH, NC and NA stop at the node limit,
    # and a search stopped there can take another path when ProxSuite's bounds differ in
    # their last bits (docs/solver.md): its allocation, and so its battles, may differ.
    # Every finished search's rows, battles included, are byte-identical, and so is which
    # searches stopped.
    def lines(path):
        rows = path.read_bytes().splitlines()
        return [r for r in rows if b",node_limit," not in r], \
            [r.split(b",")[:3] for r in rows if b",node_limit," in r]
    again, before = lines(tmp_path / "rows.csv"), lines(first / "rows.csv")
    assert again[0] == before[0] and again[1] == before[1]
    assert len(again[0]) > len(again[1])  # most rows are compared whole


def test_several_seeds_are_summarised_and_each_is_its_single_run(results, tmp_path):
    """Issue 17, item 2: a verdict from one seed is one draw's.  `--seeds N` runs N seeds,
    each as the single run of that seed would (seed 0 here: byte-identical rows), and says
    what holds across them: per-seed medians and their range, p-value ranges."""
    assert main(["experiment", "robotarium", "--out", str(tmp_path), "--quick",
                 "--seeds", "2"]) == 0
    single, _ = results["robotarium"]
    assert (tmp_path / "seed-0" / "rows.csv").read_bytes() == (single / "rows.csv").read_bytes()
    agg = json.loads((tmp_path / "seeds.json").read_text())
    assert agg["seeds"] == [0, 1]
    for m, e in agg["methods"].items():
        for k in ("e_min", "e_exact", "ru", "e_min_inferred", "e_exact_inferred"):
            per = e[k]["per_seed"]
            assert len(per) == 2 and e[k]["min"] == min(per) and e[k]["max"] == max(per), (m, k)
            summary = json.loads((tmp_path / "seed-1" / "summary.json").read_text())
            assert per[1] == summary["methods"][m][k]["median"]
        assert e["sr"]["per_seed"][1] == summary["methods"][m]["sr"]  # an outcome: SR too
    for other, per in agg["ours_vs"].items():
        assert 0 <= per["e_min"]["significant"] <= per["e_min"]["of"] <= 2, other
    md = (tmp_path / "seeds.md").read_text()
    assert "2 seeds (0–1)" in md and "Against the inferred (learned) strategies" in md
    assert "| SR (%) |" in md
    with pytest.raises(SystemExit) as refused:  # argparse: at least 1
        main(["experiment", "robotarium", "--out", str(tmp_path / "x"), "--seeds", "0"])
    assert refused.value.code == 2
    # --resume keeps the seeds this command finished, and reruns a seed marked otherwise
    written = {k: (tmp_path / f"seed-{k}" / "rows.csv").stat().st_mtime_ns for k in (0, 1)}
    (tmp_path / "seed-1" / "complete.json").write_text('{"seed": 1}\n')  # another command's
    assert main(["experiment", "robotarium", "--out", str(tmp_path), "--quick",
                 "--seeds", "2", "--resume"]) == 0
    assert (tmp_path / "seed-0" / "rows.csv").stat().st_mtime_ns == written[0]
    assert (tmp_path / "seed-1" / "rows.csv").stat().st_mtime_ns != written[1]
    assert json.loads((tmp_path / "seeds.json").read_text()) == agg


def test_the_quick_grid_on_a_dask_cluster_gives_the_rows_of_a_local_run(results, tmp_path):
    """Issue 17, item 8: work items run on an existing engine.  The quick grid's (method,
    team) runs go to a local Dask cluster of two worker processes; the rows are those of
    the default run (a local process pool), byte for byte."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        assert main(["experiment", "grid", "--out", str(tmp_path), "--quick",
                     "--scheduler", cluster.scheduler_address]) == 0
    local, _ = results["grid"]
    assert (tmp_path / "rows.csv").read_bytes() == (local / "rows.csv").read_bytes()
    for cell in ("S2_M2", "S4_M3"):
        assert (tmp_path / cell / "rows.csv").read_bytes() == \
            (local / cell / "rows.csv").read_bytes()
    assert main(["experiment", "grid", "--out", str(tmp_path / "x"), "--quick",
                 "--scheduler", "nowhere"]) == 2  # one line: not an address


def test_the_numerical_world_is_drawn_in_the_papers_regime_and_recovery_is_reported(results):
    """Issue 17, item 4: planted strategies apart, a mix of under-resourced teams (a third,
    our reading of "a mix of under-, sufficiently-, and over-resourced teams"), and how well
    learning found the planted strategies in the summary."""
    _, summary = results["numerical"]
    meta = summary["meta"]
    assert meta["regime"]["name"] == "paper"
    assert meta["under_resourced_teams"] == round(meta["target_teams"] / 3)
    for task in meta["recovery"]:
        assert task["planted"] == 3 and 1 <= task["learned"] <= 6
        assert task["planted_separation"] >= meta["regime"]["separation"]
        assert len(task["relative_distance"]) == 3
        # issue 38, item 4: the floor a perfect clustering reaches (the mean of the
        # demonstrations aimed at each planted strategy), and the clusters against the aims
        assert len(task["demonstrated_distance"]) == 3
        assert all(d is None or d >= 0 for d in task["demonstrated_distance"])
        assert -1 <= task["rand_index_to_aims"] <= 1


def test_classifying_a_team_stops_at_its_first_allocation_with_the_full_searchs_verdict():
    """`under_resourced` stops at the first strict allocation; its verdict (infeasible, an
    allocation, or neither within the nodes) is the full search's within the same nodes."""
    from coalition_fleet.allocation.solver import allocate
    from coalition_fleet.paper.experiments.numerical import REGIMES, design, under_resourced

    rng = np.random.default_rng(0)
    _, Y, draw = design(rng, 6, 3, 4, 3, n_min=2, n_max=14, regime=REGIMES["paper"])
    # a team drawn around the strategies' scale, and cut to a half and a third
    teams = [(Q, N // k) for Q, N in (draw() for _ in range(4)) for k in (1, 2, 3)]
    verdicts = set()
    for limit in (5, 200):
        for Q, N in teams:
            full = allocate(Q, N, Y, "strict", None, limit)
            expected = True if full.status == "infeasible" else \
                False if full.X is not None else None
            assert under_resourced(Q, N, Y, limit) is expected
            verdicts.add(expected)
    assert verdicts == {True, False, None}  # every verdict was met


def test_a_mix_of_teams_out_of_reach_is_completed_with_the_other_kind_and_counted():
    from coalition_fleet.paper.experiments.numerical import REGIMES, target_teams

    Y = [np.array([[1.0, 1.0]])]  # one task, one strategy: one robot of each species
    Q = np.eye(2)
    drawn = []

    def alternating():  # a team that meets it, then one that cannot, then ...
        drawn.append(len(drawn))
        return Q, np.array([5, 5]) if len(drawn) % 2 else np.array([0, 3])

    teams, under = target_teams(alternating, Y, 3, REGIMES["paper"], 50)
    assert [int(N.sum()) for _, N in teams] == [10, 3, 10] and under == 1  # a third, as drawn
    assert len(drawn) == 3

    def never_short():
        drawn.append(len(drawn))
        return Q, np.array([5, 5])

    drawn.clear()
    teams, under = target_teams(never_short, Y, 3, REGIMES["paper"], 50)
    assert len(teams) == 3 and under == 0  # completed with teams that meet it, and counted
    assert len(drawn) == 200 * 3  # MAX_DRAWS × n draws were tried first


def test_robotarium_learns_its_strategies_and_scores_against_the_table(results):
    """Issue 38, item 3: ours and NC learn from the seed's demonstrations; the paper's table
    is the reference only.  The learned strategies are the learner's on the same
    demonstrations, and the capability check's agreement with the simulation is counted
    from the rows."""
    from coalition_fleet.allocation.documents import parse_demonstrations
    from coalition_fleet.learning.learn import StrategyLearner
    from coalition_fleet.paper.experiments import robotarium

    d, summary = results["robotarium"]
    meta = summary["meta"]
    rng = np.random.default_rng([0, 4])  # the run's stream: the demonstrations come first
    traits, tasks, demos = parse_demonstrations(robotarium.demonstrations(24, rng))
    learned = StrategyLearner().fit(demos, traits, tasks).strategies_.requirements()
    assert meta["learned"] == {t: np.round(y, 2).tolist() for t, y in zip(tasks, learned)}
    rows = list(csv.DictReader(open(d / "rows.csv")))
    check = meta["check_against_simulation"]["all"]
    assert check["rows"] == len(rows)
    assert check["agree"] == sum(r["met"] == r["success"] for r in rows)
    assert check["done_not_met"] == sum(r["success"] == "True" and r["met"] == "False"
                                        for r in rows)
    # one allocation repeated over the trials: no p-value on its errors
    assert meta["distinct_allocations"]["ours"] == 1 and not meta["errors_tested"]
    assert "e_min" not in summary["tests"] and "sr" in summary["tests"]
