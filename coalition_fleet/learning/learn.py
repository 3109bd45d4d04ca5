"""Learn each task's heterogeneous strategies from expert demonstrations.

Section "Extracting heterogeneous task requirements" of Srikanthan & Ravichandar:

1. aggregate every demonstrated coalition into trait space, y_m^(i) = Q^(i)ᵀ x_m^(i)
   (eq. demo_trait_agg), so teams with different species become comparable;
2. cluster each task's vectors y_m^(i) agglomeratively (scipy ``linkage`` + ``fcluster``);
3. take every cluster's mean as a strategy, ŷ_m^(r) = Σ_{y ∈ C_m^(r)} y / |C_m^(r)|.

The paper reads the number of strategies P_m off each task's dendrogram.  Here it is either
given (``n_strategies``), a cut height (``distance_threshold``) or chosen automatically.

Automatic choice of P_m
-----------------------
P_m = 1 when n < 3 (n: the task's demonstrations).  Otherwise, for k = 2 … K with
K = min(max_strategies, n - 1), the dendrogram is cut into k clusters (``fcluster``
maxclust; a k that tied merge heights make impossible is skipped) and the cut is scored:

* s_k, the mean silhouette (the value of ``sklearn.metrics.silhouette_score``, computed
  vectorised because it is also evaluated on many reference samples);
* g_k, the gap ratio: over all pairs of clusters the smallest (distance between the two
  clusters) / (larger of their internal steps), where a cluster's internal step is the upper
  quartile of its minimum-spanning-tree edges; g_k = 0 if a cluster has < 3 demonstrations.

One-blob reference: ``n_reference`` samples of n points uniform in the box the data spans
along its principal axes (the reference of Tibshirani, Walther & Hastie's gap statistic) are
clustered the same way; S_ref and G_ref are the 95th percentiles of their best s and g.

1. k_sil = argmax_k s_k.  A cut passes the silhouette test when s_k ≥
   max(min_silhouette, S_ref).
2. k_gap = the largest k with g_k ≥ max(min_gap_ratio, G_ref), else 1.
3. The base cut is k_gap if k_gap > 1, else the smallest k passing the silhouette test;
   P_m = 1 when there is neither.  P_m = the base unless k_sil is finer: then P_m = k_sil
   if every base cluster that the k_sil cut splits passes the silhouette test on its own
   (its silhouette under that cut against its own reference), else the base.

Why not the silhouette alone (each case is a test in tests/test_learn.py):

* it merges clearly separated clusters, tight or wide, when another cluster is far away:
  their points' nearest other cluster becomes the far one, so the merged cut scores higher.
  The gap ratio judges each pair by its own distance and internal steps, indifferent to
  spread and to far clusters;
* with one or two traits a single blob cut in two scores 0.5–0.6, so the fixed threshold
  splits blobs; the reference calibrates both scores to the task's n and trait-space shape;
* it rises when an elongated cluster is chopped into compact pieces (e.g. standardised data
  with a pure-noise trait), hence the check that a finer cut splits more than single blobs.

``n_reference=0`` drops the reference and leaves the plain thresholds.  Repeated identical
trait vectors form a zero-spread cluster and count as perfectly separated.  A cut is one
height across the dendrogram: when a wide cluster's internal merges lie above the merge of
two close tight clusters (e.g. spreads 3 and 0.2, tight centres 3 apart, with any of the
four linkages), no cut separates the tight pair without splitting the wide cluster, and
the pair stays one strategy; a fixed, larger ``n_strategies`` splits both.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.cluster.hierarchy as sch
from scipy.spatial.distance import pdist, squareform
from sklearn.base import BaseEstimator

from coalition_fleet.allocation.limits import MAX_DEMONSTRATIONS
from coalition_fleet.allocation.model import Demonstration, StrategyLibrary, TaskStrategies

LINKAGES = ("ward", "average", "complete", "single")
_NULL_QUANTILE = 0.95
_INNER_QUANTILE = 0.75
_GAP_MIN_SUPPORT = 3


class StrategyLearner(BaseEstimator):
    """Agglomerative strategy extraction per task, in scikit-learn estimator style.

    Parameters
    ----------
    n_strategies : None for the automatic choice, an int for every task, or a dict fixing
        it for the named tasks (others automatic).
    linkage : scipy linkage method, one of "ward", "average", "complete", "single".
    standardize : cluster on per-task, per-trait z-scores because traits have different
        units; strategies are still reported in the original units.
    distance_threshold : cut every dendrogram at this height (in the clustering space)
        instead of choosing a number of clusters; excludes ``n_strategies``.
    max_strategies : largest k the automatic choice considers.
    min_silhouette, min_gap_ratio : thresholds of the automatic choice (module docstring).
    n_reference, random_state : number of uniform reference samples for the automatic
        choice and the seed that draws them.

    Attributes after ``fit`` (dicts keyed by task name)
    ----------------------------------------------------
    strategies_ : StrategyLibrary with requirements, support and spread per task.
    linkage_ : scipy linkage matrix, None for a task with one demonstration.
    n_strategies_ : number of strategies found.
    cut_height_ : height at which the dendrogram was cut.
    labels_ : 0-based strategy per demonstration of the task (0 = largest cluster).
    demonstration_indices_ : positions in the fitted list of those demonstrations.
    criterion_ : why this number of strategies.
    """

    def __init__(
        self,
        n_strategies: int | dict[str, int] | None = None,
        linkage: str = "ward",
        standardize: bool = False,
        distance_threshold: float | None = None,
        max_strategies: int = 10,
        min_silhouette: float = 0.5,
        min_gap_ratio: float = 2.0,
        n_reference: int = 20,
        random_state: int | None = 0,
    ) -> None:
        self.n_strategies = n_strategies
        self.linkage = linkage
        self.standardize = standardize
        self.distance_threshold = distance_threshold
        self.max_strategies = max_strategies
        self.min_silhouette = min_silhouette
        self.min_gap_ratio = min_gap_ratio
        self.n_reference = n_reference
        self.random_state = random_state
        self._check_params()

    def _check_params(self) -> None:
        """Fail early on settings that cannot be honoured."""
        if self.linkage not in LINKAGES:
            raise ValueError(f"linkage must be one of {LINKAGES}, got {self.linkage!r}")
        if self.distance_threshold is not None and self.n_strategies is not None:
            raise ValueError("give either n_strategies or distance_threshold, not both")
        if self.distance_threshold is not None and not self.distance_threshold >= 0:
            raise ValueError(f"distance_threshold must be >= 0, got {self.distance_threshold}")
        fixed = self.n_strategies
        values = fixed.values() if isinstance(fixed, dict) else [] if fixed is None else [fixed]
        for k in values:
            if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
                raise ValueError(f"n_strategies must be positive integers, got {k!r}")
        if self.max_strategies < 1:
            raise ValueError(f"max_strategies must be >= 1, got {self.max_strategies}")
        if self.n_reference < 0:
            raise ValueError(f"n_reference must be >= 0, got {self.n_reference}")

    def fit(
        self,
        demonstrations: Sequence[Demonstration],
        traits: Sequence[str],
        tasks: Sequence[str],
    ) -> StrategyLearner:
        """Cluster every task's aggregated traits y_m^(i) (eq. demo_trait_agg) into strategies."""
        self._check_params()
        if len(demonstrations) > MAX_DEMONSTRATIONS:
            raise ValueError(f"{len(demonstrations)} demonstrations: at most "
                             f"{MAX_DEMONSTRATIONS} are allowed (docs/limits.md)")
        traits, tasks = tuple(traits), tuple(tasks)
        fixed = self.n_strategies
        if isinstance(fixed, dict) and (unknown := sorted(set(fixed) - set(tasks))):
            raise ValueError(f"n_strategies names unknown tasks {unknown}")
        Y = _aggregate(demonstrations, traits, tasks)  # demos × M × U
        rng = np.random.default_rng(self.random_state)

        self.traits_, self.tasks_ = traits, tasks
        self.linkage_: dict[str, np.ndarray | None] = {}
        self.n_strategies_: dict[str, int] = {}
        self.cut_height_: dict[str, float] = {}
        self.labels_: dict[str, np.ndarray] = {}
        self.demonstration_indices_: dict[str, np.ndarray] = {}
        self.criterion_: dict[str, str] = {}
        learned = []
        for m, task in enumerate(tasks):
            rows = np.flatnonzero(~np.isnan(Y[:, m]).any(axis=1))
            if rows.size == 0:
                raise ValueError(f"task {task!r} has no demonstrations")
            y = Y[rows, m]
            k_fixed = fixed.get(task) if isinstance(fixed, dict) else fixed
            Z, labels, cut, why = self._cluster(y, k_fixed, rng)
            self.linkage_[task] = Z
            self.labels_[task] = labels
            self.cut_height_[task] = cut
            self.criterion_[task] = why
            self.demonstration_indices_[task] = rows
            self.n_strategies_[task] = int(labels.max()) + 1
            learned.append(_strategies(task, y, labels))
        self.strategies_ = StrategyLibrary(
            traits=traits,
            tasks=tuple(learned),
            info={
                "method": "agglomerative",
                "linkage": self.linkage,
                "standardize": self.standardize,
                "criterion": dict(self.criterion_),
                "n_demonstrations": {t: len(r) for t, r in self.demonstration_indices_.items()},
                # enough to draw each dendrogram with its cut (the operator console does)
                "dendrograms": {t: {"linkage": None if self.linkage_[t] is None
                                    else np.round(self.linkage_[t], 9).tolist(),
                                    "cut": round(float(self.cut_height_[t]), 9),
                                    "demonstrations": self.demonstration_indices_[t].tolist()}
                                for t in tasks},
            },
        )
        return self

    def _cluster(
        self, y: np.ndarray, k_fixed: int | None, rng: np.random.Generator
    ) -> tuple[np.ndarray | None, np.ndarray, float, str]:
        """Linkage, ordered labels, cut height and reason for one task's y vectors."""
        n = len(y)
        if n == 1:
            return None, np.zeros(1, dtype=int), 0.0, "single demonstration"
        data = _standardized(y) if self.standardize else y
        Z = sch.linkage(data, method=self.linkage)
        if self.distance_threshold is not None:
            t = float(self.distance_threshold)
            raw = sch.fcluster(Z, t, criterion="distance")
            return Z, _ordered(raw), t, f"distance_threshold={t:g}"
        if k_fixed is not None:
            k = min(int(k_fixed), n)
            raw = sch.fcluster(Z, k, criterion="maxclust")
            found = np.unique(raw).size
            why = f"fixed n_strategies={k_fixed}"
            if k < k_fixed:
                why += f", clipped to {n} demonstrations"
            if found < k:
                why += f", only {found} distinct clusters (tied merge heights)"
            return Z, _ordered(raw), _cut_height(Z, found), why
        k, why = _auto_k(
            data, Z, self.linkage, min(self.max_strategies, n - 1), self.min_silhouette,
            self.min_gap_ratio, self.n_reference, rng,
        )
        raw = sch.fcluster(Z, k, criterion="maxclust") if k > 1 else np.ones(n, dtype=int)
        return Z, _ordered(raw), _cut_height(Z, k), why


