"""Convert g3D-LF weights to and from the reference code's ``3dff.pth`` (MrZihan/g3D-LF, ``Feature_Fields``).

In: a model directory (`model.files.export`) or a downloaded / exported ``3dff.pth`` plus the config it was
trained with. Out: a ``3dff.pth`` that the reference and its downstream code (VLN_3DFF, Lookahead_3DFF,
ObjectNav) load with ``load_state_dict(torch.load(path), strict=True)``, or a model directory.

``3dff.pth`` is a flat dict of tensors: ``convert_ckpt.py`` keeps the ``net.[module.]feature_fields.*``
entries of a training checkpoint and strips that prefix. Its keys are ``Feature_Fields.state_dict()``.
The downstream code builds ``Feature_Fields`` with its argparse defaults, i.e. the ``paper`` config:
only a ``paper`` model loads there (``tiny`` files have the same keys at toy sizes, for tests).

Key mapping (ours -> reference; every other key is identical after the prefix swap):

    view_mlp.position_embedding.{0,1}.*    -> fcd_position_embedding.{0,1}.*       Linear(6, D) + LayerNorm
    view_mlp.aggregation.{0,1}.*           -> fcd_aggregation.{0,1}.*              Linear(k*D, D) + LayerNorm
    view_mlp.encoder.{0,2,..}.weight       -> tcnn_encoder.params                  flat, see below
    view_mlp.decoder.{0,2,..}.weight       -> tcnn_decoder.params
    bev_mlp.{position_embedding,aggregation}.* -> bev_fcd_{position_embedding,aggregation}.*
    bev_mlp.{encoder,decoder}.*            -> bev_tcnn_{encoder,decoder}.params
    view_encoder.class_embedding           -> class_embedding                      (1, D)
    view_encoder.positional_embedding      -> positional_embedding                 (R + 1, D)
    view_encoder.transformer.*             -> view_encoder.*                       nn.TransformerEncoder
    panorama_encoder.positional_embedding  -> panorama_positional_embedding        (12, D)
    panorama_encoder.transformer.*         -> panorama_encoder.*
    bev_encoder.positional_embedding       -> bev_positional_embedding             (T*T, D)
    bev_encoder.conv.weight                -> bev_enc_conv.weight                  (D, D, 7, 7)
    bev_encoder.transformer.*              -> bev_encoder.*

Nothing but the tiny-cuda-nn networks changes layout: the Linear / LayerNorm / transformer / conv
tensors are copied as they are (no transpose), because both sides are the same torch modules fed
the same descriptors: the k neighbours nearest first, their offsets in the yaw-aligned (right,
forward, up) frame with 10 for a missing neighbour (the reference rotates by -heading, its heading
being our yaw - 90 degrees, which gives the same two axes), sin / cos of the patch-minus-ray azimuth,
patch scale; BEV row 0 ahead, column 0 left, reshaped row-major into the conv
(``view(B, G, G, D).permute(0, 3, 1, 2)`` in both).

tiny-cuda-nn CutlassMLP ``params`` (``tcnn.Network`` = Identity encoding + CutlassMLP): the weight
matrices of the layers in forward order, input layer first, each stored row-major as
(out_features, in_features), which is exactly ``nn.Linear.weight``: so NO matrix is transposed, the
vector is the plain concatenation ``[W_in.flatten(), W_hidden_1.flatten(), ..., W_out.flatten()]``.
The output matrix has its rows padded to a multiple of 16 (tcnn's required alignment): the view
encoder's 769 outputs (768 features + 1 density) are stored as 784 rows; rows 769..783 only feed
outputs tcnn slices off, so export writes them as zeros and import drops them. Sizes for the paper
config (D = 768): encoder 4 hidden layers = 768*768 + 3*768*768 + 784*768 = 2,961,408; decoder
2,949,120; BEV encoder (2 hidden) 1,781,760; BEV decoder 1,769,472. There are no biases. Inputs are
not padded because D is a multiple of 16 (other widths are refused: tcnn would pad the inputs).

The tcnn vectors are written as float32 by default (load_state_dict casts them to the tcnn build's
parameter precision, and the round trip stays exact) or float16 (half the size, what fp16 tcnn
builds hold); import accepts any floating dtype.

Loading a downloaded file uses ``torch.load(weights_only=True)`` only: tensors and plain containers
load, any other pickled global (a habitat ``Config``, ``os.system``) is refused, named, never run.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from pathlib import Path
from typing import Any, Mapping

import torch

from g3dlf_data.errors import InputError
from g3dlf_data.storage import atomic_path, sha256_of
from model.files.export import expected_shapes, export_model, mismatch_message, read_model_weights, shape_problems
from model.network.config import CONFIGS, G3DLFConfig

TCNN_ALIGNMENT = 16
TCNN_LEAKY_SLOPE = 0.01
TRAINING_PREFIXES = ("net.module.feature_fields.", "net.feature_fields.")  # what convert_ckpt.py strips

# (ours, reference): exact names, or prefixes when ending in "."; first match wins.
RENAMES: tuple[tuple[str, str], ...] = (
    ("view_mlp.position_embedding.", "fcd_position_embedding."),
    ("view_mlp.aggregation.", "fcd_aggregation."),
    ("bev_mlp.position_embedding.", "bev_fcd_position_embedding."),
    ("bev_mlp.aggregation.", "bev_fcd_aggregation."),
    ("view_encoder.class_embedding", "class_embedding"),
    ("view_encoder.positional_embedding", "positional_embedding"),
    ("view_encoder.transformer.", "view_encoder."),
    ("panorama_encoder.positional_embedding", "panorama_positional_embedding"),
    ("panorama_encoder.transformer.", "panorama_encoder."),
    ("bev_encoder.positional_embedding", "bev_positional_embedding"),
    ("bev_encoder.conv.weight", "bev_enc_conv.weight"),
    ("bev_encoder.transformer.", "bev_encoder."),
)
# our bias-free LeakyReLU stack (Linear layers at even indices) -> the tcnn network's flat params
TCNN_NETWORKS: tuple[tuple[str, str], ...] = (
    ("view_mlp.encoder.", "tcnn_encoder.params"),
    ("view_mlp.decoder.", "tcnn_decoder.params"),
    ("bev_mlp.encoder.", "bev_tcnn_encoder.params"),
    ("bev_mlp.decoder.", "bev_tcnn_decoder.params"),
)
# Feature_Fields.state_dict() order: its own parameters, then its modules as registered in __init__.
REFERENCE_ORDER = (
    "class_embedding",
    "positional_embedding",
    "panorama_positional_embedding",
    "bev_positional_embedding",
    "tcnn_encoder.",
    "tcnn_decoder.",
    "fcd_position_embedding.",
    "fcd_aggregation.",
    "view_encoder.",
    "panorama_encoder.",
    "bev_tcnn_encoder.",
    "bev_tcnn_decoder.",
    "bev_fcd_position_embedding.",
    "bev_fcd_aggregation.",
    "bev_enc_conv.",
    "bev_encoder.",
)


def _matches(name: str, pattern: str) -> bool:
    return name == pattern or (pattern.endswith(".") and name.startswith(pattern))


def _rename(name: str, rules: tuple[tuple[str, str], ...]) -> str | None:
    for source, target in rules:
        if _matches(name, source):
            return target + name[len(source) :]
    return None


def _order(name: str) -> int:
    return next(i for i, pattern in enumerate(REFERENCE_ORDER) if _matches(name, pattern))


def tcnn_layers(shapes: Mapping[str, tuple[int, ...]], prefix: str) -> list[tuple[str, tuple[int, int]]]:
    """Our Linear weights of one stack, in forward order: [(name, (out, in)), ...]."""
    names = [name for name in shapes if name.startswith(prefix) and name.endswith(".weight")]
    layers = sorted(names, key=lambda name: int(name[len(prefix) :].split(".")[0]))
    return [(name, tuple(shapes[name])) for name in layers]


def padded_rows(rows: int) -> int:
    """tcnn stores the output matrix with its rows padded to the alignment (769 -> 784)."""
    return -(-rows // TCNN_ALIGNMENT) * TCNN_ALIGNMENT


def tcnn_param_count(layers: list[tuple[str, tuple[int, int]]]) -> int:
    """Length of the flat vector: every matrix out x in, the last with padded rows."""
    *inner, (_, (out_rows, width)) = layers
    return sum(rows * cols for _, (rows, cols) in inner) + padded_rows(out_rows) * width


def reference_shapes(config: G3DLFConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of every tensor of the reference ``3dff.pth`` for a model of ``config``."""
    ours = expected_shapes(config)
    shapes: dict[str, tuple[int, ...]] = {}
    for prefix, key in TCNN_NETWORKS:
        shapes[key] = (tcnn_param_count(tcnn_layers(ours, prefix)),)
    for name, shape in ours.items():
        target = _rename(name, RENAMES)
        if target is not None:
            shapes[target] = shape
    return dict(sorted(shapes.items(), key=lambda item: _order(item[0])))


