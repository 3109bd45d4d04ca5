"""A combat model standing in for StarCraft II battles: it is a model, not the game.

A battle is two armies of ground units (every species of the paper's table is a ground unit,
so air attack plays no part against its enemy of Stalkers and Zealots).  From unit traits:

- Hit points: health + shield per unit, pooled per side.
- Firepower: each unit's ground DPS scaled by (attack − defender armour) / attack (at least
  0.5 / attack, StarCraft's minimum damage per hit), the defender's armour being the
  HP-weighted mean armour of the other side; pooled per side.
- Range: the side whose HP-weighted mean range is longer fires alone while the other closes
  the gap at its HP-weighted mean speed; the damage removes HP from the other side's pool
  and its firepower in proportion.
- Then Lanchester's square law on the pools: the side with the larger firepower × HP wins;
  a tie is a loss for the attacker (our coalition).

Deterministic: the same coalition always meets the same fate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RAW = ("armor", "health", "shield", "attack_ground", "attack_air", "dps_ground", "dps_air",
       "cooldown_s", "speed", "range", "sight")


@dataclass(frozen=True)
class Army:
    counts: np.ndarray  # units per species
    raw: np.ndarray  # species × RAW traits (the paper's table, before any transform)

    def _col(self, name: str) -> np.ndarray:
        return self.raw[:, RAW.index(name)]

    @property
    def hp(self) -> np.ndarray:
        return self._col("health") + self._col("shield")

    def pooled_hp(self) -> float:
        return float(self.counts @ self.hp)

    def mean(self, name: str) -> float:
        """HP-weighted mean of a trait over the army (0 for an empty army)."""
        w = self.counts * self.hp
        return float(w @ self._col(name) / w.sum()) if w.sum() > 0 else 0.0

    def firepower(self, defender_armor: float) -> float:
        att = self._col("attack_ground")
        dps = self._col("dps_ground")
        per_hit = np.maximum(att - defender_armor, 0.5)
        scale = np.where(att > 0, per_hit / np.where(att > 0, att, 1.0), 0.0)
        return float(self.counts @ (dps * scale))


@dataclass(frozen=True)
class Battle:
    won: bool
    ours: float  # firepower × HP after the range phase
    enemy: float


def fight(ours: Army, enemy: Army) -> Battle:
    """Our coalition against the enemy army, by the model of this module."""
    hp_a, hp_b = ours.pooled_hp(), enemy.pooled_hp()
    if hp_a == 0:
        return Battle(False, 0.0, hp_b)
    fa, fb = ours.firepower(enemy.mean("armor")), enemy.firepower(ours.mean("armor"))
    ra, rb = ours.mean("range"), enemy.mean("range")
    if ra > rb:  # we fire alone while they close in
        t = (ra - rb) / max(enemy.mean("speed"), 1e-9)
        left = max(hp_b - fa * t, 0.0)
        fb, hp_b = fb * left / hp_b, left
    elif rb > ra:
        t = (rb - ra) / max(ours.mean("speed"), 1e-9)
        left = max(hp_a - fb * t, 0.0)
        fa, hp_a = fa * left / hp_a, left
    a, b = fa * hp_a, fb * hp_b
    return Battle(bool(a > b), a, b)
