"""Strategies from demonstrations, paper section "Extracting heterogeneous task requirements"."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.cluster.hierarchy as sch
from scipy.optimize import linear_sum_assignment, nnls
from scipy.spatial.distance import pdist, squareform
from sklearn.base import clone
from sklearn.metrics import adjusted_rand_score, silhouette_score

from coalition_fleet.allocation.model import Demonstration, StrategyLibrary, Team
from coalition_fleet.learning.dendrogram import plot_dendrograms
from coalition_fleet.learning.learn import StrategyLearner, _silhouette, learn_strategies

TRAITS = ("speed", "payload", "sensing")
FAMILIES = (  # species -> trait vector (speed, payload, sensing); a team takes one of each
    {"runner": (6.0, 0.0, 0.5), "jet": (9.0, 0.2, 0.0)},
    {"hauler": (0.5, 6.0, 0.0), "forklift": (0.0, 8.0, 0.3)},
    {"scout": (0.3, 0.0, 6.0), "mast": (0.0, 0.5, 9.0)},
)
EXTRAS = {"quad": (3.0, 3.0, 2.0), "crawler": (0.5, 2.0, 1.0), "rover": (4.0, 1.0, 0.5)}
PLANTED = {
    "search": np.array([[60.0, 5.0, 30.0], [15.0, 10.0, 70.0]]),
    "haul": np.array([[20.0, 80.0, 5.0], [50.0, 30.0, 10.0], [10.0, 30.0, 40.0]]),
    "patrol": np.array([[45.0, 3.0, 15.0], [10.0, 20.0, 50.0]]),
}
TASKS = tuple(PLANTED)


def expert_counts(Q: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Integer robots per species whose traits Qᵀx come closest to target (rounded NNLS + ±1)."""
    x = np.round(nnls(Q.T, target)[0]).astype(int)

    def miss(v: np.ndarray) -> float:
        return float(np.linalg.norm(Q.T @ v - target))

    improved = True
    while improved:
        improved = False
        for s in range(len(x)):
            for step in (-1, 1):
                trial = x.copy()
                trial[s] += step
                if trial[s] >= 0 and miss(trial) < miss(x) - 1e-12:
                    x, improved = trial, True
    return x


def random_team(rng: np.random.Generator) -> tuple[tuple[str, ...], np.ndarray]:
    """A specialist per trait plus 0–3 generalists, shuffled, traits ±15 % around nominal."""
    pool = {**EXTRAS, **{name: q for family in FAMILIES for name, q in family.items()}}
    names = [str(rng.choice(list(family))) for family in FAMILIES]
    names += [str(e) for e in rng.permutation(list(EXTRAS))[: rng.integers(0, 4)]]
    names = [names[j] for j in rng.permutation(len(names))]
    Q = np.array([pool[s] for s in names]) * rng.uniform(0.85, 1.15, (len(names), 3))
    return tuple(names), np.round(Q, 2)


def expert_demonstrations(
    rng: np.random.Generator, n: int, noise: float = 2.0, coverage: float = 0.85
) -> tuple[list[Demonstration], dict[str, np.ndarray]]:
    """Demonstrations whose y_m are near a randomly chosen planted strategy; true labels too."""
    demos, truth = [], {t: [] for t in TASKS}
    for _ in range(n):
        species, Q = random_team(rng)
        covered = rng.random(len(TASKS)) < coverage
        X = np.zeros((len(TASKS), len(species)), dtype=int)
        for m, task in enumerate(TASKS):
            if covered[m]:
                r = rng.integers(len(PLANTED[task]))
                target = np.clip(PLANTED[task][r] + noise * rng.normal(size=3), 0, None)
                X[m] = expert_counts(Q, target)
                truth[task].append(r)
        N = X.sum(axis=0) + rng.integers(0, 3, len(species))
        demos.append(Demonstration(Team(species, TRAITS, Q, N), X, covered))
    return demos, {t: np.array(v) for t, v in truth.items()}


