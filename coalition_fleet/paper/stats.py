"""The paper's statistics: Kruskal–Wallis across methods, then Dunn's pairwise post-hoc test
with Benjamini–Hochberg FDR adjustment ("Metrics", last paragraph)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Comparison:
    """One metric compared across methods."""

    metric: str
    methods: tuple[str, ...]
    kruskal_h: float
    kruskal_p: float
    dunn_p: np.ndarray  # methods×methods, BH-adjusted; NaN on the diagonal

    def p(self, a: str, b: str) -> float:
        return float(self.dunn_p[self.methods.index(a), self.methods.index(b)])


def compare(metric: str, samples: dict[str, np.ndarray]) -> Comparison:
    """Kruskal–Wallis H test over the methods' samples, then Dunn's test (BH-adjusted).

    Identical samples everywhere (e.g. all zeros) leave the tests undefined: p = 1 then.
    """
    import scikit_posthocs as sp
    from scipy.stats import kruskal

    methods = tuple(samples)
    data = [np.asarray(samples[m], float) for m in methods]
    if len(methods) < 2:
        raise ValueError("compare needs at least two methods")
    pooled = np.concatenate(data)
    if np.ptp(pooled) == 0:
        p = np.ones((len(methods), len(methods)))
        np.fill_diagonal(p, np.nan)
        return Comparison(metric, methods, 0.0, 1.0, p)
    h, p_kw = kruskal(*data)
    dunn = sp.posthoc_dunn(data, p_adjust="fdr_bh").to_numpy(dtype=float, copy=True)
    np.fill_diagonal(dunn, np.nan)
    return Comparison(metric, methods, float(h), float(p_kw), dunn)