def _check_tcnn_compatible(config: G3DLFConfig) -> None:
    """Refuse settings a tcnn CutlassMLP cannot express (the flat vector would load but compute something else)."""
    if config.feature_dim % TCNN_ALIGNMENT:
        raise ValueError(
            f"config {config.name!r}: feature dim {config.feature_dim} is not a multiple of {TCNN_ALIGNMENT}; "
            "tiny-cuda-nn would pad the MLP inputs, which this converter does not model"
        )
    slopes = {config.view.mlp.negative_slope, config.bev.mlp.negative_slope}
    if slopes != {TCNN_LEAKY_SLOPE}:
        raise ValueError(
            f"config {config.name!r}: MLP LeakyReLU slopes {sorted(slopes)}; tiny-cuda-nn's LeakyReLU has slope "
            f"{TCNN_LEAKY_SLOPE}"
        )


def to_reference(
    state_dict: Mapping[str, torch.Tensor], config: G3DLFConfig, tcnn_dtype: torch.dtype = torch.float32
) -> dict[str, torch.Tensor]:
    """Our state dict (checked against ``config``) -> the reference ``3dff.pth`` dict, in ``Feature_Fields`` key
    order."""
    _check_tcnn_compatible(config)
    ours = expected_shapes(config)
    problems = shape_problems({name: tuple(t.shape) for name, t in state_dict.items()}, ours)
    if problems:
        raise ValueError(f"state dict does not fit config {config.name!r}: " + "; ".join(problems))
    out: dict[str, torch.Tensor] = {}
    for prefix, key in TCNN_NETWORKS:
        layers = tcnn_layers(ours, prefix)
        *inner, (last, (rows, width)) = layers
        output = torch.zeros(padded_rows(rows), width, dtype=torch.float32)
        output[:rows] = state_dict[last].detach().float()
        pieces = [state_dict[name].detach().float().reshape(-1) for name, _ in inner] + [output.reshape(-1)]
        out[key] = torch.cat(pieces).to(tcnn_dtype).cpu()
    for name, tensor in state_dict.items():
        target = _rename(name, RENAMES)
        if target is not None:
            out[target] = tensor.detach().float().cpu().clone()
    return {key: out[key] for key in reference_shapes(config)}


