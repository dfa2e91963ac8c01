"""The bootstrap over scenes and the distinct-instance Acc@5 with its random baseline, on values worked out by hand."""

from __future__ import annotations

import itertools

import numpy as np
import torch
from scipy.spatial import cKDTree

from model.evaluation.evaluate import CellMap
from model.evaluation.intervals import (
    SceneResamples,
    distinct_random_hit,
    distinct_top,
    interval,
    ranked_prior_hit,
    ratio,
    versus,
)


def per_scene_hits(seed: int = 3, scenes: int = 12) -> np.ndarray:
    rng = np.random.default_rng(seed)
    texts = rng.integers(5, 40, scenes)
    return np.column_stack([rng.binomial(texts, 0.3), texts]).astype(float)  # (hits, texts) per scene


def test_intervals_are_deterministic_for_a_seed_and_hold_the_estimate():
    sums = per_scene_hits()
    first = SceneResamples(len(sums), 500, seed=4).aggregate(sums)
    again = SceneResamples(len(sums), 500, seed=4).aggregate(sums)
    other = SceneResamples(len(sums), 500, seed=5).aggregate(sums)
    accuracy = ratio(first[:, 0], first[:, 1])
    assert np.array_equal(first, again) and not np.array_equal(first, other)
    assert accuracy[0] == sums[:, 0].sum() / sums[:, 1].sum()  # row 0 is the sample itself
    low, high = interval(accuracy)
    assert low < accuracy[0] < high and high - low < 0.3
    assert interval(accuracy) == interval(ratio(again[:, 0], again[:, 1]))
    # every resample draws as many scenes as there are
    assert np.all(SceneResamples(len(sums), 50, seed=0).weights.sum(1) == len(sums))


def test_versus_reads_the_paired_interval():
    sums = per_scene_hits()
    totals = SceneResamples(len(sums), 400, seed=1).aggregate(sums)
    accuracy = ratio(totals[:, 0], totals[:, 1])
    assert versus(accuracy, np.full_like(accuracy, 0.05)) == "above"
    assert versus(accuracy, np.full_like(accuracy, 0.9)) == "below"
    assert versus(accuracy, accuracy + np.linspace(-0.01, 0.01, len(accuracy))) == "overlaps"


def test_acc5_counts_distinct_instances_when_the_best_cells_lie_on_one():
    # the 8 best cells are all on instance 7, then instances 1..6 in score order, then cells on no instance
    labels = np.array([7] * 8 + [1, 2, 3, -1, 4, 5, 6, -1])
    scores = -np.arange(len(labels), dtype=float)
    assert distinct_top(scores, labels, 5).tolist() == [7, 1, 2, 3, -1]
    features = torch.eye(len(labels))  # cell i's feature scores 1 only against text e_i
    world = np.column_stack([np.arange(len(labels)) * 2.0, np.zeros((len(labels), 2))])
    cells = CellMap(features, world, labels)
    text = torch.tensor(np.exp(scores / 10), dtype=torch.float32)  # the same order as ``scores``
    on_three = cKDTree(world[labels == 3])
    hits = cells.localise(text, 3, on_three)
    assert hits["acc1"] == 0 and hits["acc5"] == 1  # the 5 best cells alone would all be on instance 7
    assert hits["acc_0.5m"] == 0 and cells.localise(text, 7, cKDTree(world[labels == 7]))["acc_0.5m"] == 1


def test_acc5_is_never_below_acc1():
    rng = np.random.default_rng(0)
    for _ in range(50):
        labels = rng.integers(-1, 6, 40)
        features = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(40, 8))).float(), dim=-1)
        cells = CellMap(features, rng.normal(size=(40, 3)), labels)
        target = int(rng.integers(0, 6))
        tree = cKDTree(rng.normal(size=(5, 3)))
        hits = cells.localise(torch.from_numpy(rng.normal(size=8)).float(), target, tree)
        assert hits["acc5"] >= hits["acc1"] and hits["acc_1.0m"] >= hits["acc_0.5m"]


def exact_successive(weights: list[int], target: int, k: int) -> float:
    """P(target among the first k labels) by enumerating every order of draws (small cases only)."""
    total = 0.0
    for order in itertools.permutations(range(len(weights))):
        p, left = 1.0, float(sum(weights))
        for label in order:
            p *= weights[label] / left
            left -= weights[label]
        total += p * (target in order[:k])
    return total


def test_the_distinct_random_baseline_is_the_successive_draw_chance():
    for weights, target, k in (([5, 1, 1, 1, 1, 1, 1], 1, 5), ([1, 9, 3, 2, 6, 4], 0, 3), ([2, 2, 2, 2, 2, 2], 2, 5)):
        assert abs(distinct_random_hit(np.array(weights), target, k) - exact_successive(weights, target, k)) < 1e-3
    assert distinct_random_hit(np.array([3, 1, 4]), 2, 1) == 4 / 8
    assert distinct_random_hit(np.array([3, 1, 4]), 0, 5) == 1.0 and distinct_random_hit(np.array([0, 1]), 0, 5) == 0


def test_the_text_blind_prior_ranks_by_category_frequency():
    assert ranked_prior_hit(ahead=0, tied=2, k=1) == 0.5  # one of the two most frequent category's instances
    assert ranked_prior_hit(ahead=3, tied=4, k=5) == 0.5  # 2 of the 5 guesses fall among its 4 instances
    assert ranked_prior_hit(ahead=5, tied=1, k=5) == 0.0


def test_the_picture_numbers_the_peaks_of_distinct_instances():
    """eval.png numbers what Acc@5 counts: on a map whose 8 best cells lie on one instance, the numbered cells are
    that instance's peak and the peaks of the next instances, not 5 neighbours on one spot."""
    from model.evaluation.eval_report import distinct_peak_cells
    from model.evaluation.text_query import HeatMap, ScenePoints

    # a 3x4 grid of cells one metre apart; instance 7 under the first two rows, instances 1, 2, 3 under the last row
    rows, cols = np.meshgrid(np.arange(3), np.arange(4), indexing="ij")
    world = np.stack([cols, rows, np.zeros_like(rows)], -1).astype(np.float64)
    instance = np.array([[7, 7, 7, 7], [7, 7, 7, 7], [1, 2, 3, -1]])
    points = ScenePoints(
        world.reshape(-1, 3), instance.reshape(-1).astype(np.int32), {7: "bed", 1: "a", 2: "b", 3: "c"}
    )
    scores = np.array([[9, 8, 7, 6], [5, 4.5, 4.2, 4.1], [3, 2, 1, 0.5]], dtype=np.float32)
    heat = HeatMap("bev", scores, world, np.ones((3, 4), bool))
    peaks = distinct_peak_cells(heat, points, 5)
    assert [(c["rank"], c["row"], c["col"]) for c in peaks] == [(1, 0, 0), (2, 2, 0), (3, 2, 1), (4, 2, 2), (5, 2, 3)]
    assert [c["score"] for c in peaks] == [9.0, 3.0, 2.0, 1.0, 0.5]
