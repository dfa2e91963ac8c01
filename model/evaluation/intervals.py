"""Bootstrap intervals over scenes for `g3dlf eval`'s figures, and the ranking statistics its localisation uses.

In: per-scene sums (anything a figure is a function of: a scene's confusion counts, its hits and texts), a seed and a
number of resamples. Out: `SceneResamples`, the weights of the scenes in the sample itself (row 0) and in each
resample (rows 1..R: scenes drawn with replacement, as many as there are); `aggregate` turns (S, ...) per-scene sums
into (R + 1, ...) sums, so every figure is computed once for the sample and once per resample, in one vectorised
pass; `interval` reads the 95% percentile interval of a figure off its resamples, and `versus` says whether the paired
interval of (figure - baseline) lies above 0, below it, or holds it.

Scenes are the unit resampled because the texts, rays and episodes of one scene are not independent of each other.
Deterministic: the draws come from ``default_rng([seed, BOOTSTRAP_STREAM, len(scenes)])`` only.

`distinct_top` and `distinct_random_hit` are the distinct-instance Acc@k and its random baseline (peak cells after
suppressing the cells of an instance already chosen; distinct random instances drawn as the cells are).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

RESAMPLES = 1000
CONFIDENCE = 0.95
BOOTSTRAP_STREAM = 7  # keeps the bootstrap's draws apart from the episode draws of the same seed
QUADRATURE_NODES = 256


class SceneResamples:
    """Row 0: every scene once (the sample); rows 1..R: multinomial counts of S scenes drawn with replacement."""

    def __init__(self, scenes: int, resamples: int = RESAMPLES, seed: int = 0) -> None:
        if scenes < 1:
            raise ValueError("a bootstrap needs at least one scene")
        rng = np.random.default_rng([seed, BOOTSTRAP_STREAM, scenes])
        draws = rng.multinomial(scenes, np.full(scenes, 1.0 / scenes), size=resamples).astype(np.float64)
        self.weights = np.vstack([np.ones((1, scenes)), draws])  # (R + 1, S)

    def aggregate(self, per_scene: np.ndarray) -> np.ndarray:
        """(S, ...) per-scene sums -> (R + 1, ...) sums of the sample and of each resample."""
        per_scene = np.asarray(per_scene, dtype=np.float64)
        flat = per_scene.reshape(per_scene.shape[0], -1)
        return (self.weights @ flat).reshape(len(self.weights), *per_scene.shape[1:])


def interval(values: np.ndarray, digits: int = 6) -> list[float] | None:
    """The percentile interval of a figure from its (R + 1,) values (row 0, the estimate, left out); None when the
    figure is undefined in most resamples."""
    resampled = np.asarray(values, dtype=np.float64)[1:]
    finite = resampled[np.isfinite(resampled)]
    if len(finite) < max(1, len(resampled) // 2):
        return None
    tail = 100 * (1 - CONFIDENCE) / 2
    low, high = np.percentile(finite, [tail, 100 - tail])
    return [round(float(low), digits), round(float(high), digits)]


def versus(figure: np.ndarray, baseline: np.ndarray) -> str | None:
    """ "above" / "below" when the 95% interval of the paired difference (same resample) excludes 0, "overlaps" when
    it holds 0, None when undefined."""
    bounds = interval(np.asarray(figure, dtype=np.float64) - np.asarray(baseline, dtype=np.float64))
    if bounds is None:
        return None
    return "above" if bounds[0] > 0 else "below" if bounds[1] < 0 else "overlaps"


def distinct_top_positions(scores: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    """Where (indices into ``scores``) the ``k`` best distinct candidates peak, best first: cells by descending score
    (stable), each label (instance id; -1 = no instance, one candidate of its own) taken at its best cell, the cells
    of a chosen label suppressed."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    _, first = np.unique(np.asarray(labels)[order], return_index=True)
    return order[np.sort(first)][:k]


def distinct_top(scores: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    """The labels of the ``k`` best distinct candidates (`distinct_top_positions`), best first."""
    return np.asarray(labels)[distinct_top_positions(scores, labels, k)]


@lru_cache(maxsize=1)
def _quadrature() -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes on s = r^4 in (0, 1] and their weights (ds included), computed once."""
    nodes, node_weights = np.polynomial.legendre.leggauss(QUADRATURE_NODES)
    r = (nodes + 1) / 2
    return r**4, 4 * r**3 * node_weights / 2


def distinct_random_hit(weights: np.ndarray, target: int, k: int) -> float:
    """The chance that ``target`` is among ``k`` distinct labels drawn one after another, each draw a uniformly random
    remaining cell (so a label with w cells is drawn in proportion to w among those left).

    ``weights``: (L,) cells per label; ``target``: its index. Successive sampling is the order of independent
    exponential clocks T_j ~ Exp(w_j); with s = exp(-w_t t), P(target in the first k) = integral over s in (0, 1] of
    P(fewer than k other clocks rang before t), a Poisson-binomial tail (p_j = 1 - s^(w_j / w_t)), by Gauss-Legendre
    quadrature on s = r^4 (smooth near s = 0). k = 1 gives w_t / sum(w) exactly."""
    weights = np.asarray(weights, dtype=np.float64)
    w_target = float(weights[target])
    if w_target <= 0:
        return 0.0
    others = np.delete(weights, target)
    others = others[others > 0]
    if k > len(others):
        return 1.0
    if k == 1:
        return w_target / (w_target + float(others.sum()))
    s, ds = _quadrature()
    fewer = np.zeros((len(s), k))
    fewer[:, 0] = 1.0  # P(m other clocks so far), m < k
    for w in others:
        p = 1.0 - s ** (w / w_target)
        fewer[:, 1:] = fewer[:, 1:] * (1 - p[:, None]) + fewer[:, :-1] * p[:, None]
        fewer[:, 0] *= 1 - p
    return float(min(1.0, max(0.0, (fewer.sum(1) * ds).sum())))


def ranked_prior_hit(ahead: int, tied: int, k: int) -> float:
    """A text-blind guess ranks instances by their category's frequency; the target's category has ``tied`` instances
    in the scene (drawn in random order) and ``ahead`` instances of more frequent categories come first: the chance
    the target is among the first ``k``."""
    if tied <= 0:
        return 0.0
    return float(min(max(k - ahead, 0), tied)) / tied


def ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    """numerator / denominator, NaN where the denominator is 0."""
    numerator, denominator = np.asarray(numerator, np.float64), np.asarray(denominator, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denominator > 0, numerator / np.where(denominator > 0, denominator, 1), math.nan)