def point_demonstrations(
    points: np.ndarray, traits: tuple[str, ...] | None = None, resolution: float = 0.01
) -> list[Demonstration]:
    """One-task demonstrations whose y is each point: one unit species per trait."""
    points = np.atleast_2d(points)
    U = points.shape[1]
    traits = traits or tuple("abcdefgh"[:U])
    team = Team(tuple(f"unit_{t}" for t in traits), traits, resolution * np.eye(U), np.ones(U))
    counts = np.round(points / resolution).astype(int)
    assert (counts >= 0).all()
    return [Demonstration(team, c[None, :], np.array([True])) for c in counts]


def y_of(demos: list[Demonstration]) -> np.ndarray:
    return np.array([d.aggregated_traits()[0] for d in demos])


def matched_error(found: np.ndarray, planted: np.ndarray) -> np.ndarray:
    """Per-trait |found - planted| after pairing strategies by least total distance."""
    cost = np.linalg.norm(found[:, None] - planted[None], axis=2)
    rows, cols = linear_sum_assignment(cost)
    return np.abs(found[rows] - planted[cols])


@pytest.fixture(scope="module")
def planted() -> tuple[list[Demonstration], dict[str, np.ndarray], StrategyLearner]:
    demos, truth = expert_demonstrations(np.random.default_rng(7), 70)
    return demos, truth, StrategyLearner().fit(demos, TRAITS, TASKS)


def test_recovers_planted_strategies(planted) -> None:
    demos, truth, learner = planted
    lib = learner.strategies_
    assert isinstance(lib, StrategyLibrary)
    assert lib.traits == TRAITS and lib.task_names == TASKS
    assert len({d.team.species for d in demos}) > 10  # teams really differ
    for task, strategies in zip(TASKS, lib.tasks, strict=True):
        P = len(PLANTED[task])
        assert learner.n_strategies_[task] == P, learner.criterion_[task]
        assert strategies.requirements.shape == (P, len(TRAITS))
        assert (matched_error(strategies.requirements, PLANTED[task]) < 3.0).all()
        assert adjusted_rand_score(truth[task], learner.labels_[task]) == 1.0


def test_support_spread_and_means_follow_the_clusters(planted) -> None:
    demos, truth, learner = planted
    for task, strategies in zip(TASKS, learner.strategies_.tasks, strict=True):
        m = TASKS.index(task)
        rows = learner.demonstration_indices_[task]
        assert list(rows) == [i for i, d in enumerate(demos) if d.demonstrated[m]]
        y = np.array([demos[i].aggregated_traits()[m] for i in rows])
        labels = learner.labels_[task]
        assert sum(strategies.support) == len(rows) == len(truth[task])
        assert list(strategies.support) == sorted(strategies.support, reverse=True)
        for r in range(strategies.n_strategies):
            members = y[labels == r]
            assert strategies.support[r] == len(members)
            np.testing.assert_allclose(strategies.requirements[r], members.mean(axis=0))
            np.testing.assert_allclose(strategies.spread[r], members.std(axis=0, ddof=0))
        assert strategies.spread.shape == strategies.requirements.shape


def test_labels_are_ordered_by_size_then_first_appearance() -> None:
    rng = np.random.default_rng(0)
    small = [50.0, 50.0] + 0.1 * rng.normal(size=(4, 2))
    big = [10.0, 10.0] + 0.1 * rng.normal(size=(8, 2))
    learner = StrategyLearner().fit(point_demonstrations(np.vstack([small, big])), ("a", "b"),
                                    ("t",))
    assert list(learner.labels_["t"]) == [1] * 4 + [0] * 8
    a = [10.0, 10.0] + 0.1 * rng.normal(size=(5, 2))
    b = [50.0, 50.0] + 0.1 * rng.normal(size=(5, 2))
    tied = StrategyLearner().fit(point_demonstrations(np.vstack([b, a])), ("a", "b"), ("t",))
    assert list(tied.labels_["t"]) == [0] * 5 + [1] * 5


def cloud(rng: np.random.Generator, centre, sigma: float, n: int) -> np.ndarray:
    """n demonstrations around centre with spread sigma, none further out than 2 sigma √U."""
    centre = np.asarray(centre, float)
    out = []
    while len(out) < n:
        p = sigma * rng.normal(size=centre.size)
        if np.linalg.norm(p) <= 2 * sigma * np.sqrt(centre.size):
            out.append(centre + p)
    return np.array(out)


