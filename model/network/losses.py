"""The multi-level contrastive losses of g3D-LF (paper section 3.3; reference behaviour: docs/g3dlf-model.md §4).

In: rendered / encoded features from the network and the supervision the trainer provides (vocab
indices per ray, ground-truth CLIP features, CLIP text features). Every function normalises its
feature inputs itself (cosine similarities), so scales are logit scales (1 / temperature).
Out: scalar loss tensors. A loss with nothing to supervise returns 0 still attached to its
inputs' graph, so distributed training sees every parameter used.

- `object_loss`: balanced object-level CE over the vocabulary: per view / BEV map, mean CE plus
  ``hard_weight`` x the mean CE of its hardest ``hard_fraction`` of rays (the reference's focal term).
- `contrastive_loss` / `distillation_loss`: symmetric InfoNCE (sum of both directions, as the
  reference), distillation adds ``cosine_weight * mean(1 - cos)``.
- `view_choice_loss`: a text must pick its view among the panorama's views (CE over views).
- `localisation_loss`: a CLIP crop feature must pick its BEV cell (CE over tokens).
- `fine_grained_loss`: long-text contrastive over FineSim = mean of the top-L token similarities
  (L = the text's token count); ``mode="reference"`` reproduces the released code, which computes
  the loss on the last text's similarity matrix instead of the score matrix.
- `region_tokens`: BEV instance regions -> mean token and the window of tokens around the region.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F


def _normalise(x: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp(min=eps)


def _empty_loss(*inputs: torch.Tensor) -> torch.Tensor:
    """A zero that keeps the inputs in the graph."""
    return sum(x.sum() * 0.0 for x in inputs)


def contrastive_loss(a: torch.Tensor, b: torch.Tensor, logit_scale: float) -> torch.Tensor:
    """CE(s * a b^T, diagonal) + CE(s * b a^T, diagonal) for paired rows of a, b (N, D)."""
    logits = logit_scale * _normalise(a) @ _normalise(b).T
    target = torch.arange(len(a), device=a.device)
    return F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target)


def distillation_loss(
    predicted: torch.Tensor, target: torch.Tensor, logit_scale: float = 10.0, cosine_weight: float = 1.0
) -> torch.Tensor:
    """CLIP knowledge distillation: InfoNCE of predicted (N, D) against ground-truth CLIP features plus mean(1 -
    cos)."""
    if len(predicted) == 0:
        return _empty_loss(predicted)
    cosine = (_normalise(predicted) * _normalise(target)).sum(-1)
    return contrastive_loss(predicted, target, logit_scale) + cosine_weight * (1.0 - cosine).mean()


def object_loss(
    ray_features: torch.Tensor,
    targets: torch.Tensor,
    vocabulary: torch.Tensor,
    logit_scale: float = 100.0,
    hard_fraction: float = 0.1,
    hard_weight: float = 1.0,
) -> torch.Tensor:
    """Balanced vocabulary CE. ray_features (G, R, D) for G views or BEV maps, targets (G, R) vocab
    indices (-1 = ignore), vocabulary (C, D). Per group with n labelled rays: mean CE +
    hard_weight * mean of the max(1, floor(hard_fraction * n)) largest CEs; groups are averaged."""
    valid = targets >= 0
    group = torch.nonzero(valid, as_tuple=True)[0]
    if len(group) == 0:
        return _empty_loss(ray_features)
    logits = logit_scale * _normalise(ray_features[valid]) @ _normalise(vocabulary).T
    ce = F.cross_entropy(logits, targets[valid], reduction="none")
    groups = len(targets)
    count = torch.bincount(group, minlength=groups)
    mean_ce = torch.zeros(groups, device=ce.device, dtype=ce.dtype).index_add(0, group, ce) / count.clamp(min=1)
    hard_count = torch.floor(hard_fraction * count).long().clamp(min=1)
    order = torch.argsort(ce.detach(), descending=True)
    order = order[torch.argsort(group[order], stable=True)]
    sorted_group = group[order]
    rank = torch.arange(len(order), device=ce.device) - torch.searchsorted(sorted_group, sorted_group)
    hard = rank < hard_count[sorted_group]
    hard_sum = torch.zeros(groups, device=ce.device, dtype=ce.dtype).index_add(0, sorted_group[hard], ce[order][hard])
    per_group = mean_ce + hard_weight * hard_sum / hard_count
    return per_group[count > 0].mean()


def view_choice_loss(
    view_tokens: torch.Tensor,
    texts: torch.Tensor,
    text_valid: torch.Tensor,
    target_view: torch.Tensor,
    logit_scale: float = 100.0,
) -> torch.Tensor:
    """Panorama-text alignment: each valid text (B, T, D) must pick view ``target_view`` (B,) of its
    panorama's tokens (B, V, D): mean CE over the valid texts."""
    if not bool(text_valid.any()):
        return _empty_loss(view_tokens)
    logits = logit_scale * torch.einsum("btd,bvd->btv", _normalise(texts), _normalise(view_tokens))
    target = target_view.to(logits.device).view(-1, 1).expand(-1, texts.shape[1])
    return F.cross_entropy(logits[text_valid], target[text_valid])


