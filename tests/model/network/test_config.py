"""Model configs: the paper's numbers, the tiny config, validation, JSON round trip, no sys.argv."""

from __future__ import annotations

import json
import sys
from dataclasses import replace

import pytest

from model.network.config import G3DLFConfig, get_config, paper, tiny


def test_paper_config_has_the_papers_numbers():
    cfg = paper()
    assert cfg.feature_dim == 768 and cfg.clip.image_size == 336 and cfg.clip.patch_size == 14
    assert cfg.clip.patch_grid == 24 and cfg.clip.context_length == 77
    assert cfg.field.neighbours == 4 and cfg.field.radius_mode == "true"
    view = cfg.view
    assert (view.grid, view.num_samples, view.near, view.far, view.kept_samples, view.radius) == (
        12,
        501,
        0.0,
        10.0,
        16,
        0.5,
    )
    assert view.spacing == pytest.approx(0.02)
    assert (view.mlp.encoder_layers, view.mlp.decoder_layers, view.mlp.negative_slope) == (4, 4, 0.01)
    assert (view.panorama_views, view.panorama_step_deg, view.panorama_grad) == (12, 30.0, False)
    bev = cfg.bev
    assert (bev.grid, bev.cell, bev.num_samples, bev.depth, bev.kept_samples, bev.radius) == (168, 0.1, 17, 1.6, 4, 0.4)
    assert (bev.mlp.encoder_layers, bev.mlp.decoder_layers, bev.conv_kernel, bev.token_grid) == (2, 2, 7, 24)
    assert bev.grid * bev.cell == pytest.approx(16.8)
    t = cfg.transformer
    assert (t.layers, t.heads, t.ffn) == (4, 12, 3072)
    loss = cfg.loss
    assert (loss.fine_grained_loss, loss.ray_label_rule, loss.hard_fraction, loss.bev_window) == (
        "intended",
        "from_data",
        0.1,
        5,
    )


def test_tiny_config_keeps_the_structure_small():
    cfg = tiny()
    assert cfg.feature_dim == 32 and cfg.clip.patch_grid == 4
    assert cfg.view.grid**2 == 16 and cfg.bev.token_grid == 6
    assert cfg.feature_dim % cfg.transformer.heads == 0
    assert cfg.view.radius == 0.5 and cfg.bev.radius == 0.4  # radii stay real-world sizes


def test_config_round_trips_through_json():
    for cfg in (paper(), tiny()):
        restored = G3DLFConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
        assert restored == cfg


def test_unknown_keys_and_bad_values_are_refused():
    data = tiny().to_dict()
    data["view"]["radius_m"] = 0.5
    with pytest.raises(ValueError, match="unknown config keys.*radius_m"):
        G3DLFConfig.from_dict(data)
    with pytest.raises(ValueError, match="radius_mode"):
        replace(tiny().field, radius_mode="sqrt")
    with pytest.raises(ValueError, match="fine_grained_loss"):
        replace(tiny().loss, fine_grained_loss="buggy")
    with pytest.raises(ValueError, match="conv_kernel"):
        replace(paper().bev, grid=170)
    with pytest.raises(ValueError, match="kept_samples"):
        replace(paper().view, kept_samples=600)
    with pytest.raises(ValueError, match="unknown model config 'huge'"):
        get_config("huge")


def test_configs_never_read_sys_argv(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["train.py", "--N_samples", "3", "--feature_fields_search_radius", "9"])
    assert get_config("paper").view.num_samples == 501
    assert get_config("paper").view.radius == 0.5