def from_reference(
    reference: Mapping[str, torch.Tensor], config: G3DLFConfig, source: str | Path = "3dff.pth"
) -> dict[str, torch.Tensor]:
    """The reference dict -> our state dict (float32). InputError naming ``source`` lists missing /
    unexpected keys and wrong sizes, and which built-in config the file fits instead."""
    _check_tcnn_compatible(config)
    found = {name: tuple(tensor.shape) for name, tensor in reference.items()}
    problems = shape_problems(found, reference_shapes(config))
    if problems:
        raise InputError(
            source,
            mismatch_message(found, config, problems, reference_shapes),
            f"import with the config the file was trained with ({', '.join(sorted(CONFIGS))})",
        )
    ours = expected_shapes(config)
    out: dict[str, torch.Tensor] = {}
    for prefix, key in TCNN_NETWORKS:
        flat = reference[key].detach().to(torch.float32).cpu()
        start = 0
        layers = tcnn_layers(ours, prefix)
        for index, (name, (rows, cols)) in enumerate(layers):
            stored = padded_rows(rows) if index == len(layers) - 1 else rows
            out[name] = flat[start : start + stored * cols].reshape(stored, cols)[:rows].clone()
            start += stored * cols
    reverse = tuple((target, source_name) for source_name, target in RENAMES)
    for name, tensor in reference.items():
        target = _rename(name, reverse)
        if target is not None:
            out[target] = tensor.detach().to(torch.float32).cpu().clone()
    return {name: out[name] for name in ours}


