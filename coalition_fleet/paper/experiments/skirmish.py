"""A unit-level combat simulator for the StarCraft II experiment (issue 17, item 6).

It is a simulator of battles between units that carry the paper's traits, not the game.  The
pooled model it replaces (`combat.py`) let a coalition's HP and DPS fight as two numbers;
here every unit is simulated, so what a coalition is made of (melee or ranged, shields or
armour, many small hits or few large ones) decides how it fares, and chance (where units
start, when their weapons are ready) makes one battle differ from the next.

**Units** take from the paper's trait table (`load("starcraft")`):

- *health*, *shield* and *armour*: a hit takes shields first (shields have no armour, as in
  the game); what spills over reaches health less the target's armour per hit, at least
  `MIN_DAMAGE` per hit (the game's minimum).
- a weapon: *Att. (G)* damage per hit, and hits per attack = DPS (G) · cooldown / Att. (G),
  rounded (2 for the Zealot, 1 for the others); one attack per *cooldown*.
- the game's data where the table has none or departs from it (`species_of`, the
  scenario's "game" block, public unit data): *bonus damage against armoured units*
  (Stalker +5, Marauder +10 per hit; Stalker, Marauder and Roach are armoured), added per
  hit before armour and against shields too, as the game does; the Roach without shields
  (the table's 16 is a typo) and the Marauder's one 10-damage hit (the table's Att. (G) 5;
  its DPS 9.3 is the game's).  `species_of(..., game=False)` gives the table alone.
- *range* (0: melee), to which `CONTACT` is added: units are points, and `CONTACT` stands
  for the two units' radii.  Units do not collide, so a crowd of melee units is not kept
  off a target by its own bodies (a real limit in the game, not modelled).
- *speed*, in the table's distance units per second.
- Air attack and sight play no part: every species in the table is a ground unit, and each
  side sees the whole field.

**Each step** of `DT` seconds, for every unit of both sides at once:

1. *Targets.*  A unit not yet in reach of its target picks again, and so does one whose
   target died: the nearest enemy that is not already doomed, i.e. whose shields and health
   exceed one attack of every unit committed to it (locked on it and in reach, or picked
   earlier this step by a nearer unit; `_choose`), or the nearest of all if every enemy is
   doomed.  Ties are broken by seeded noise.  A unit in reach keeps its target until it
   dies.
2. *Movement.*  A unit out of reach of its target moves toward it at its speed, and stops
   in reach.
3. *Attacks.*  A unit in reach whose weapon is ready attacks, and its weapon's cooldown
   starts.  Every attack of a step lands at once, and damage beyond a unit's remaining
   shields and health is lost: overkill is modelled explicitly within a step, and avoided
   across steps by the choice of targets (step 1).
4. *Shields* regenerate at `REGEN_PER_S` on a unit that has taken no damage for
   `REGEN_DELAY_S` (the game's figures; the table has none).

A battle ends when a side has no units left, or at `MAX_S`.  Ours wins if the enemy has
none left and ours some: a battle still going at `MAX_S` is a loss for ours (as in SMAC).

**Chance**, from each battle's seed only: each side's units are placed uniformly in its
spawn zone (the enemy's zone shifted along the front by up to `SHIFT`), each weapon starts
at a random point of its cooldown, and the noise that breaks target ties.  The enemy is
drawn from its own stream, so the same seed puts the enemy in the same places whatever
coalition meets it.

Everything is vectorised over battles as well as units (`fight` takes many battles at once;
their units are padded to the largest), so a batch of battles costs about one battle's
numpy calls per step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DT = 0.1  # s per step
MAX_S = 120.0  # a battle still undecided then is a loss for ours
CONTACT = 1.0  # added to every range: two units' radii (units are points)
MIN_DAMAGE = 0.5  # per hit on health, whatever the armour
REGEN_DELAY_S = 10.0  # shields regenerate after this long without damage
REGEN_PER_S = 2.0
CHOICE_ROUNDS = 4  # of committing targets within a step (`_choose`)
FRONT = 8.0  # each side's spawn zone starts this far from the centre line
DEPTH, WIDTH = 4.0, 12.0  # each spawn zone's extent across and along the front
SHIFT = 4.0  # the enemy's zone moves along the front by up to this, per battle
RAW = ("armor", "health", "shield", "attack_ground", "attack_air", "dps_ground", "dps_air",
       "cooldown_s", "speed", "range", "sight")  # the columns of the paper's trait table


@dataclass(frozen=True)
class Species:
    """One species' simulated unit, from a row of the paper's trait table."""

    name: str
    armour: float
    health: float
    shield: float
    damage: float  # per hit
    hits: int  # per attack
    cooldown_s: float
    range: float
    speed: float
    armoured: bool = False  # the game's Armored attribute
    bonus: float = 0.0  # extra damage per hit against an armoured target

    @classmethod
    def from_table(cls, name: str, row: Sequence[float], armoured: bool = False,
                   bonus: float = 0.0, **departures: float) -> Species:
        """A row of the paper's table, with `departures` (table column -> the game's value)."""
        t = {**dict(zip(RAW, map(float, row))), **departures}
        hits = int(round(t["dps_ground"] * t["cooldown_s"] / t["attack_ground"])) \
            if t["attack_ground"] > 0 else 0
        return cls(name, t["armor"], t["health"], t["shield"], t["attack_ground"], hits,
                   t["cooldown_s"], t["range"], t["speed"], armoured, float(bonus))


def species_of(scenario: dict, game: bool = True) -> list[Species]:
    """The scenario's species (`load("starcraft")`), in its order: the paper's table with the
    game's data of its "game" block (bonus damage, armoured, the departures), or with
    `game=False` the table alone."""
    g = scenario.get("game", {}) if game else {}
    out = []
    for n, row in scenario["species"].items():
        fix = {k: float(v) for k, v in g.get("departures", {}).get(n, {}).items() if k != "why"}
        out.append(Species.from_table(n, row, n in g.get("armoured", ()),
                                      g.get("bonus_vs_armoured", {}).get(n, 0.0), **fix))
    return out


@dataclass
class Side:
    """One side's units in B battles, padded to n units a battle (`alive` False on padding).

    Arrays are B×n (pos B×n×2); `target` indexes the other side's units (−1: none)."""

    pos: np.ndarray
    health: np.ndarray
    shield: np.ndarray
    max_shield: np.ndarray
    armour: np.ndarray
    damage: np.ndarray
    hits: np.ndarray
    cooldown: np.ndarray
    reach: np.ndarray
    speed: np.ndarray
    armoured: np.ndarray  # 1.0 for an armoured unit
    bonus: np.ndarray  # extra damage per hit against an armoured target
    ready_in: np.ndarray  # s until the weapon can fire again
    last_hit: np.ndarray  # when the unit last took damage (s)
    alive: np.ndarray
    target: np.ndarray

    @classmethod
    def place(cls, species: Sequence[Species], counts: np.ndarray, sign: float,
              rngs: Sequence[np.random.Generator], shift: bool) -> Side:
        """Units of `counts` (B×species) in their spawn zones (x on the side of `sign`)."""
        counts = np.asarray(counts, np.int64)
        B, n = len(counts), max(int(counts.sum(axis=1).max()), 1)
        kind = np.full((B, n), -1)
        pos = np.zeros((B, n, 2))
        ready = np.zeros((B, n))
        for b, rng in enumerate(rngs):
            ks = np.repeat(np.arange(len(species)), counts[b])
            kind[b, :len(ks)] = ks
            dy = rng.uniform(-SHIFT, SHIFT) if shift else 0.0
            pos[b, :len(ks), 0] = sign * (FRONT + rng.uniform(0, DEPTH, len(ks)))
            pos[b, :len(ks), 1] = dy + rng.uniform(-WIDTH / 2, WIDTH / 2, len(ks))
            ready[b, :len(ks)] = rng.uniform(0, 1, len(ks))
        alive = kind >= 0

        def col(f: str) -> np.ndarray:
            return np.where(alive, np.array([getattr(s, f) for s in species] + [0.0])[kind], 0.0)

        cooldown = col("cooldown_s")
        return cls(pos, col("health"), col("shield"), col("shield"), col("armour"),
                   col("damage"), col("hits"), cooldown, col("range") + CONTACT, col("speed"),
                   col("armoured").astype(float), col("bonus"),
                   ready * cooldown, np.full((B, n), -np.inf), alive, np.full((B, n), -1))

    def count(self) -> np.ndarray:
        return self.alive.sum(axis=1)


