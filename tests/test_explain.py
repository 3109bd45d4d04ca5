"""Why idle robots stay idle, in the operator's terms (allocation/explain.py, issue 35): one
of five ground robots gone, three healthy ones idle under a relaxed plan looked like a bug."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from support.fleet import ROOT

from coalition_fleet.allocation.documents import load_json, parse_problem
from coalition_fleet.allocation.explain import explain
from coalition_fleet.allocation.solver import allocate


def _team(ground: int, aerial: int) -> dict:
    doc = load_json(ROOT / "examples" / "robotarium.json")
    doc["species"][0]["count"], doc["species"][1]["count"] = ground, aerial
    return doc


def _objective(Q, required, X) -> float:
    """Σ_m ‖required_m − Qᵀx_m‖², computed here from the problem's definition."""
    return float(sum(np.sum((np.asarray(r) - x @ Q) ** 2) for r, x in zip(required, X)))


def test_idle_robots_are_explained_by_what_one_more_would_add_and_save():
    for ground, aerial, idle_species in ((4, 4, "ground"), (5, 3, "aerial")):
        team, library, _, _ = parse_problem(_team(ground, aerial))
        Y = library.requirements()
        alloc = allocate(team.Q, team.N, Y, "auto", 10)
        assert alloc.relaxed and alloc.status == "optimal"
        out = explain(team.Q, team.N, Y, alloc, list(library.task_names),
                      list(library.traits), list(team.species))
        assert out["idle"][idle_species] == 3
        why = out["idle_why"][idle_species]
        m = list(library.task_names).index(why["task"])
        required = [Y[k][int(alloc.strategy[k])] for k in range(len(Y))]
        more = alloc.X.copy()
        more[m, list(team.species).index(idle_species)] += 1
        # the words' figures are the objective's own change, checked against its definition
        change = _objective(team.Q, required, more) - _objective(team.Q, required, alloc.X)
        assert np.isclose(why["cost"] - why["saves"], change) and change > 0
        assert why["adds"] and why["strategy"] == int(alloc.strategy[m])
        assert f"3 {idle_species}: one more on {why['task']} would add" in out["summary"]
        assert f"+{why['cost']:.3g} mismatch, more than the {why['saves']:.3g} it saves" \
            in out["summary"]
        # and no other task would cost less for one more of them
        for k in range(len(Y)):
            other = alloc.X.copy()
            other[k, list(team.species).index(idle_species)] += 1
            assert _objective(team.Q, required, other) - \
                _objective(team.Q, required, alloc.X) >= change - 1e-9


def test_solve_says_why_the_idle_robots_stay_idle(tmp_path):
    team = tmp_path / "team.json"
    doc = _team(4, 4)
    team.write_text(json.dumps({"species": doc["species"]}))
    out = subprocess.run([sys.executable, "-m", "coalition_fleet.cli", "solve", "--strategies",
                          str(ROOT / "examples" / "robotarium.json"), str(team)],
                         capture_output=True, text=True, timeout=120,
                         env={"COLUMNS": "200", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-2000:]
    line = next(ln for ln in out.stdout.splitlines() if "idle, why:" in ln)
    assert "3 ground: one more on" in line and "mismatch" in line and "it saves" in line
