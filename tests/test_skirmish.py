"""The unit-level combat simulator of the StarCraft II experiment (issue 17, item 6): units
with the paper's traits, and the behaviours the pooled model lacked, each a property that a
wrong simulator would fail."""

from __future__ import annotations

import numpy as np
import pytest

from coalition_fleet.paper.experiments import skirmish as K
from coalition_fleet.paper.scenarios import load

SC = load("starcraft")
SPECIES = K.species_of(SC)
NAMES = [s.name for s in SPECIES]
ENEMY = np.array([SC["enemy"].get(n, 0) for n in NAMES])


def army(**counts: int) -> np.ndarray:
    return np.array([counts.get(n, 0) for n in NAMES])


def wins(ours: np.ndarray, seeds=range(20), enemy=ENEMY) -> int:
    return int(K.fight(SPECIES, np.repeat(ours[None], len(seeds), 0), enemy, list(seeds))
               .won.sum())


def test_units_take_the_papers_traits():
    z, s = SPECIES[NAMES.index("zealot")], SPECIES[NAMES.index("stalker")]
    assert (z.health, z.shield, z.armour, z.damage, z.cooldown_s, z.range, z.speed) == \
        (100, 50, 1, 8, 0.86, 0, 3.15)
    assert z.hits == 2 and s.hits == 1  # DPS (G) 18.6 = 2 × 8 / 0.86; 9.7 = 13 / 1.34


def test_a_much_larger_army_of_the_same_unit_wins_and_a_much_smaller_one_loses():
    for name in ("zealot", "stalker", "marine", "marauder", "roach"):
        big, small = army(**{name: 30}), army(**{name: 5})
        assert wins(big, enemy=army(**{name: 10})) == 20, name
        assert wins(small, enemy=army(**{name: 10})) == 0, name
    assert wins(army(zealot=80)) == 20 and wins(army(zealot=5)) == 0
    assert wins(army()) == 0  # no coalition, no win


@pytest.mark.slow
def test_a_mirror_match_is_a_coin_flip_not_a_sure_thing():
    """Neither side is favoured by the rules: 10 Stalkers + 15 Zealots against the same."""
    won = wins(ENEMY, seeds=range(100))
    assert 30 <= won <= 70, won


def test_melee_units_must_close_the_distance_before_dealing_damage():
    """A Zealot (range 0) starts far from a Stalker: nothing is dealt until it is in
    reach, and a stalker that could not be hurt from afar is hurt once it is."""
    b = K.Battles(SPECIES, army(zealot=1), army(stalker=1), [0])
    gap = float(np.hypot(*(b.ours.pos[0, 0] - b.enemy.pos[0, 0])))
    reach = K.CONTACT
    # both close in: the Stalker stops at its reach (6 + CONTACT) and fires, the Zealot walks on
    first_contact = (gap - reach) / (3.15 + 4.13)
    b.run(0.8 * first_contact)
    assert b.enemy.shield[0, 0] == 80 and b.enemy.health[0, 0] == 80
    assert b.ours.pos[0, 0, 0] > -K.FRONT - K.DEPTH  # the Zealot has moved toward it
    b.run(first_contact + 6.0)
    hurt = b.enemy.shield[0, 0] < 80 if len(b.live) else True
    assert hurt


def test_ranged_units_hit_before_melee_ones_arrive():
    """Stalkers (range 6) against Zealots: the Zealots are hurt before they reach."""
    b = K.Battles(SPECIES, army(stalker=5), army(zealot=5), [1])
    b.run(3.0)
    assert (b.enemy.shield[0, :5] < 50).any()  # hit at range
    assert (b.ours.shield[0, :5] == 80).all()  # no Zealot has struck yet


def test_shields_regenerate_out_of_combat_and_health_does_not():
    """A damaged Stalker far from its enemy: after REGEN_DELAY_S without damage its shield
    grows at REGEN_PER_S, up to its maximum; its health stays."""
    b = K.Battles(SPECIES, army(stalker=1), army(zealot=1), [2])
    b.ours.shield[0, 0], b.ours.health[0, 0], b.ours.last_hit[0, 0] = 0.0, 50.0, 0.0
    b.ours.pos[0, 0] = (-200.0, 0.0)  # out of reach for a long while
    b.ours.speed[0, 0] = b.enemy.speed[0, 0] = 0.0  # nobody closes in
    b.run(K.REGEN_DELAY_S - 1.0)
    assert b.ours.shield[0, 0] == 0.0  # not yet
    b.run(K.REGEN_DELAY_S + 10.0)
    assert b.ours.shield[0, 0] == pytest.approx(K.REGEN_PER_S * 10.0, abs=K.REGEN_PER_S * K.DT)
    b.run(K.REGEN_DELAY_S + 100.0)
    assert b.ours.shield[0, 0] == 80.0 and b.ours.health[0, 0] == 50.0