def _unsafe_globals(path: Path) -> list[str]:
    """The globals a refused pickle names, found by scanning it (never by running it)."""
    try:
        return sorted(torch.serialization.get_unsafe_globals_in_checkpoint(str(path)))
    except (RuntimeError, ValueError, OSError, pickle.UnpicklingError):
        return []


def load_reference_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a ``3dff.pth`` via ``torch.load(weights_only=True)``; InputError for anything else.

    Also takes a training checkpoint's plain ``{"state_dict": {...}}`` and keys still carrying the
    ``net.[module.]feature_fields.`` prefix (keeping those entries, as convert_ckpt.py does).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(
            path,
            "file does not exist",
            "pass the 3dff.pth downloaded from the g3D-LF release or written by export-reference",
        )
    if not zipfile.is_zipfile(path):
        raise InputError(
            path,
            "not a torch.save zip container (torch >= 1.6 writes one; the reference used torch 1.13)",
            "the file is truncated or not a .pth; re-download it",
        )
    try:
        data: Any = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        names = _unsafe_globals(path)
        reason = next(
            (line.strip() for line in str(err).split("WeightsUnpickler error:", 1)[-1].splitlines() if line.strip()),
            "no detail",
        )
        detail = f"refusing to unpickle {', '.join(names)}" if names else f"refusing to unpickle it ({reason})"
        raise InputError(
            path,
            f"{detail}: only tensors and plain containers are loaded (torch.load weights_only=True)",
            "a 3dff.pth is a flat dict of tensors; a training ckpt.iter*.pth also pickles a habitat Config: "
            "extract its feature_fields tensors with the reference convert_ckpt.py, where you trust the file",
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError) as err:
        first_line = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(path, f"not a readable torch.save file ({first_line})", "re-download the file") from None
    if isinstance(data, dict) and isinstance(data.get("state_dict"), dict):
        data = data["state_dict"]
    if not isinstance(data, dict):
        raise InputError(
            path,
            f"holds a {type(data).__name__}, not a dict of tensors",
            "pass a 3dff.pth (the output of convert_ckpt.py)",
        )
    prefixed = [name for name in data if isinstance(name, str) and name.startswith(TRAINING_PREFIXES)]
    if prefixed:
        data = {
            re.sub("^(" + "|".join(map(re.escape, TRAINING_PREFIXES)) + ")", "", name): value
            for name, value in data.items()
            if name in prefixed
        }
    not_tensors = [
        f"{name} ({type(value).__name__})"
        for name, value in data.items()
        if not (torch.is_tensor(value) and value.is_floating_point())
    ]
    if not_tensors:
        raise InputError(
            path,
            f"entries that are not floating-point tensors: {', '.join(map(str, not_tensors[:12]))}",
            "pass a 3dff.pth (the output of convert_ckpt.py)",
        )
    return data


def export_reference(model_dir: str | Path, out_path: str | Path, tcnn_dtype: torch.dtype = torch.float32) -> Path:
    """Write a model directory's weights as a reference ``3dff.pth`` (``torch.save``, atomically)."""
    state, info = read_model_weights(model_dir)
    try:
        reference = to_reference(state, info.config, tcnn_dtype)
    except ValueError as err:
        raise InputError(
            Path(model_dir) / "config.json", str(err), "only tcnn-compatible configs (paper, tiny) convert"
        ) from None
    with atomic_path(out_path) as tmp:
        torch.save(reference, tmp)
    return Path(out_path)


def import_reference(
    path: str | Path, config: G3DLFConfig, out_dir: str | Path, *, clip_dir: str | Path | None = None
) -> Path:
    """A reference ``3dff.pth`` trained with ``config`` -> a model directory (provenance: file name and sha256).

    The CLIP weights hash stays unknown (the reference used OpenAI's ViT-L/14@336 checkpoint; its Hugging
    Face conversion has other bytes), so queries accept any CLIP of the right architecture.
    """
    path = Path(path)
    state = from_reference(load_reference_file(path), config, path)
    provenance = {"kind": "reference", "file": path.name, "sha256": sha256_of(path)}
    return export_model(state, config, out_dir, clip_dir=clip_dir, provenance=provenance, source=path)