def learn_strategies(
    demonstrations: Sequence[Demonstration],
    traits: Sequence[str],
    tasks: Sequence[str],
    **kwargs,
) -> StrategyLibrary:
    """Strategies Ŷ_m for every task in one call; kwargs go to StrategyLearner."""
    return StrategyLearner(**kwargs).fit(demonstrations, traits, tasks).strategies_


def _aggregate(
    demonstrations: Sequence[Demonstration], traits: tuple[str, ...], tasks: tuple[str, ...]
) -> np.ndarray:
    """Stack Y^(i) = X^(i) Q^(i) (eq. demo_trait_agg), NaN rows for undemonstrated tasks."""
    M, U = len(tasks), len(traits)
    Y = np.full((len(demonstrations), M, U), np.nan)
    for i, d in enumerate(demonstrations):
        if tuple(d.team.traits) != traits:
            raise ValueError(f"demonstration {i} has traits {tuple(d.team.traits)}, "
                             f"expected {traits}")
        X, covered = np.asarray(d.X), np.asarray(d.demonstrated, dtype=bool)
        if X.shape != (M, len(d.team.species)) or covered.shape != (M,):
            raise ValueError(f"demonstration {i} has X {X.shape} and demonstrated "
                             f"{covered.shape}, expected {(M, len(d.team.species))} and ({M},)")
        Yi = d.aggregated_traits()
        if not np.isfinite(Yi[covered]).all():
            raise ValueError(f"demonstration {i} has non-finite aggregated traits")
        Y[i] = Yi
    return Y


