"""The coordinator's configuration: one frozen record, validated once.

The command line (`coalition-fleet coordinator`) takes its defaults from here, so that no
default is written twice, and every check of a setting lives in `__post_init__`: a bad
setting is refused with a one-line reason before anything starts.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

GROUPINGS = ("species", "traits")
OBJECTIVES = ("mismatch", "shortfall-first")  # allocation.solver.OBJECTIVES (the core's copy)


@dataclass(frozen=True)
class CoordinatorConfig:
    """How the coordinator plans, waits and retries (docs/reliability.md says why each
    default is what it is)."""

    grouping: str = "species"  # agents grouped by advertised species, or by trait vector
    # the fleet's objective: the paper's mismatch, or shortfall-first (docs/solver.md,
    # "Weights, must and shortfall-first")
    objective: str = "mismatch"
    debounce_s: float = 0.05  # plans at most this often, so a burst costs one or two solves
    time_limit_s: float = 2.0  # a plan's search stops here (the anytime plan goes out sooner)
    planning_budget_s: float = 0.25  # a plan goes out within this, the best found so far
    improve_threshold: float = 0.01  # a later, better allocation moves robots past this gain
    explain_alternatives: bool = True  # explanations list the cheapest other strategies
    mavlink_lost_after_s: float = 3.0  # a vehicle silent this long is lost (1 Hz heartbeat)
    refusal_retry_s: float = 30.0  # a unit whose autopilot refused is tried again after this
    settle_s: float = 3.0  # a new leader waits at most this for every present agent ...
    settle_quiet_s: float = 1.0  # ... and for this long without a newcomer
    verify_s: float = 2.0  # a candidate's key must answer within this to count
    max_pending_candidates: int = 16  # verifications in flight; more tokens are not asked
    keep_reasons: int = 50  # reasons kept for the next plan (a standby never plans)
    max_queued: int = 100_000  # events waiting for the event thread; more are dropped

    def __post_init__(self) -> None:
        if self.grouping not in GROUPINGS:
            raise ValueError(f"grouping must be one of {', '.join(GROUPINGS)}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}")
        checks = {
            "debounce_s": 0.0 <= self.debounce_s <= 10.0,
            "time_limit_s": 0.0 < self.time_limit_s <= 3600.0,
            "planning_budget_s": 0.0 < self.planning_budget_s <= 60.0,
            "improve_threshold": 0.0 <= self.improve_threshold <= 1.0,
            "mavlink_lost_after_s": 1.0 < self.mavlink_lost_after_s <= 3600.0,
            "refusal_retry_s": 0.0 < self.refusal_retry_s <= 86400.0,
            "settle_s": 0.0 <= self.settle_s <= 60.0,
            "settle_quiet_s": 0.0 <= self.settle_quiet_s <= self.settle_s,
            "verify_s": 0.0 < self.verify_s <= 60.0,
            "max_pending_candidates": 0 <= self.max_pending_candidates <= 1024,
            "keep_reasons": 1 <= self.keep_reasons <= 10_000,
            "max_queued": 1 <= self.max_queued <= 10_000_000,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            name = bad[0]
            raise ValueError(f"{name} = {getattr(self, name)!r} is outside its range "
                             f"({RANGES[name]})")

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


RANGES = {  # what __post_init__ accepts, in words (the one-line refusal, docs/reliability.md)
    "debounce_s": "0 to 10 s", "time_limit_s": "over 0, at most 3600 s",
    "planning_budget_s": "over 0, at most 60 s", "improve_threshold": "0 to 1",
    "mavlink_lost_after_s": "over the 1 s heartbeat period, at most 3600 s",
    "refusal_retry_s": "over 0, at most a day", "settle_s": "0 to 60 s",
    "settle_quiet_s": "0 to settle_s", "verify_s": "over 0, at most 60 s",
    "max_pending_candidates": "0 to 1024", "keep_reasons": "1 to 10,000",
    "max_queued": "1 to 10,000,000",
}