def test_tight_and_wide_clusters_are_both_found() -> None:
    rng = np.random.default_rng(3)
    points = np.vstack([cloud(rng, [10, 10, 10], 0.05, 10), cloud(rng, [17, 10, 10], 1.5, 60)])
    truth = np.repeat([0, 1], [10, 60])
    demos = point_demonstrations(points)
    y = y_of(demos)
    learner = StrategyLearner().fit(demos, ("a", "b", "c"), ("t",))
    assert learner.n_strategies_["t"] == 2, learner.criterion_["t"]
    assert adjusted_rand_score(truth, learner.labels_["t"]) == 1.0
    strategies = learner.strategies_.tasks[0]
    assert strategies.support == (60, 10)
    np.testing.assert_allclose(strategies.requirements[1], y[:10].mean(axis=0))
    assert strategies.spread[1].max() < 0.1 < 1.0 < strategies.spread[0].min()


@pytest.mark.parametrize("case", ["tight and wide, a third far off", "tight pair, a third far off"])
def test_clearly_apart_clusters_are_not_merged_when_another_is_far(case: str) -> None:
    """The silhouette prefers merging the near pair here, though the pair is clearly apart."""
    rng = np.random.default_rng(4)
    if case.startswith("tight and wide"):
        parts = [cloud(rng, [10, 10], 0.05, 10), cloud(rng, [19, 10], 1.5, 30),
                 cloud(rng, [120, 10], 1.0, 20)]
    else:
        parts = [cloud(rng, [10, 10], 0.2, 15), cloud(rng, [13, 10], 0.2, 15),
                 cloud(rng, [110, 10], 1.0, 15)]
    points = np.vstack(parts)
    truth = np.repeat([0, 1, 2], [len(p) for p in parts])
    y = y_of(point_demonstrations(points))
    near_pair_merged = np.where(truth == 2, 1, 0)
    assert silhouette_score(y, near_pair_merged) > silhouette_score(y, truth)
    learner = StrategyLearner().fit(point_demonstrations(points), ("a", "b"), ("t",))
    assert learner.n_strategies_["t"] == 3, learner.criterion_["t"]
    assert "gap ratio" in learner.criterion_["t"]
    assert adjusted_rand_score(truth, learner.labels_["t"]) == 1.0


@pytest.mark.parametrize(
    ("seed", "centres", "sigma", "n", "gap_separates"),
    [
        (4, [[10, 10], [15, 10], [12.5, 14.3]], 1.0, 15, False),  # three touching
        (3, [[10, 10], [14, 10], [12, 18]], 0.7, 20, True),  # two touching, one apart
    ],
)
def test_touching_blobs_are_split_by_the_silhouette(
    seed: int, centres: list, sigma: float, n: int, gap_separates: bool
) -> None:
    """Blobs without empty space between them fail the gap ratio; the silhouette splits them,
    also inside a cluster that the gap ratio has separated from the rest."""
    rng = np.random.default_rng(seed)
    points = np.vstack([cloud(rng, c, sigma, n) for c in centres])
    learner = StrategyLearner().fit(point_demonstrations(points), ("a", "b"), ("t",))
    why = learner.criterion_["t"]
    assert learner.n_strategies_["t"] == 3, why
    assert why.startswith("silhouette") and ("refining gap ratio" in why) == gap_separates, why
    assert adjusted_rand_score(np.repeat([0, 1, 2], n), learner.labels_["t"]) == 1.0


@pytest.mark.parametrize("U", [1, 3])
def test_single_blob_gives_one_strategy(U: int) -> None:
    points = 20.0 + 2.0 * np.random.default_rng(11).normal(size=(40, U))
    demos = point_demonstrations(points)
    learner = StrategyLearner().fit(demos, tuple("abc"[:U]), ("t",))
    assert learner.n_strategies_["t"] == 1, learner.criterion_["t"]
    assert learner.strategies_.tasks[0].support == (40,)
    np.testing.assert_allclose(learner.strategies_.tasks[0].requirements[0],
                               y_of(demos).mean(axis=0))
    if U == 1:  # a blob cut in two already clears the silhouette threshold in one trait
        Z = learner.linkage_["t"]
        assert silhouette_score(y_of(demos), sch.fcluster(Z, 2, "maxclust")) > 0.5
        assert "reference" in learner.criterion_["t"]