def _choose(me: Side, them: Side, d: np.ndarray, in_reach: np.ndarray,
            noise: np.ndarray) -> None:
    """Step 1 for `me` (d: B×n_me×n_them distances).

    Choosers commit in rounds: each picks the nearest enemy not yet doomed; per enemy, the
    nearest pickers are accepted until their attacks (one each, with those of the units
    locked on it and in reach) match its shields and health, and the rest pick again among
    the enemies still not doomed.  After `CHOICE_ROUNDS` rounds, or once every enemy is
    doomed, a unit left takes the nearest enemy."""
    B, m = them.alive.shape
    rows = np.arange(B)[:, None]
    volley = me.damage * me.hits
    keeps = in_reach & (me.target >= 0)
    keeps[keeps] = them.alive[np.nonzero(keeps)[0], me.target[keeps]]
    flat = (rows * m + np.maximum(me.target, 0))[keeps]
    committed = np.bincount(flat, volley[keeps], minlength=B * m).astype(float)
    cap = (them.shield + them.health).ravel()
    dd = np.where(them.alive[:, None, :], d + noise, np.inf)
    pending = me.alive & ~keeps & them.alive.any(axis=1)[:, None]
    target = np.where(keeps, me.target, -1)
    for _ in range(CHOICE_ROUNDS):
        if not pending.any():
            break
        open_ = (committed < cap).reshape(B, m)
        b, i = np.nonzero(pending)
        cand = np.where(open_[b], dd[b, i], np.inf)  # choosers × n_them
        j = np.argmin(cand, axis=1)
        dist = cand[np.arange(len(j)), j]
        ok = np.isfinite(dist)
        if not ok.any():
            break
        b, i, j, dist = b[ok], i[ok], j[ok], dist[ok]
        key = b * m + j
        order = np.lexsort((dist, key))
        key, v = key[order], volley[b, i][order]
        start = np.r_[True, key[1:] != key[:-1]]
        cs = np.cumsum(v)
        before = cs - v - np.maximum.accumulate(np.where(start, cs - v, 0.0))
        accept = committed[key] + before < cap[key]
        ib, ii = b[order][accept], i[order][accept]
        target[ib, ii] = key[accept] - ib * m
        pending[ib, ii] = False
        committed += np.bincount(key[accept], v[accept], minlength=B * m)
    left = pending & (target < 0)
    target[left] = np.argmin(dd, axis=2)[left]
    me.target = target


