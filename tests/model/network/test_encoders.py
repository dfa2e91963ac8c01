"""View, panorama and BEV encoders: shapes, token layout, and the paper's parameter counts."""

from __future__ import annotations

import torch

from model.network.config import paper, tiny
from model.network.encoders import BEVEncoder, PanoramaEncoder, ViewEncoder, transformer


def test_view_encoder_prepends_the_view_token_and_uses_positions():
    cfg = tiny()
    torch.manual_seed(0)
    encoder = ViewEncoder(32, 16, cfg.transformer).eval()
    rays = torch.randn(3, 16, 32)
    view, regions = encoder(rays)
    assert view.shape == (3, 32) and regions.shape == (3, 16, 32)
    assert encoder.positional_embedding.shape == (17, 32) and encoder.class_embedding.shape == (1, 32)
    view_again, regions_again = encoder(rays)
    torch.testing.assert_close(view, view_again)  # eval mode: no dropout
    swapped = rays[:, [1, 0] + list(range(2, 16))]
    _, regions_swapped = encoder(swapped)
    assert not torch.allclose(regions_swapped[:, 0], regions[:, 1], atol=1e-4)  # positions matter, not only content


def test_panorama_encoder_keeps_one_token_per_view():
    encoder = PanoramaEncoder(32, 12, tiny().transformer).eval()
    out = encoder(torch.randn(2, 12, 32))
    assert out.shape == (2, 12, 32) and encoder.positional_embedding.shape == (12, 32)


def test_bev_encoder_convolves_row_major_pixel_blocks_into_tokens():
    cfg = tiny()  # 42 x 42 pixels, 7 x 7 conv -> 6 x 6 tokens
    encoder = BEVEncoder(32, 42, 7, cfg.transformer).eval()
    assert encoder.conv.bias is None and encoder.conv.kernel_size == (7, 7) and encoder.conv.stride == (7, 7)
    captured = []
    encoder.conv.register_forward_hook(lambda module, args, out: captured.append(out))
    pixels = torch.zeros(1, 42, 42, 32)
    pixels[0, 7:14, 14:21] = torch.randn(7, 7, 32)  # block (row 1, column 2)
    tokens = encoder(pixels.reshape(1, 42 * 42, 32))
    assert tokens.shape == (1, 36, 32) and encoder.positional_embedding.shape == (36, 32)
    nonzero = captured[0].abs().sum(1)[0] > 0  # (6, 6) conv output map
    assert nonzero.nonzero().tolist() == [[1, 2]]


def test_paper_encoders_have_the_reference_parameter_counts():
    cfg = paper()
    with torch.device("meta"):
        view = ViewEncoder(768, 144, cfg.transformer)
        bev = BEVEncoder(768, 168, 7, cfg.transformer)
        layers = transformer(768, cfg.transformer)
    assert sum(p.numel() for p in layers.parameters()) == 28_353_024  # "28.35 M each"
    assert bev.conv.weight.numel() == 28_901_376  # "conv 28.9 M"
    assert view.positional_embedding.shape == (145, 768) and bev.positional_embedding.shape == (576, 768)
    layer = layers.layers[0]
    assert layer.self_attn.num_heads == 12 and layer.linear1.out_features == 3072 and not layer.norm_first
    assert layers.norm.eps == 1e-12
