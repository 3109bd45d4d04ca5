"""Anytime plans on real Zenoh: a fleet-scale team (8 tasks, 10 species, 6 traits, 5 strategies
per task, 20–100 robots per species) gets a plan within the planning budget, marked
improving, and a final plan once the search ends: a better allocation moves robots only when
it gains more than the threshold."""

from __future__ import annotations

import numpy as np
import pytest
from support.crowd import Crowd, Watcher
from support.fleet import ARRIVAL_QUIET_S, free_port, wait

from coalition_fleet.allocation.anytime import AnytimeSolve
from coalition_fleet.allocation.model import StrategyLibrary, TaskStrategies
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.fleets import TaskSpec
from coalition_fleet.paper.instances import numerical_design

FLEET = "depot"


def fleet_scale(seed: int = 0):
    inst = numerical_design(np.random.default_rng(seed), 1, S=10, U=6, M=8, P=5, n_min=20,
                            n_max=100)[0]
    traits = [f"t{u}" for u in range(inst.Q.shape[1])]
    species = {f"s{k}": dict(zip(traits, map(float, q))) for k, q in enumerate(inst.Q)}
    library = StrategyLibrary(tuple(traits), tuple(TaskStrategies(f"task{m}", Ym)
                                                   for m, Ym in enumerate(inst.Y)))
    return inst, species, library


def run_fleet(threshold: float, time_limit_s: float = 3.0):
    """The whole team joins; returns every plan for the whole team, in order."""
    inst, species, library = fleet_scale()
    ep = f"tcp/127.0.0.1:{free_port()}"
    tasks = [TaskSpec(t.name) for t in library.tasks]
    size = int(inst.N.sum())
    with Coordinator(FLEET, tasks, library, router_config([ep]), debounce_s=0.05,
                     time_limit_s=time_limit_s, planning_budget_s=0.25,
                     improve_threshold=threshold, explain_alternatives=False,
                     settle_quiet_s=ARRIVAL_QUIET_S):
        crowd, watcher = Crowd(ep, FLEET, species), Watcher(ep, FLEET)
        try:
            for k, n in enumerate(inst.N):
                for i in range(int(n)):
                    crowd.join(f"s{k}-{i}", f"s{k}")

            def whole(plan) -> bool:
                return sum(plan.get("team", {}).values()) == size

            def concluded() -> bool:
                with watcher._lock:
                    full = [p for _, p in watcher.plans if whole(p)]
                return bool(full) and not full[-1]["improving"]

            assert wait(concluded, timeout=60 + 2 * time_limit_s), "no final plan"
            with watcher._lock:
                return [p for _, p in watcher.plans if whole(p)]
        finally:
            crowd.close()
            watcher.close()


@pytest.mark.slow
def test_a_fleet_scale_team_gets_an_improving_plan_then_a_final_one():
    plans = run_fleet(threshold=0.0)
    first, last = plans[0], plans[-1]
    assert first["improving"] and first["status"] == "improving" and not first["optimal"]
    assert first["bound"] is None and len(first["assignments"]) > 0
    assert not last["improving"] and last["bound"] is not None
    assert last["optimal"] == (last["status"] == "optimal")
    assert last["objective"] <= first["objective"]
    assert last["bound"] <= last["objective"] + 1e-9 * abs(last["objective"])
    if last["objective"] < first["objective"]:  # threshold 0: every gain moves robots
        assert last["reason"].startswith("improved") and last["assignments"] != \
            first["assignments"]
    else:
        assert "kept" in last["reason"] and last["assignments"] == first["assignments"]


@pytest.mark.slow
def test_an_improvement_below_the_threshold_moves_no_robot():
    plans = run_fleet(threshold=1.0)  # no improvement can gain 100 %
    first, last = plans[0], plans[-1]
    assert first["improving"] and not last["improving"]
    assert last["assignments"] == first["assignments"]
    assert last["objective"] == pytest.approx(first["objective"])
    assert "kept" in last["reason"]
    assert last["status"] in ("optimal", "kept", "time_limit")


@pytest.mark.slow
def test_a_cancelled_search_stops_and_says_so():
    inst, _, _ = fleet_scale()
    job = AnytimeSolve(inst.Q, inst.N, inst.Y, "auto", time_limit_s=None, node_limit=10**9)
    job.start()
    assert job.wait_first(60) and job.best is not None
    job.cancel()
    assert job.wait(60)
    assert job.result.status == "cancelled" and job.result.X is not None
    assert job.result.objective <= job.best.objective
