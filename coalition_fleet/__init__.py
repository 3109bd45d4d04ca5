"""coalition-fleet: learn heterogeneous coalition strategies from demonstrations and allocate
robot teams to tasks exactly (Srikanthan & Ravichandar, "Resource-Aware Adaptation of
Heterogeneous Strategies for Coalition Formation")."""

from .solver import Allocation, Incumbent, allocate, solve

__all__ = ["Allocation", "Incumbent", "allocate", "solve"]
__version__ = "0.1.0"