def test_identical_and_repeated_demonstrations() -> None:
    same = StrategyLearner().fit(point_demonstrations(np.full((6, 2), 5.0)), ("a", "b"), ("t",))
    assert same.n_strategies_["t"] == 1
    np.testing.assert_array_equal(same.strategies_.tasks[0].spread, 0.0)
    two = np.vstack([np.full((4, 2), 5.0), np.full((3, 2), 9.0)])
    learner = StrategyLearner().fit(point_demonstrations(two), ("a", "b"), ("t",))
    assert learner.n_strategies_["t"] == 2
    np.testing.assert_allclose(learner.strategies_.tasks[0].requirements, [[5, 5], [9, 9]])


def test_one_and_two_demonstrations() -> None:
    one = StrategyLearner().fit(point_demonstrations(np.array([[1.0, 2.0]])), ("a", "b"), ("t",))
    assert one.linkage_["t"] is None and one.n_strategies_["t"] == 1
    assert one.strategies_.tasks[0].support == (1,)
    two = StrategyLearner().fit(point_demonstrations(np.array([[1.0, 2.0], [50.0, 60.0]])),
                                ("a", "b"), ("t",))
    assert two.linkage_["t"].shape == (1, 4) and two.n_strategies_["t"] == 1
    np.testing.assert_allclose(two.strategies_.tasks[0].requirements, [[25.5, 31.0]])


def test_fixed_number_of_strategies(planted) -> None:
    demos, _, _ = planted
    learner = StrategyLearner(n_strategies=4).fit(demos, TRAITS, TASKS)
    assert learner.n_strategies_ == dict.fromkeys(TASKS, 4)
    assert all(t.n_strategies == 4 for t in learner.strategies_.tasks)
    per_task = StrategyLearner(n_strategies={"search": 1, "haul": 5}).fit(demos, TRAITS, TASKS)
    assert per_task.n_strategies_ == {"search": 1, "haul": 5, "patrol": 2}
    assert per_task.criterion_["search"].startswith("fixed")
    with pytest.raises(ValueError, match="unknown tasks"):
        StrategyLearner(n_strategies={"serach": 2}).fit(demos, TRAITS, TASKS)
    with pytest.raises(ValueError, match="positive"):
        StrategyLearner(n_strategies=0)


def test_distance_threshold_cuts_the_dendrogram(planted) -> None:
    demos, _, auto = planted
    Z = auto.linkage_["haul"]
    heights = Z[:, 2]
    n = len(heights) + 1
    for k in (1, 2, 3, 5):
        t = (heights[n - k - 1] + heights[n - k]) / 2 if k > 1 else heights[-1] + 1
        learner = StrategyLearner(distance_threshold=t).fit(demos, TRAITS, TASKS)
        assert learner.n_strategies_["haul"] == k
        assert learner.cut_height_["haul"] == t
    with pytest.raises(ValueError, match="not both"):
        StrategyLearner(n_strategies=2, distance_threshold=1.0)


def test_cut_height_separates_the_chosen_number_of_clusters(planted) -> None:
    _, _, learner = planted
    for task in TASKS:
        Z, k, cut = learner.linkage_[task], learner.n_strategies_[task], learner.cut_height_[task]
        heights = Z[:, 2]
        n = len(heights) + 1
        assert heights[n - k - 1] < cut < heights[n - k]
        again = sch.fcluster(Z, cut, criterion="distance")
        assert adjusted_rand_score(again, learner.labels_[task]) == 1.0
    one = StrategyLearner(n_strategies=1).fit(planted[0], TRAITS, TASKS)
    assert one.cut_height_["search"] > one.linkage_["search"][-1, 2]


@pytest.mark.parametrize("method", ["ward", "average", "complete", "single"])
def test_linkage_options(planted, method: str) -> None:
    demos, truth, _ = planted
    learner = StrategyLearner(linkage=method).fit(demos, TRAITS, TASKS)
    for task in TASKS:
        assert learner.n_strategies_[task] == len(PLANTED[task]), learner.criterion_[task]
        assert adjusted_rand_score(truth[task], learner.labels_[task]) == 1.0
    with pytest.raises(ValueError, match="linkage"):
        StrategyLearner(linkage="centroid")


