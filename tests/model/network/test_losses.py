"""Each loss against a small case computed here by hand with numpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.network.losses import (
    contrastive_loss,
    distillation_loss,
    fine_grained_loss,
    fine_grained_similarity,
    localisation_loss,
    object_loss,
    region_tokens,
    view_choice_loss,
)


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def log_softmax(x):
    shifted = x - x.max(-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))


def ce(logits, target):
    """Mean cross-entropy of rows of logits against integer targets."""
    return float(-np.mean(log_softmax(logits)[np.arange(len(target)), target]))


def t(x):
    return torch.tensor(np.asarray(x), dtype=torch.float32)


RNG = np.random.default_rng(7)


def test_contrastive_loss_is_the_sum_of_both_directions():
    a, b = RNG.normal(size=(3, 4)), RNG.normal(size=(3, 4))
    logits = 10 * unit(a) @ unit(b).T
    expected = ce(logits, np.arange(3)) + ce(logits.T, np.arange(3))
    assert float(contrastive_loss(t(a), t(b), 10.0)) == pytest.approx(expected, rel=1e-5)


def test_distillation_adds_the_mean_cosine_distance():
    predicted, target = RNG.normal(size=(4, 5)), RNG.normal(size=(4, 5))
    logits = 10 * unit(predicted) @ unit(target).T
    cosine = (unit(predicted) * unit(target)).sum(-1)
    expected = ce(logits, np.arange(4)) + ce(logits.T, np.arange(4)) + 0.5 * np.mean(1 - cosine)
    assert float(distillation_loss(t(predicted), t(target), 10.0, 0.5)) == pytest.approx(expected, rel=1e-5)


def test_object_loss_balances_the_hardest_rays_per_view():
    vocabulary = RNG.normal(size=(5, 3))
    features = RNG.normal(size=(3, 10, 3))
    targets = RNG.integers(0, 5, (3, 10))
    targets[1, 4:] = -1  # view 1: 4 labelled rays
    targets[2] = -1  # view 2: nothing to learn from
    logits = 100 * unit(features) @ unit(vocabulary).T
    per_view = []
    for view, hard in ((0, 3), (1, 1)):  # floor(0.3 * 10) = 3; max(1, floor(0.3 * 4)) = 1
        labelled = targets[view] >= 0
        ray_ce = -log_softmax(logits[view][labelled])[np.arange(labelled.sum()), targets[view][labelled]]
        per_view.append(ray_ce.mean() + 2.0 * np.sort(ray_ce)[::-1][:hard].mean())
    expected = np.mean(per_view)
    got = object_loss(t(features), torch.tensor(targets), t(vocabulary), 100.0, hard_fraction=0.3, hard_weight=2.0)
    assert float(got) == pytest.approx(expected, rel=1e-5)

    nothing = object_loss(t(features).requires_grad_(), torch.full((3, 10), -1), t(vocabulary))
    assert float(nothing.detach()) == 0.0 and nothing.requires_grad


def test_view_choice_loss_picks_the_forward_view():
    tokens, texts = RNG.normal(size=(2, 3, 4)), RNG.normal(size=(2, 2, 4))
    valid = np.array([[True, True], [True, False]])
    forward = np.array([2, 0])
    rows = [100 * unit(tokens[b]) @ unit(texts[b, j]) for b in range(2) for j in range(2) if valid[b, j]]
    targets = [forward[b] for b in range(2) for j in range(2) if valid[b, j]]
    expected = ce(np.stack(rows), np.array(targets))
    got = view_choice_loss(t(tokens), t(texts), torch.tensor(valid), torch.tensor(forward), 100.0)
    assert float(got) == pytest.approx(expected, rel=1e-5)


def test_localisation_loss_picks_the_crops_cell():
    tokens, crops = RNG.normal(size=(2, 4, 3)), RNG.normal(size=(2, 3))
    logits = 10 * unit(tokens[0]) @ unit(crops[0])
    expected = ce(logits[None], np.array([2]))
    got = localisation_loss(t(tokens), t(crops), torch.tensor([2, -1]), 10.0)
    assert float(got) == pytest.approx(expected, rel=1e-5)


def test_fine_grained_similarity_is_the_mean_of_the_top_L_token_pairs():
    visual = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    text = np.array([[[1.0, 1.0], [1.0, 0.0], [5.0, 5.0]]])  # the third token is padding
    mask = np.array([[True, True, False]])
    pairs = (unit(visual[0]) @ unit(text[0, :2]).T).ravel()  # [0.707, 1, 0.707, 0]
    expected = np.sort(pairs)[::-1][:2].mean()  # L = 2 valid tokens: (1 + 0.707) / 2
    got = fine_grained_similarity(t(visual), t(text), torch.tensor(mask))
    assert float(got[0, 0]) == pytest.approx(expected, rel=1e-6)
    # a masked visual token does not take part
    got_masked = fine_grained_similarity(t(visual), t(text), torch.tensor(mask), torch.tensor([[False, True]]))
    assert float(got_masked[0, 0]) == pytest.approx(np.mean([0.70710678, 0.0]), rel=1e-6)


def test_fine_grained_loss_intended_and_reference():
    visual = RNG.normal(size=(3, 4, 5))
    text = RNG.normal(size=(3, 6, 5))
    mask = np.array([[1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 0], [1, 1, 0, 0, 0, 0]], dtype=bool)
    scores = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            sims = (unit(visual[i]) @ unit(text[j][mask[j]]).T).ravel()
            scores[i, j] = 100 * np.sort(sims)[::-1][: mask[j].sum()].mean()
    expected = ce(scores.T, np.arange(3)) + ce(scores, np.arange(3))
    got = fine_grained_loss(t(visual), t(text), torch.tensor(mask), logit_scale=100.0)
    assert float(got) == pytest.approx(expected, rel=1e-5)

    # released code: CE on the diagonal of the LAST text's (N, V * L) similarity matrix and its transpose
    last = 100 * (unit(visual) @ unit(text[2][mask[2]]).T).reshape(3, -1)  # (3, 8)
    reference = -np.mean(np.diag(log_softmax(last))) - np.mean(np.diag(log_softmax(last.T)))
    got_reference = fine_grained_loss(t(visual), t(text), torch.tensor(mask), logit_scale=100.0, mode="reference")
    assert float(got_reference) == pytest.approx(reference, rel=1e-5)


def test_region_tokens_pool_instance_pixels_and_take_the_window():
    # 2 x 2 tokens from a 4 x 4 BEV map (kernel 2); instance 7 has 3 pixels under token 0 and 1 under token 3
    tokens = t(RNG.normal(size=(1, 4, 3)))
    pixels = np.full((4, 4), -1)
    pixels[0, 0] = pixels[0, 1] = pixels[1, 0] = 7
    pixels[3, 3] = 7
    pixels[2, 0] = 9
    regions = region_tokens(tokens, torch.tensor(pixels.reshape(1, 16)), torch.tensor([[7, 4, -1]]), kernel=2, window=3)
    expected = (3 * tokens[0, 0] + tokens[0, 3]) / 4
    torch.testing.assert_close(regions.mean[0, 0], expected)
    assert regions.valid.tolist() == [[True, False, False]]  # instance 4 covers no pixel; -1 is padding
    # 3 x 3 window around token (0, 0): only offsets (0, 0), (0, 1), (1, 0), (1, 1) are on the grid
    assert regions.window_valid[0, 0].tolist() == [False, False, False, False, True, True, False, True, True]
    torch.testing.assert_close(regions.window[0, 0, 8], tokens[0, 3])
    assert torch.all(regions.window[0, 0, 0] == 0)