def _strike(me: Side, them: Side, fire: np.ndarray, t: float) -> None:
    """Step 3: `me`'s attacks of this step land on `them`, all at once."""
    if not fire.any():
        return
    b, i = np.nonzero(fire)
    j = me.target[b, i]
    flat = b * them.alive.shape[1] + j
    per_hit = me.damage[b, i] + me.bonus[b, i] * them.armoured[b, j]  # bonus before armour
    raw = per_hit * me.hits[b, i]
    to_health = np.maximum(per_hit - them.armour[b, j], MIN_DAMAGE) * me.hits[b, i]
    size = them.alive.size
    R = np.bincount(flat, raw, minlength=size).reshape(them.alive.shape)
    H = np.bincount(flat, to_health, minlength=size).reshape(them.alive.shape)
    hit = R > 0
    spill = np.where(hit, np.maximum(R - them.shield, 0.0) / np.where(hit, R, 1.0), 0.0)
    them.shield = np.maximum(them.shield - R, 0.0)
    them.health = them.health - spill * H
    them.last_hit = np.where(hit, t, them.last_hit)


@dataclass(frozen=True)
class Outcome:
    """How B battles ended."""

    won: np.ndarray  # ours wiped the enemy out and kept some units
    seconds: np.ndarray  # when each battle ended (MAX_S: undecided)
    ours_left: np.ndarray  # units per battle at the end
    enemy_left: np.ndarray


_FIELDS = tuple(Side.__dataclass_fields__)


