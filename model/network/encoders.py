"""The transformer encoders on top of rendered rays: novel view, panorama and BEV.

In: rendered ray features from `model.network.render` (L2-normalised, D-dim).
Out:
- `ViewEncoder`: (B, R, D) ray features (R = 12 x 12) -> view token (B, D) (the learnable CLS V
  after encoding, V') and region tokens (B, R, D) (R').
- `PanoramaEncoder`: (B, V, D) view tokens of the V = 12 views -> (B, V, D) panorama tokens (V'').
- `BEVEncoder`: (B, G*G, D) BEV ray features (G = 168, row-major) -> Conv2d(D, D, 7, stride 7, no
  bias) -> 24 x 24 -> (B, 576, D) tokens (R-hat').
All three: learned positional embeddings (init D^-0.5 * N(0, 1), as the reference) and a 4-layer
post-LN ``nn.TransformerEncoder`` (GELU, dropout, batch first) with a final LayerNorm.
"""

from __future__ import annotations

import torch
from torch import nn

from model.network.config import TransformerConfig


def transformer(dim: int, config: TransformerConfig) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(
        d_model=dim,
        nhead=config.heads,
        dim_feedforward=config.ffn,
        dropout=config.dropout,
        activation="gelu",
        batch_first=True,
    )
    return nn.TransformerEncoder(
        layer, config.layers, norm=nn.LayerNorm(dim, eps=config.final_norm_eps), enable_nested_tensor=False
    )


def _embedding(*shape: int) -> nn.Parameter:
    return nn.Parameter(shape[-1] ** -0.5 * torch.randn(*shape))


class ViewEncoder(nn.Module):
    def __init__(self, dim: int, rays: int, config: TransformerConfig) -> None:
        super().__init__()
        self.class_embedding = _embedding(1, dim)
        self.positional_embedding = _embedding(rays + 1, dim)
        self.transformer = transformer(dim, config)

    def forward(self, ray_features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, R, D) -> (view token (B, D), region tokens (B, R, D))."""
        cls = self.class_embedding.expand(len(ray_features), -1, -1).to(ray_features.dtype)
        encoded = self.transformer(torch.cat([cls, ray_features], 1) + self.positional_embedding)
        return encoded[:, 0], encoded[:, 1:]


class PanoramaEncoder(nn.Module):
    def __init__(self, dim: int, views: int, config: TransformerConfig) -> None:
        super().__init__()
        self.positional_embedding = _embedding(views, dim)
        self.transformer = transformer(dim, config)

    def forward(self, view_tokens: torch.Tensor) -> torch.Tensor:
        """(B, V, D) view tokens in panorama order -> (B, V, D)."""
        return self.transformer(view_tokens + self.positional_embedding)


class BEVEncoder(nn.Module):
    def __init__(self, dim: int, grid: int, kernel: int, config: TransformerConfig) -> None:
        super().__init__()
        self.grid = grid
        self.conv = nn.Conv2d(dim, dim, kernel_size=kernel, stride=kernel, bias=False)
        self.positional_embedding = _embedding((grid // kernel) ** 2, dim)
        self.transformer = transformer(dim, config)

    def forward(self, bev_features: torch.Tensor) -> torch.Tensor:
        """(B, G*G, D) row-major BEV ray features -> (B, T*T, D) tokens, T = G / kernel."""
        batch, _, dim = bev_features.shape
        image = bev_features.reshape(batch, self.grid, self.grid, dim).permute(0, 3, 1, 2)
        tokens = self.conv(image).flatten(2).transpose(1, 2)
        return self.transformer(tokens + self.positional_embedding)
