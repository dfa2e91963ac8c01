"""Reference 3dff.pth conversion: documented sizes and keys, the tiny-cuda-nn flat layout, exact round trips, strict
loading into the reference module layout, and refusal of mismatched or unsafe files."""

from __future__ import annotations

import math
import os
import re
from dataclasses import replace

import pytest
import torch
from torch import nn

from g3dlf_data.errors import InputError
from model.files.export import load_model, read_model_weights, save_model
from model.files.reference import (
    export_reference,
    from_reference,
    import_reference,
    load_reference_file,
    reference_shapes,
    to_reference,
)
from model.network.config import MLPConfig, paper, tiny
from model.network.g3dlf import G3DLF
from tests.model.files.test_export import fixed_inputs, outputs


def tcnn_size(width: int, outputs_: int, hidden_layers: int) -> int:
    """CutlassMLP parameter count: input matrix, hidden-1 square matrices, output matrix with rows padded to 16."""
    return width * width + (hidden_layers - 1) * width * width + (-(-outputs_ // 16) * 16) * width


class TcnnStandIn(nn.Module):
    """What ``tcnn.Network`` registers: one flat parameter called ``params``."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.params = nn.Parameter(0.05 * torch.randn(size))


class ReferenceFeatureFields(nn.Module):
    """The parameter registration of the reference ``Feature_Fields.__init__(bev=True)``, in its order, with the
    sizes taken from its argparse settings (mlp_net_layers 8, bev_mlp_net_layers 4 for the paper)."""

    def __init__(self, config) -> None:
        super().__init__()
        width, k = config.feature_dim, config.field.neighbours
        scale = width**-0.5
        view_mlp, bev_mlp, t = config.view.mlp, config.bev.mlp, config.transformer
        self.tcnn_encoder = TcnnStandIn(tcnn_size(width, width + 1, view_mlp.encoder_layers))
        self.tcnn_decoder = TcnnStandIn(tcnn_size(width, width, view_mlp.decoder_layers))
        self.fcd_position_embedding = nn.Sequential(nn.Linear(6, width), nn.LayerNorm(width, eps=1e-12))
        self.fcd_aggregation = nn.Sequential(nn.Linear(width * k, width), nn.LayerNorm(width, eps=1e-12))
        self.class_embedding = nn.Parameter(scale * torch.randn(1, width))
        self.positional_embedding = nn.Parameter(scale * torch.randn(config.view.grid**2 + 1, width))
        layer = nn.TransformerEncoderLayer(
            d_model=width, nhead=t.heads, dim_feedforward=t.ffn, dropout=0.1, activation="gelu", batch_first=True
        )
        self.view_encoder = nn.TransformerEncoder(
            layer, num_layers=t.layers, norm=nn.LayerNorm(width, eps=1e-12), enable_nested_tensor=False
        )
        self.panorama_positional_embedding = nn.Parameter(scale * torch.randn(12, width))
        self.panorama_encoder = nn.TransformerEncoder(
            layer, num_layers=t.layers, norm=nn.LayerNorm(width, eps=1e-12), enable_nested_tensor=False
        )
        self.bev_tcnn_encoder = TcnnStandIn(tcnn_size(width, width + 1, bev_mlp.encoder_layers))
        self.bev_tcnn_decoder = TcnnStandIn(tcnn_size(width, width, bev_mlp.decoder_layers))
        self.bev_fcd_position_embedding = nn.Sequential(nn.Linear(6, width), nn.LayerNorm(width, eps=1e-12))
        self.bev_fcd_aggregation = nn.Sequential(nn.Linear(width * k, width), nn.LayerNorm(width, eps=1e-12))
        kernel = config.bev.conv_kernel
        self.bev_enc_conv = nn.Conv2d(width, width, kernel_size=kernel, stride=kernel, bias=False)
        self.bev_positional_embedding = nn.Parameter(scale * torch.randn(config.bev.token_grid**2, width))
        self.bev_encoder = nn.TransformerEncoder(
            layer, num_layers=t.layers, norm=nn.LayerNorm(width, eps=1e-12), enable_nested_tensor=False
        )


def tcnn_forward(flat: torch.Tensor, x: torch.Tensor, width: int, outputs_: int, hidden_layers: int) -> torch.Tensor:
    """CutlassMLP inference straight from the flat vector: row-major (out, in) matrices, LeakyReLU(0.01) on hidden
    layers, padded output rows computed and then sliced off as ``tcnn.Network.forward`` does."""
    padded = -(-outputs_ // 16) * 16
    offset, h = 0, x
    for layer in range(hidden_layers + 1):
        rows = padded if layer == hidden_layers else width
        matrix = flat[offset : offset + rows * width].view(rows, width)  # element (r, c) at offset + r * width + c
        offset += rows * width
        h = h @ matrix.T
        if layer < hidden_layers:
            h = torch.nn.functional.leaky_relu(h, 0.01)
    assert offset == len(flat)
    return h[:, :outputs_]


@pytest.fixture(scope="module")
def model() -> G3DLF:
    torch.manual_seed(1)
    return G3DLF(tiny()).eval()


@pytest.fixture(scope="module")
def model_dir(model, tmp_path_factory):
    return save_model(model, tmp_path_factory.mktemp("reference") / "model")


@pytest.fixture(scope="module")
def expected(model) -> dict[str, torch.Tensor]:
    """The original model's outputs on the fixed scene."""
    return outputs(model, fixed_inputs(tiny()))


def test_paper_sizes_and_keys_match_the_documented_reference_layout():
    shapes = reference_shapes(paper())
    assert shapes["tcnn_encoder.params"] == (2_961_408,) and shapes["tcnn_decoder.params"] == (2_949_120,)
    assert shapes["bev_tcnn_encoder.params"] == (1_781_760,) and shapes["bev_tcnn_decoder.params"] == (1_769_472,)
    assert shapes["class_embedding"] == (1, 768) and shapes["positional_embedding"] == (145, 768)
    assert shapes["panorama_positional_embedding"] == (12, 768) and shapes["bev_positional_embedding"] == (576, 768)
    assert shapes["bev_enc_conv.weight"] == (768, 768, 7, 7) and shapes["fcd_aggregation.0.weight"] == (768, 3072)
    assert shapes["view_encoder.layers.3.self_attn.in_proj_weight"] == (2304, 768) and shapes[
        "bev_encoder.norm.weight"
    ] == (768,)
    with torch.device("meta"):
        reference = ReferenceFeatureFields(paper())
    assert {name: tuple(t.shape) for name, t in reference.state_dict().items()} == shapes
    assert list(reference.state_dict()) == list(shapes)  # Feature_Fields.state_dict() order
    # 128.7 M trainable parameters as docs/g3dlf-model.md §2.3 counts them, plus the 2 x 15 padded output rows of the
    # tcnn encoders
    assert sum(math.prod(s) for s in shapes.values()) == 128_699_904 + 2 * 15 * 768


def test_exported_file_loads_strictly_into_the_reference_module_layout(model, model_dir, tmp_path):
    path = export_reference(model_dir, tmp_path / "3dff.pth")
    exported = torch.load(path, weights_only=True)
    reference = ReferenceFeatureFields(tiny())
    reference.load_state_dict(exported, strict=True)
    assert list(exported) == list(reference.state_dict())
    torch.testing.assert_close(reference.bev_enc_conv.weight, model.bev_encoder.conv.weight, rtol=0, atol=0)
    torch.testing.assert_close(
        reference.view_encoder.layers[1].linear2.weight,
        model.view_encoder.transformer.layers[1].linear2.weight,
        rtol=0,
        atol=0,
    )


def test_tcnn_vectors_are_row_major_unpadded_inputs_and_padded_output_rows(model):
    exported = to_reference(model.state_dict(), tiny())
    flat = exported["tcnn_encoder.params"]
    encoder = model.view_mlp.encoder  # Linear(32, 32), LeakyReLU, Linear(32, 32), LeakyReLU, Linear(32, 33)
    assert flat.shape == (32 * 32 * 2 + 48 * 32,) and flat.dtype == torch.float32
    assert torch.equal(flat[:1024].view(32, 32), encoder[0].weight.detach())  # not transposed
    assert flat[5] == encoder[0].weight[0, 5] and flat[32] == encoder[0].weight[1, 0]
    assert torch.equal(flat[2048 : 2048 + 33 * 32].view(33, 32), encoder[4].weight.detach())
    assert torch.all(flat[2048 + 33 * 32 :] == 0)  # rows 33..47 of the output matrix: padding
    x = torch.randn(7, 32)
    with torch.no_grad():
        torch.testing.assert_close(tcnn_forward(flat, x, 32, 33, 2), encoder(x))
        torch.testing.assert_close(
            tcnn_forward(exported["bev_tcnn_decoder.params"], x, 32, 32, 1), model.bev_mlp.decoder(x)
        )


def test_export_import_round_trip_is_exact(model, model_dir, expected, tmp_path):
    path = export_reference(model_dir, tmp_path / "3dff.pth")
    back = load_model(import_reference(path, tiny(), tmp_path / "imported"))
    for name, tensor in model.state_dict().items():
        assert torch.equal(back.state_dict()[name], tensor), name
    got = outputs(back, fixed_inputs(tiny()))
    for key in expected:
        assert torch.equal(got[key], expected[key]), key
    state, info = read_model_weights(tmp_path / "imported")
    assert (
        info.provenance["kind"] == "reference"
        and info.provenance["file"] == "3dff.pth"
        and len(info.provenance["sha256"]) == 64
    )
    assert info.clip_hash is None


def test_float16_tcnn_vectors_round_trip_to_the_same_file(model_dir, expected, tmp_path):
    first = torch.load(export_reference(model_dir, tmp_path / "half.pth", torch.float16), weights_only=True)
    assert first["tcnn_encoder.params"].dtype == torch.float16 and first["class_embedding"].dtype == torch.float32
    again_dir = import_reference(tmp_path / "half.pth", tiny(), tmp_path / "half_model")
    second = torch.load(export_reference(again_dir, tmp_path / "again.pth", torch.float16), weights_only=True)
    assert list(first) == list(second) and all(torch.equal(first[k], second[k]) for k in first)
    got = outputs(load_model(again_dir), fixed_inputs(tiny()))
    torch.testing.assert_close(got["rays"], expected["rays"], atol=2e-2, rtol=0)


def test_a_released_reference_checkpoint_runs_here(tmp_path):
    torch.manual_seed(2)
    released = ReferenceFeatureFields(tiny()).state_dict()
    torch.save(released, tmp_path / "3dff.pth")
    model = load_model(import_reference(tmp_path / "3dff.pth", tiny(), tmp_path / "model"))
    torch.testing.assert_close(
        model.view_mlp.decoder[0].weight, released["tcnn_decoder.params"][: 32 * 32].view(32, 32), rtol=0, atol=0
    )
    torch.testing.assert_close(
        model.view_encoder.positional_embedding, released["positional_embedding"], rtol=0, atol=0
    )
    out = outputs(model, fixed_inputs(tiny()))
    assert out["view"].shape == (1, 32) and out["bev"].shape == (1, 36, 32) and torch.isfinite(out["bev"]).all()
    # the output of a training checkpoint that kept the policy prefix, or its plain {"state_dict": ...}
    prefixed = {f"net.module.feature_fields.{name}": t for name, t in released.items()}
    torch.save({"state_dict": {**prefixed, "net.module.clip.visual.proj": torch.zeros(2)}}, tmp_path / "ckpt.pth")
    assert load_reference_file(tmp_path / "ckpt.pth").keys() == released.keys()


def test_files_that_do_not_fit_the_config_list_every_problem(model, tmp_path):
    reference = to_reference(model.state_dict(), tiny())
    broken = {name: t for name, t in reference.items() if name != "bev_enc_conv.weight"}
    broken["tcnn_encoder.params"] = broken["tcnn_encoder.params"][:-16]
    broken["bev_encoder.extra.weight"] = torch.zeros(3)
    torch.save(broken, tmp_path / "broken.pth")
    with pytest.raises(
        InputError,
        match=r"broken.pth: weights do not fit config 'tiny': missing keys: bev_enc_conv.weight; "
        r"unexpected keys: bev_encoder.extra.weight; wrong sizes: tcnn_encoder.params \(3568,\) "
        r"\(expected \(3584,\)\)\. import with the config",
    ):
        import_reference(tmp_path / "broken.pth", tiny(), tmp_path / "out")
    torch.save(reference, tmp_path / "tiny.pth")
    with pytest.raises(
        InputError,
        match=r"tiny.pth: weights do not fit config 'paper'; they fit the built-in config 'tiny' instead: "
        r".*wrong sizes: bev_enc_conv.weight \(32, 32, 7, 7\) \(expected \(768, 768, 7, 7\)\)",
    ):
        import_reference(tmp_path / "tiny.pth", paper(), tmp_path / "out")
    assert not (tmp_path / "out").exists()


class Config:
    """Stands in for the habitat Config a training checkpoint pickles."""

    def __init__(self) -> None:
        self.value = 1


class RunsACommand:
    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_pickles_needing_other_globals_are_refused_without_running(tmp_path):
    marker = tmp_path / "ran"
    torch.save({"tcnn_encoder.params": torch.zeros(3), "payload": RunsACommand(marker)}, tmp_path / "evil.pth")
    with pytest.raises(
        InputError, match=r"evil.pth: refusing to unpickle posix.system: only tensors and plain containers are loaded"
    ):
        load_reference_file(tmp_path / "evil.pth")
    assert not marker.exists()
    torch.save({"state_dict": {}, "config": Config()}, tmp_path / "ckpt.iter50000.pth")
    with pytest.raises(
        InputError,
        match=rf"ckpt.iter50000.pth: refusing to unpickle {re.escape(Config.__module__)}.Config: .*"
        r"habitat Config: extract its feature_fields tensors with the reference convert_ckpt.py",
    ):
        load_reference_file(tmp_path / "ckpt.iter50000.pth")


@pytest.mark.parametrize(
    "content, message",
    [
        ([torch.zeros(2)], r"holds a list, not a dict of tensors"),
        (
            {"class_embedding": 3, "steps": torch.zeros(2, dtype=torch.long)},
            r"entries that are not floating-point tensors: class_embedding \(int\), steps \(Tensor\)",
        ),
        (b"not a torch file", r"not a torch.save zip container"),
        (None, r"file does not exist"),
    ],
)
def test_unreadable_files_name_the_file_and_problem(tmp_path, content, message):
    path = tmp_path / "3dff.pth"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        torch.save(content, path)
    with pytest.raises(InputError, match=r"3dff.pth: " + message):
        load_reference_file(path)


def test_configs_tcnn_cannot_express_are_refused(model):
    steeper = replace(tiny(), view=replace(tiny().view, mlp=MLPConfig(2, 2, negative_slope=0.2)))
    with pytest.raises(ValueError, match=r"LeakyReLU slopes \[0.01, 0.2\]; tiny-cuda-nn's LeakyReLU has slope 0.01"):
        to_reference(G3DLF(steeper).state_dict(), steeper)
    with pytest.raises(ValueError, match="state dict does not fit config 'paper'"):
        to_reference(model.state_dict(), paper())
    with pytest.raises(InputError, match=r"3dff.pth: weights do not fit config 'paper'"):
        from_reference({}, paper())