def _standardized(y: np.ndarray) -> np.ndarray:
    """Per-trait z-scores; a trait that never varies maps to 0 instead of NaN."""
    std = y.std(axis=0)
    return (y - y.mean(axis=0)) / np.where(std > 0, std, 1.0)


def _ordered(raw: np.ndarray) -> np.ndarray:
    """Relabel 0..k-1 by decreasing cluster size, ties by first appearance."""
    values, first, counts = np.unique(raw, return_index=True, return_counts=True)
    order = sorted(range(len(values)), key=lambda j: (-counts[j], first[j]))
    new = np.empty(len(values), dtype=int)
    new[order] = np.arange(len(values))
    return new[np.searchsorted(values, raw)]


def _strategies(task: str, y: np.ndarray, labels: np.ndarray) -> TaskStrategies:
    """Cluster means ŷ_m^(r) = Σ y / |C_m^(r)| in original units, with support and spread."""
    k = int(labels.max()) + 1
    groups = [y[labels == r] for r in range(k)]
    return TaskStrategies(
        name=task,
        requirements=np.array([g.mean(axis=0) for g in groups]),
        support=tuple(len(g) for g in groups),
        spread=np.array([g.std(axis=0) for g in groups]),
    )


def _cut_height(Z: np.ndarray, k: int) -> float:
    """A height between the merges leaving k and k-1 clusters (above the top one for k=1)."""
    heights = Z[:, 2]
    n = len(heights) + 1
    if k <= 1:
        top = float(heights[-1])
        return 1.05 * top if top > 0 else 1.0
    if k >= n:
        return float(heights[0]) / 2
    return (float(heights[n - k - 1]) + float(heights[n - k])) / 2


