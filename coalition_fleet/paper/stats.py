"""The paper's statistics: Kruskal–Wallis across methods, then Dunn's pairwise post-hoc test
with Benjamini–Hochberg FDR adjustment ("Metrics", last paragraph)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ALPHA = 0.05  # the significance level every count of seeds uses
LOWER, HIGHER, NONE = "lower", "higher", "no difference"  # one method against another
DIRECTIONS = (LOWER, HIGHER, NONE)


@dataclass(frozen=True)
class Comparison:
    """One metric compared across methods."""

    metric: str
    methods: tuple[str, ...]
    kruskal_h: float
    kruskal_p: float
    dunn_p: np.ndarray  # methods×methods, BH-adjusted; NaN on the diagonal
    mean_ranks: np.ndarray  # per method, its mean rank in the pooled sample (Dunn's statistic)

    def p(self, a: str, b: str) -> float:
        return float(self.dunn_p[self.methods.index(a), self.methods.index(b)])

    def direction(self, a: str, b: str, alpha: float) -> str:
        """How `a` stands against `b`: LOWER or HIGHER where Dunn's two-sided test finds a
        difference at `alpha` (the sign of the mean-rank difference it tests), else NONE.

        A two-sided p-value says the two differ, not which is better: the audit of issue 38
        found "ours lower" counted on a seed where the other method was the lower one."""
        p = self.p(a, b)
        ra, rb = self.mean_ranks[self.methods.index(a)], self.mean_ranks[self.methods.index(b)]
        if not p < alpha or ra == rb:
            return NONE
        return LOWER if ra < rb else HIGHER


def compare(metric: str, samples: dict[str, np.ndarray]) -> Comparison:
    """Kruskal–Wallis H test over the methods' samples, then Dunn's test (BH-adjusted).

    Identical samples everywhere (e.g. all zeros) leave the tests undefined: p = 1 then.
    """
    import scikit_posthocs as sp
    from scipy.stats import kruskal, rankdata

    methods = tuple(samples)
    data = [np.asarray(samples[m], float) for m in methods]
    if len(methods) < 2:
        raise ValueError("compare needs at least two methods")
    pooled = np.concatenate(data)
    ranks = rankdata(pooled)  # mid-ranks for ties, as Dunn's test ranks them
    bounds = np.cumsum([0] + [len(d) for d in data])
    mean_ranks = np.array([ranks[a:b].mean() for a, b in zip(bounds[:-1], bounds[1:])])
    if np.ptp(pooled) == 0:
        p = np.ones((len(methods), len(methods)))
        np.fill_diagonal(p, np.nan)
        return Comparison(metric, methods, 0.0, 1.0, p, mean_ranks)
    h, p_kw = kruskal(*data)
    dunn = sp.posthoc_dunn(data, p_adjust="fdr_bh").to_numpy(dtype=float, copy=True)
    np.fill_diagonal(dunn, np.nan)
    return Comparison(metric, methods, float(h), float(p_kw), dunn, mean_ranks)


@dataclass(frozen=True)
class PairedSuccess:
    """Ours against another method on the same trials (exact McNemar test)."""

    pairs: int  # trials both were judged on
    ours_only: int  # trials ours won and the other lost
    other_only: int  # and the reverse
    p: float  # BH-adjusted over the comparisons made together

    def direction(self, alpha: float) -> str:
        """Ours' success against the other's: HIGHER or LOWER where the test finds a
        difference at `alpha` (by which side won more of the discordant trials), else NONE."""
        if not self.p < alpha or self.ours_only == self.other_only:
            return NONE
        return HIGHER if self.ours_only > self.other_only else LOWER


def paired_success(ours: dict, others: dict[str, dict]) -> dict[str, PairedSuccess]:
    """Success of ours against each other method, paired by trial.

    Every method meets the same trials (a StarCraft battle, a Robotarium trial), so the
    comparison is paired: only the trials where the two disagree tell them apart, and under
    "no difference" each such trial goes either way with probability ½.  This is McNemar's
    test in its exact form, a binomial test on the discordant trials (scipy), then BH across
    the other methods.  Success is not a ranked metric, so Kruskal–Wallis/Dunn do not apply.
    `ours` and each of `others` map a trial's key to its success.
    """
    from scipy.stats import binomtest, false_discovery_control

    raw = {}
    for name, theirs in others.items():
        keys = ours.keys() & theirs.keys()
        b = sum(bool(ours[k]) and not theirs[k] for k in keys)
        c = sum(bool(theirs[k]) and not ours[k] for k in keys)
        raw[name] = (len(keys), b, c, binomtest(b, b + c, 0.5).pvalue if b + c else 1.0)
    if not raw:
        return {}
    adjusted = false_discovery_control([v[3] for v in raw.values()], method="bh")
    return {name: PairedSuccess(n, b, c, float(p))
            for (name, (n, b, c, _)), p in zip(raw.items(), adjusted)}
