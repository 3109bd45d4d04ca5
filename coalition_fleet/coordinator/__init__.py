"""The coordinator: the live team in, plans and assignments out (see daemon.py for how its
collaborators are wired, docs/architecture.md for where it sits)."""

from coalition_fleet.coordinator.daemon import Coordinator, router_config
from coalition_fleet.coordinator.planning import PlanRecord

__all__ = ["Coordinator", "PlanRecord", "router_config"]