def _gap_ratio(D: np.ndarray, labels: np.ndarray, inner_cache: dict[bytes, float]) -> float:
    """min over cluster pairs of their distance / the larger of their internal steps.

    A cluster's internal step is the upper quartile of its minimum-spanning-tree edges (the
    merge heights of its single-linkage dendrogram), so one straggler does not hide a gap;
    ``inner_cache`` keeps it per cluster because cuts at k and k+1 share all but one cluster.
    """
    members, inner = [], []
    for c in np.unique(labels):
        member = labels == c
        if member.sum() < _GAP_MIN_SUPPORT:
            return 0.0
        key = np.packbits(member).tobytes()
        if key not in inner_cache:
            sub = squareform(D[np.ix_(member, member)], checks=False)
            edges = sch.linkage(sub, method="single")[:, 2]
            inner_cache[key] = float(np.quantile(edges, _INNER_QUANTILE))
        members.append(member)
        inner.append(inner_cache[key])
    ratio = np.inf
    for i in range(len(members)):
        for j in range(i + 1, len(members)):
            gap = float(D[np.ix_(members[i], members[j])].min())
            step = max(inner[i], inner[j])
            if gap <= 0:
                return 0.0
            ratio = min(ratio, gap / step if step > 0 else np.inf)
    return ratio


def _silhouette(D: np.ndarray, labels: np.ndarray) -> float:
    """Mean silhouette (b - a) / max(a, b), as sklearn.metrics.silhouette_score, vectorised.

    Scoring the many one-blob reference samples with sklearn would dominate the fit time.
    """
    n = len(labels)
    _, inverse, counts = np.unique(labels, return_inverse=True, return_counts=True)
    member = np.zeros((n, counts.size))
    member[np.arange(n), inverse] = 1.0
    mean_to = (D @ member) / counts  # mean distance from each point to each cluster
    own = counts[inverse] - 1
    a = mean_to[np.arange(n), inverse] * counts[inverse] / np.maximum(own, 1)
    mean_to[np.arange(n), inverse] = np.inf
    b = mean_to.min(axis=1)
    denom = np.maximum(a, b)
    s = np.where((own > 0) & (denom > 0), (b - a) / np.where(denom > 0, denom, 1.0), 0.0)
    return float(s.mean())


def _scores(
    data: np.ndarray, Z: np.ndarray, k_max: int
) -> dict[int, tuple[float, float]]:
    """Silhouette s_k and gap ratio g_k of the k-cluster cuts that exist, k = 2..k_max."""
    D = squareform(pdist(data))
    out: dict[int, tuple[float, float]] = {}
    inner_cache: dict[bytes, float] = {}
    for k in range(2, k_max + 1):
        labels = sch.fcluster(Z, k, criterion="maxclust")
        if np.unique(labels).size != k:  # tied merge heights: this k is not a cut
            continue
        out[k] = (_silhouette(D, labels), _gap_ratio(D, labels, inner_cache))
    return out