class Battles:
    """B battles stepped together until each is decided (`run`).  A battle that ends leaves
    the arrays, so the rest do not pay for it."""

    def __init__(self, species: Sequence[Species], ours: np.ndarray, enemy: np.ndarray,
                 seeds: Sequence[int]):
        ours, enemy = np.atleast_2d(ours), np.atleast_2d(enemy)
        if len(enemy) == 1:
            enemy = np.repeat(enemy, len(ours), axis=0)
        if not len(ours) == len(enemy) == len(seeds):
            raise ValueError("one seed and one enemy per battle")
        B = len(seeds)
        self.ours = Side.place(species, ours, -1.0,
                               [np.random.default_rng([int(s), 1]) for s in seeds], False)
        self.enemy = Side.place(species, enemy, 1.0,
                                [np.random.default_rng([int(s), 0]) for s in seeds], True)
        # target-tie noise, per battle from its own seed (a battle's course does not depend
        # on the batch it runs in)
        na, ne = self.ours.alive.shape[1], self.enemy.alive.shape[1]
        self.noise = np.zeros((B, na, ne))
        for b, s in enumerate(seeds):
            ka, ke = int(ours[b].sum()), int(enemy[b].sum())
            self.noise[b, :ka, :ke] = np.random.default_rng([int(s), 2]).uniform(0, 1e-6,
                                                                                  (ka, ke))
        self.noise_t = np.ascontiguousarray(self.noise.transpose(0, 2, 1))
        self.t = 0.0
        self.live = np.arange(B)  # the battles still going, as indices of the input
        self.won = np.zeros(B, bool)
        self.seconds = np.full(B, MAX_S)
        self.ours_left, self.enemy_left = ours.sum(axis=1), enemy.sum(axis=1)
        self._settle()

    def _settle(self) -> None:
        """Record the battles that have ended and drop them from the arrays."""
        a, e = self.ours.count(), self.enemy.count()
        over = (a == 0) | (e == 0)
        if not over.any():
            return
        done = self.live[over]
        self.won[done] = (e[over] == 0) & (a[over] > 0)
        self.seconds[done] = self.t
        self.ours_left[done], self.enemy_left[done] = a[over], e[over]
        keep = ~over
        for side in (self.ours, self.enemy):
            for f in _FIELDS:
                setattr(side, f, getattr(side, f)[keep])
        self.noise, self.noise_t = self.noise[keep], self.noise_t[keep]
        self.live = self.live[keep]

    def step(self) -> None:
        """One step of DT for every battle still going (module docstring, steps 1–4)."""
        a, e = self.ours, self.enemy
        dx = a.pos[:, :, None, 0] - e.pos[:, None, :, 0]
        dy = a.pos[:, :, None, 1] - e.pos[:, None, :, 1]
        d = np.sqrt(dx * dx + dy * dy)  # B × n_ours × n_enemy
        views = ((a, e, d, self.noise),
                 (e, a, np.ascontiguousarray(d.transpose(0, 2, 1)), self.noise_t))
        for me, them, dm, noise in views:
            cur = np.take_along_axis(dm, np.maximum(me.target, 0)[:, :, None], axis=2)[..., 0]
            in_reach = (me.target >= 0) & (cur <= me.reach)
            _choose(me, them, dm, in_reach, noise)
        moves, fires = [], []
        for me, them, dm, _ in views:
            has = me.alive & (me.target >= 0)
            tgt = np.maximum(me.target, 0)
            cur = np.take_along_axis(dm, tgt[:, :, None], axis=2)[..., 0]
            to = np.take_along_axis(them.pos, tgt[:, :, None].repeat(2, axis=2), axis=1) - me.pos
            gap = np.where(has, cur - me.reach, 0.0)
            go = np.clip(gap, 0.0, me.speed * DT)
            moves.append(to * (go / np.maximum(cur, 1e-9))[:, :, None])
            me.ready_in = np.maximum(me.ready_in - DT, -DT)
            fire = has & (gap <= 0) & (me.ready_in <= 0) & (me.hits > 0)
            me.ready_in = np.where(fire, me.ready_in + me.cooldown,
                                   np.maximum(me.ready_in, 0.0))
            fires.append(fire)
        a.pos = a.pos + moves[0]
        e.pos = e.pos + moves[1]
        self.t += DT
        _strike(a, e, fires[0], self.t)
        _strike(e, a, fires[1], self.t)
        for s in (a, e):
            s.alive &= s.health > 0
            calm = s.alive & (self.t - s.last_hit >= REGEN_DELAY_S)
            s.shield = np.where(calm, np.minimum(s.shield + REGEN_PER_S * DT, s.max_shield),
                                s.shield)
        self._settle()

    def run(self, seconds: float = MAX_S) -> None:
        """Step until every battle has ended or `seconds` of battle have passed."""
        for _ in range(int(round((seconds - self.t) / DT))):
            if not len(self.live):
                break
            self.step()

    def outcome(self) -> Outcome:
        """How each battle ended (those still going: not won, at MAX_S, with their units)."""
        left = (self.ours.count(), self.enemy.count())
        ours_left, enemy_left = self.ours_left.copy(), self.enemy_left.copy()
        ours_left[self.live], enemy_left[self.live] = left
        return Outcome(self.won.copy(), self.seconds.copy(), ours_left, enemy_left)


def fight(species: Sequence[Species], ours: np.ndarray, enemy: np.ndarray,
          seeds: Sequence[int]) -> Outcome:
    """Battles of `ours` (B×species counts) against `enemy` (B×species, or one row for all),
    battle b drawn from seeds[b]; each runs until decided or MAX_S."""
    battles = Battles(species, ours, enemy, seeds)
    battles.run()
    return battles.outcome()
