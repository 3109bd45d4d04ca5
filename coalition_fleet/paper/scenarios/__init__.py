"""Scenario data shipped with the package: the paper's Robotarium mission and StarCraft II
species (JSON files beside this module)."""

from __future__ import annotations

import json
from importlib import resources


def load(name: str) -> dict:
    """The scenario `name` ("robotarium" or "starcraft") as parsed JSON."""
    path = resources.files(__name__) / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"no scenario named {name!r}")
    return json.loads(path.read_text())
