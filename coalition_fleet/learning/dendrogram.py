"""One dendrogram per task with the learner's cut, to check the number of strategies by eye.

The paper picks each task's neighbourhood threshold from its dendrogram (section
"Extracting heterogeneous task requirements"); these figures show where StrategyLearner cut,
so a different ``n_strategies`` or ``distance_threshold`` can be chosen from them.
Figures are drawn on matplotlib's Agg canvas directly, without pyplot, so no global backend
is switched and no figure outlives the call.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import scipy.cluster.hierarchy as sch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from sklearn.utils.validation import check_is_fitted

from coalition_fleet.learning.learn import StrategyLearner

_MAX_LEAVES = 60  # beyond this the leaves are contracted to the last merges


def plot_dendrograms(learner: StrategyLearner, out_dir: str | Path) -> list[Path]:
    """Write ``<task-slug>.png`` per task of a fitted learner into out_dir; return the paths."""
    check_is_fitted(learner, "linkage_")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths, used = [], set()
    for task in learner.tasks_:
        path = out / f"{_unique_slug(task, used)}.png"
        fig = _figure(learner, task)
        FigureCanvasAgg(fig)
        fig.savefig(path, dpi=100)
        fig.clear()
        paths.append(path)
    return paths


def _figure(learner: StrategyLearner, task: str) -> Figure:
    """The task's dendrogram with the cut as a dashed line, or a note for one demonstration."""
    Z = learner.linkage_[task]
    indices = learner.demonstration_indices_[task]
    k = learner.n_strategies_[task]
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    if Z is None:
        ax.set_axis_off()
        ax.text(0.5, 0.5, f"single demonstration (#{indices[0]}): one strategy, no dendrogram",
                ha="center", va="center", transform=ax.transAxes)
        ax.set_title(f"{task}: 1 demonstration")
        return fig
    cut = learner.cut_height_[task]
    n = len(indices)
    truncate = {"truncate_mode": "lastp", "p": _MAX_LEAVES} if n > _MAX_LEAVES else {}
    with warnings.catch_warnings():  # all-zero merge heights: scipy's ylim is reset below
        warnings.filterwarnings("ignore", "Attempting to set identical", UserWarning)
        sch.dendrogram(Z, ax=ax, labels=[str(i) for i in indices], color_threshold=cut,
                       above_threshold_color="0.5", leaf_rotation=90, **truncate)
    top = max(float(Z[-1, 2]), cut)
    ax.set_ylim(0, 1.12 * top if top > 0 else 1.0)
    ax.axhline(cut, color="k", linestyle="--", linewidth=1.2)
    ax.annotate(f"cut: k = {k}", xy=(1, cut), xycoords=("axes fraction", "data"),
                xytext=(-4, 3), textcoords="offset points", ha="right", va="bottom")
    strategies = "strategy" if k == 1 else "strategies"
    ax.set_title(f"{task}: {k} {strategies} from {n} demonstrations\n"
                 f"{learner.criterion_[task]}", fontsize=10)
    space = "standardised traits" if learner.standardize else "trait units"
    ax.set_ylabel(f"merge height ({learner.linkage} linkage, {space})")
    ax.set_xlabel("demonstration" + (" (clusters contracted)" if truncate else ""))
    return fig


def _unique_slug(name: str, used: set[str]) -> str:
    """File-name slug of a task name, suffixed when two names slug alike."""
    base = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "task"
    slug, j = base, 2
    while slug in used:
        slug, j = f"{base}-{j}", j + 1
    used.add(slug)
    return slug