def localisation_loss(
    tokens: torch.Tensor, crop_features: torch.Tensor, target_cell: torch.Tensor, logit_scale: float = 10.0
) -> torch.Tensor:
    """BEV visual localisation: CE(s * cos(crop (B, D), tokens (B, T, D)), cell (B,)) over rows with cell >= 0."""
    valid = target_cell >= 0
    if not bool(valid.any()):
        return _empty_loss(tokens)
    logits = logit_scale * torch.einsum("bd,btd->bt", _normalise(crop_features), _normalise(tokens))
    return F.cross_entropy(logits[valid], target_cell[valid])


def fine_grained_similarity(
    visual: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor, visual_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """FineSim (I, J): for visual tokens i (I, V, D) and text tokens j (J, L, D), the mean of the
    L_j largest cosine similarities among all valid (visual token, text token) pairs, where L_j
    is text j's number of valid tokens."""
    if visual_mask is None:
        visual_mask = torch.ones(visual.shape[:2], dtype=torch.bool, device=visual.device)
    similarity = torch.einsum("ivd,jld->ijvl", _normalise(visual), _normalise(text))
    pair_valid = visual_mask[:, None, :, None] & text_mask[None, :, None, :]
    ranked = similarity.masked_fill(~pair_valid, float("-inf")).flatten(2).sort(-1, descending=True).values
    length = text_mask.sum(-1)  # (J,)
    top = torch.arange(ranked.shape[-1], device=ranked.device) < length.view(1, -1, 1)
    return torch.where(top, ranked, torch.zeros_like(ranked)).sum(-1) / length.clamp(min=1).to(ranked.dtype)


def fine_grained_loss(
    visual: torch.Tensor,
    text: torch.Tensor,
    text_mask: torch.Tensor,
    visual_mask: torch.Tensor | None = None,
    logit_scale: float = 100.0,
    mode: str = "intended",
) -> torch.Tensor:
    """Long-text contrastive over N paired (visual tokens (N, V, D), text tokens (N, L, D)):
    CE over visuals for each text + CE over texts for each visual, on s * FineSim.

    ``mode="reference"``: the released code's loss, CE on the diagonal of ``s * cos`` between all
    visual tokens and the LAST text's valid tokens, (N, V * L_last) and its transpose. Visual masks
    are ignored there (the reference has none: padded tokens are zeros)."""
    if len(visual) == 0:
        return _empty_loss(visual, text)
    if mode == "reference":
        last = text[-1][text_mask[-1]]
        matrix = (logit_scale * _normalise(visual) @ _normalise(last).T).reshape(len(visual), -1)
        return _diagonal_ce(matrix) + _diagonal_ce(matrix.T)
    scores = logit_scale * fine_grained_similarity(visual, text, text_mask, visual_mask)
    target = torch.arange(len(visual), device=visual.device)
    return F.cross_entropy(scores.T, target) + F.cross_entropy(scores, target)


def _diagonal_ce(matrix: torch.Tensor) -> torch.Tensor:
    """Mean of -log_softmax(row i)[i] over the main diagonal of a possibly non-square matrix."""
    return -torch.diagonal(F.log_softmax(matrix, dim=-1)).mean()


class RegionTokens(NamedTuple):
    mean: torch.Tensor  # (B, M, D) token mean over the region's BEV pixels
    window: torch.Tensor  # (B, M, W*W, D) tokens around the region's densest cell (zeros off the grid)
    window_valid: torch.Tensor  # (B, M, W*W) bool, False off the grid
    valid: torch.Tensor  # (B, M) bool: the region id is real and covers some pixel


def region_tokens(
    tokens: torch.Tensor, pixel_instance: torch.Tensor, region_ids: torch.Tensor, kernel: int, window: int
) -> RegionTokens:
    """Pool BEV tokens (B, T*T, D) over instance regions.

    pixel_instance: (B, G*G) instance id of each BEV pixel (-1 none, G = T * kernel, row-major);
    region_ids: (B, M) the instances to pool (-1 = padding). The mean equals the reference's mean
    of the nearest-upsampled token map over the instance's pixels; the window is centred on the
    token cell holding most of the instance (first one on ties).
    """
    batch, cells, dim = tokens.shape
    side = int(round(cells**0.5))
    grid = side * kernel
    masks = (pixel_instance.view(batch, 1, grid, grid) == region_ids.view(batch, -1, 1, 1)) & (region_ids >= 0).view(
        batch, -1, 1, 1
    )
    regions = masks.shape[1]
    share = F.avg_pool2d(masks.reshape(-1, 1, grid, grid).to(tokens.dtype), kernel).reshape(batch, regions, cells)
    total = share.sum(-1)
    mean = torch.einsum("bmc,bcd->bmd", share, tokens) / total.clamp(min=1e-12).unsqueeze(-1)

    centre = share.argmax(-1)
    half = window // 2
    steps = torch.arange(-half, half + 1, device=tokens.device)
    rows = (centre // side).unsqueeze(-1).unsqueeze(-1) + steps.view(-1, 1)  # (B, M, W, 1)
    cols = (centre % side).unsqueeze(-1).unsqueeze(-1) + steps.view(1, -1)  # (B, M, 1, W)
    inside = ((rows >= 0) & (rows < side) & (cols >= 0) & (cols < side)).reshape(batch, regions, -1)
    flat = (rows.clamp(0, side - 1) * side + cols.clamp(0, side - 1)).reshape(batch, -1)
    gathered = torch.gather(tokens, 1, flat.unsqueeze(-1).expand(-1, -1, dim)).reshape(batch, regions, -1, dim)
    return RegionTokens(mean, gathered * inside.unsqueeze(-1), inside, total > 0)
