"""coalition-fleet: learn heterogeneous coalition strategies from demonstrations and allocate
robot teams to tasks exactly (Srikanthan & Ravichandar, "Resource-Aware Adaptation of
Heterogeneous Strategies for Coalition Formation").

The allocation API is loaded on first use, so that processes which only need a light part of
the package (a simulated robot, say) do not load the solver and its numerical libraries.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

__all__ = ["Allocation", "Incumbent", "allocate", "solve"]
__version__ = "0.1.0"

if TYPE_CHECKING:
    from coalition_fleet.allocation.solver import Allocation, Incumbent, allocate, solve


def __getattr__(name: str):
    if name in __all__:
        from coalition_fleet.allocation import solver

        return getattr(solver, name)
    raise AttributeError(f"module 'coalition_fleet' has no attribute {name!r}")