def test_armour_takes_from_each_hit_on_health_and_shields_absorb_first():
    """A Marine's 6-damage hit on a Zealot: 6 off its shield while it lasts, then 5 (6 − 1
    armour) off its health."""
    b = K.Battles(SPECIES, army(marine=1), army(zealot=1), [3])
    b.enemy.speed[0, 0] = 0.0
    b.enemy.shield[0, 0] = 6.0
    b.ours.pos[0, 0] = b.enemy.pos[0, 0] - (1.0, 0.0)  # in reach at once
    b.ours.ready_in[0, 0] = 0.0
    b.step()
    assert (b.enemy.shield[0, 0], b.enemy.health[0, 0]) == (0.0, 100.0)
    b.run(0.61 + K.DT)
    assert b.enemy.health[0, 0] == 95.0


def test_units_avoid_overkill_by_spreading_onto_targets_not_yet_doomed():
    """Twenty Stalkers in reach of three Marines: one volley kills a Marine several times
    over, so the first targets are spread, not all on the nearest."""
    b = K.Battles(SPECIES, army(stalker=20), army(marine=3), [4])
    b.enemy.pos[0] = b.ours.pos[0, :3] + (3.0, 0.0)
    b.enemy.speed[0] = 0.0
    b.ours.ready_in[0] = 0.5  # nobody fires in the first steps: targets are chosen on reach
    b.step()
    b.step()
    assert len(set(b.ours.target[0].tolist())) == 3


def test_the_same_seed_gives_the_same_battle_and_seeds_vary_the_placements():
    ours = np.repeat(army(stalker=12, zealot=12)[None], 8, 0)
    a = K.fight(SPECIES, ours, ENEMY, list(range(8)))
    b = K.fight(SPECIES, ours, ENEMY, list(range(8)))
    assert np.array_equal(a.won, b.won) and np.array_equal(a.seconds, b.seconds)
    assert np.array_equal(a.ours_left, b.ours_left)
    p1 = K.Battles(SPECIES, army(zealot=3), ENEMY, [1]).enemy.pos
    p2 = K.Battles(SPECIES, army(zealot=3), ENEMY, [2]).enemy.pos
    assert not np.allclose(p1, p2)
    assert len(set(a.seconds.tolist())) > 1  # battles differ: not one question asked 8 times


def test_a_battle_is_the_same_alone_or_in_a_batch():
    """Padding and the batch do not change a battle: each is a function of its own seed (so
    results do not depend on how battles were grouped)."""
    mixed = np.array([army(stalker=15, zealot=13), army(marine=70), army(zealot=20, marauder=9)])
    together = K.fight(SPECIES, mixed, ENEMY, [5, 6, 7])
    for b in range(3):
        alone = K.fight(SPECIES, mixed[b:b + 1], ENEMY, [5 + b])
        assert alone.won[0] == together.won[b] and alone.seconds[0] == together.seconds[b]
        assert alone.ours_left[0] == together.ours_left[b]


def test_bonus_damage_against_armoured_units_follows_the_game():
    """Issue 38: the game's +5 (Stalker) and +10 (Marauder) per hit against armoured units,
    before armour and against shields too; the Roach has no shields (the paper's 16 is a
    typo) and the Marauder fires one 10-damage hit; `game=False` is the paper's table."""
    sc = load("starcraft")
    game = {s.name: s for s in K.species_of(sc)}
    table = {s.name: s for s in K.species_of(sc, game=False)}
    assert (game["stalker"].bonus, game["marauder"].bonus) == (5.0, 10.0)
    assert {n for n, s in game.items() if s.armoured} == {"stalker", "marauder", "roach"}
    assert game["roach"].shield == 0 and table["roach"].shield == 16
    assert (game["marauder"].damage, game["marauder"].hits) == (10.0, 1)
    assert (table["marauder"].damage, table["marauder"].hits) == (5.0, 2)
    assert not any(s.armoured or s.bonus for s in table.values())
    names = list(game)
    species = list(game.values())

    def one_volley(attacker: str, target: str) -> tuple[float, float]:
        b = K.Battles(species, np.eye(len(names), dtype=int)[[names.index(attacker)]],
                             np.eye(len(names), dtype=int)[[names.index(target)]], [0])
        a, e = b.ours, b.enemy
        a.target[:] = 0
        K._strike(a, e, np.ones_like(a.alive), 1.0)
        return float(e.shield[0, 0]), float(e.health[0, 0])

    # a Stalker on a Marauder: 13 + 5 − 1 armour to health; on a Zealot: 13 to shields
    assert one_volley("stalker", "marauder") == (0.0, 125 - 17)
    assert one_volley("stalker", "zealot") == (50 - 13, 100)
    # a Marauder on a Stalker: 20 to shields; on a Marine: 10
    assert one_volley("marauder", "stalker") == (80 - 20, 80)
    assert one_volley("marauder", "marine") == (0.0, 45 - 10)