def _reference(data: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """n points uniform in the box the data spans along its principal axes (one blob)."""
    centred = data - data.mean(axis=0)
    _, _, Vt = np.linalg.svd(centred, full_matrices=False)
    proj = centred @ Vt.T
    return rng.uniform(proj.min(axis=0), proj.max(axis=0), size=proj.shape) @ Vt


def _reference_levels(
    data: np.ndarray, method: str, k_max: int, n_reference: int, rng: np.random.Generator
) -> tuple[float, float]:
    """95th percentiles of the best silhouette and gap ratio of one-blob reference samples."""
    best_s, best_g = [], []
    for _ in range(n_reference):
        ref = _reference(data, rng)
        ref_scores = _scores(ref, sch.linkage(ref, method=method), k_max)
        best_s.append(max((s for s, _ in ref_scores.values()), default=-1.0))
        best_g.append(max((g for _, g in ref_scores.values()), default=0.0))
    return float(np.quantile(best_s, _NULL_QUANTILE)), float(np.quantile(best_g, _NULL_QUANTILE))


def _splits_are_real(
    data: np.ndarray,
    coarse: np.ndarray,
    fine: np.ndarray,
    method: str,
    k_max: int,
    min_silhouette: float,
    n_reference: int,
    rng: np.random.Generator,
) -> bool:
    """Whether every cluster of the coarse cut that the fine cut splits is several blobs.

    The silhouette likes to chop an elongated cluster into compact pieces; judged on its own
    such a cluster looks like one blob, a cluster made of touching blobs does not.
    """
    for c in np.unique(coarse):
        member = coarse == c
        parts = fine[member]
        if np.unique(parts).size < 2:
            continue
        if np.unique(parts).size >= member.sum():
            return False
        sub = data[member]
        level = min_silhouette
        if n_reference > 0:
            k_sub = min(k_max, len(sub) - 1)
            level = max(level, _reference_levels(sub, method, k_sub, n_reference, rng)[0])
        if _silhouette(squareform(pdist(sub)), parts) < level:
            return False
    return True


def _auto_k(
    data: np.ndarray,
    Z: np.ndarray,
    method: str,
    k_max: int,
    min_silhouette: float,
    min_gap_ratio: float,
    n_reference: int,
    rng: np.random.Generator,
) -> tuple[int, str]:
    """Number of strategies by silhouette, gap ratio and one-blob references (module doc)."""
    n = len(data)
    if n < 3:
        return 1, f"{n} demonstrations < 3"
    if k_max < 2:
        return 1, "max_strategies=1"
    scores = _scores(data, Z, k_max)
    if not scores:
        return 1, "no cut into 2 or more clusters (identical demonstrations)"
    s_best = max(s for s, _ in scores.values())
    k_sil = max(scores, key=lambda k: scores[k][0])
    g_best = max(g for _, g in scores.values())
    if s_best < min_silhouette and g_best < min_gap_ratio:
        return 1, (f"one blob: best silhouette {s_best:.3f} < {min_silhouette:g}, "
                   f"gap ratio {g_best:.2f} < {min_gap_ratio:g}")
    null_s, null_g = -1.0, 0.0
    if n_reference > 0:
        null_s, null_g = _reference_levels(data, method, k_max, n_reference, rng)
    ref = f" (reference {null_s:.3f} / {null_g:.2f})" if n_reference > 0 else ""
    k_gap = max((k for k, (_, g) in scores.items() if g >= max(min_gap_ratio, null_g)),
                default=1)
    accepted = [k for k, (s, _) in scores.items() if s >= max(min_silhouette, null_s)]
    if not accepted and k_gap == 1:
        return 1, (f"one blob: best silhouette {s_best:.3f} and gap ratio {g_best:.2f} "
                   f"within reference {null_s:.3f} / {null_g:.2f}")
    gap = f"gap ratio {scores[k_gap][1]:.2f} at k={k_gap}" if k_gap > 1 else ""
    if not accepted:
        return k_gap, f"{gap}; best silhouette {s_best:.3f} too low{ref}"
    sil = f"silhouette {s_best:.3f} at k={k_sil}"
    base = k_gap if k_gap > 1 else min(accepted)  # gap-separated clusters are trusted first
    why = gap if base == k_gap else f"silhouette {scores[base][0]:.3f} at k={base}"
    if k_sil == base:
        return base, "; ".join(w for w in (sil, gap) if w) + ref
    if k_sil < base:
        return base, f"{why}; coarser {sil}{ref}"
    coarse = sch.fcluster(Z, base, criterion="maxclust")
    fine = sch.fcluster(Z, k_sil, criterion="maxclust")
    if _splits_are_real(data, coarse, fine, method, k_max, min_silhouette, n_reference, rng):
        return k_sil, f"{sil}, refining {why}{ref}"
    return base, f"{why}; finer {sil} only splits single blobs{ref}"