def test_standardize_finds_structure_in_a_small_unit_trait() -> None:
    """Arms differ (1 vs 3) while mass in grams is pure noise of σ 400: raw ward sees one blob."""
    rng = np.random.default_rng(5)
    truth = np.repeat([0, 1], 20)
    arms = np.where(truth == 0, 1.0, 3.0) + 0.05 * rng.normal(size=40)
    mass = 5000.0 + 400.0 * rng.normal(size=40)
    const = np.full(40, 7.0)  # a trait nobody varies: zero variance must not give NaN
    points = np.column_stack([mass, arms, const])
    traits = ("mass_g", "arms", "fixed")
    demos = point_demonstrations(points, traits)
    raw = StrategyLearner().fit(demos, traits, ("lift",))
    assert raw.n_strategies_["lift"] == 1 or adjusted_rand_score(truth, raw.labels_["lift"]) < 0.5
    z = StrategyLearner(standardize=True).fit(demos, traits, ("lift",))
    assert z.n_strategies_["lift"] == 2, z.criterion_["lift"]
    assert adjusted_rand_score(truth, z.labels_["lift"]) == 1.0
    req = z.strategies_.tasks[0].requirements
    assert np.isfinite(req).all() and np.isfinite(z.strategies_.tasks[0].spread).all()
    np.testing.assert_allclose(sorted(req[:, 1]), [1.0, 3.0], atol=0.05)  # original units
    np.testing.assert_allclose(req[:, 0], 5000.0, rtol=0.1)
    np.testing.assert_allclose(req[:, 2], 7.0)
    assert np.isfinite(z.linkage_["lift"]).all()


def test_trait_names_must_match() -> None:
    demos = point_demonstrations(np.array([[1.0, 2.0], [3.0, 4.0]]), ("a", "b"))
    with pytest.raises(ValueError, match="traits") as err:
        StrategyLearner().fit(demos, ("b", "a"), ("t",))
    assert "\n" not in str(err.value)


def test_task_without_demonstrations_is_an_error() -> None:
    team = Team(("r",), ("a",), np.ones((1, 1)), np.array([5]))
    demos = [Demonstration(team, np.array([[2], [0]]), np.array([True, False]))] * 3
    with pytest.raises(ValueError, match="'idle'"):
        StrategyLearner().fit(demos, ("a",), ("work", "idle"))


def test_learn_strategies_matches_the_estimator(planted) -> None:
    demos, _, learner = planted
    lib = learn_strategies(demos, TRAITS, TASKS, linkage="ward")
    for a, b in zip(lib.tasks, learner.strategies_.tasks, strict=True):
        np.testing.assert_allclose(a.requirements, b.requirements)
        assert a.support == b.support


def test_estimator_protocol() -> None:
    learner = StrategyLearner(linkage="average", max_strategies=4)
    assert clone(learner).get_params() == learner.get_params()
    assert learner.set_params(standardize=True).standardize is True


def test_vectorised_silhouette_matches_sklearn() -> None:
    rng = np.random.default_rng(2)
    for _ in range(30):
        n = int(rng.integers(4, 30))
        y = rng.normal(size=(n, 3))
        y[: n // 3] = y[0]  # duplicates give zero distances
        labels = rng.integers(0, int(rng.integers(2, n)), size=n)
        if 2 <= np.unique(labels).size < n:
            D = squareform(pdist(y))
            assert _silhouette(D, labels) == pytest.approx(silhouette_score(y, labels))


@pytest.mark.slow
def test_plot_dendrograms_writes_pngs(planted, tmp_path) -> None:
    demos, _, learner = planted
    paths = plot_dendrograms(learner, tmp_path / "figs")
    assert [p.name for p in paths] == ["search.png", "haul.png", "patrol.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    team = Team(("r",), ("a",), np.ones((1, 1)), np.array([5]))
    lone = [Demonstration(team, np.array([[2], [1]]), np.array([True, i == 0]))
            for i in range(4)]
    few = StrategyLearner().fit(lone, ("a",), ("Main task", "Rare task!"))
    names = [p.name for p in plot_dendrograms(few, tmp_path)]
    assert names == ["main-task.png", "rare-task.png"]
    assert all((tmp_path / name).stat().st_size > 0 for name in names)
