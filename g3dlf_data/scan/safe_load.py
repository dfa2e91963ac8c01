"""Load downloaded ``torch.save`` files (SceneVerse ``.pth``) without executing code from them.

In: a path to a ``torch.save`` zip container whose pickle holds numpy arrays, tuples, lists and
dicts of ints/strings (SceneVerse point clouds and ``instance_id_to_label`` maps).
Out: the unpickled Python object, with numpy arrays as numpy arrays.

``torch.load(weights_only=True)`` refuses every global that is not allow-listed; we allow exactly
the numpy reconstruction functions, ``ndarray``, ``dtype`` and the plain numeric dtype classes,
under both module spellings (files written under numpy 1.x say ``numpy.core.multiarray``, numpy 2.x
says ``numpy._core.multiarray``). Anything else (``os.system``, a custom class, object arrays) is
rejected before it can run. ``weights_only=False`` and ``pickle.load`` are never used.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import numpy as np

from g3dlf_data.errors import InputError
from g3dlf_data.storage import S3Path, as_path, open_whole

ZIP_LOCAL_HEADER_MAGIC = b"PK\x03\x04"
# Numeric and bool dtypes only: an object dtype would let the pickle smuggle in arbitrary objects.
ALLOWED_DTYPE_CODES = ("?", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8")


def _multiarray_module():
    """numpy's C multiarray module, found under its numpy-2 name first (numpy 1.x has only ``core``)."""
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 2
        from numpy.core import multiarray
    return multiarray


def numpy_allow_list() -> list:
    """The globals a numpy-bearing ``torch.save`` pickle may name, as ``safe_globals`` entries."""
    multiarray = _multiarray_module()
    named_functions = [
        (function, f"{module}.{function.__name__}")
        for function in (multiarray._reconstruct, multiarray.scalar)
        for module in ("numpy.core.multiarray", "numpy._core.multiarray")
    ]
    dtype_classes = [type(np.dtype(code)) for code in ALLOWED_DTYPE_CODES]
    return [*named_functions, np.ndarray, np.dtype, *dtype_classes]


def _check_zip_container(path: Path) -> None:
    """torch >= 1.6 writes a zip; a file without a zip directory is truncated or not a .pth at all."""
    try:
        with open_whole(path) as f:
            head = f.read(len(ZIP_LOCAL_HEADER_MAGIC))
            f.seek(0)
            complete = zipfile.is_zipfile(f)
    except OSError as err:
        raise InputError(path, f"cannot read file ({err.strerror})", "check the path and its permissions") from None
    if complete:
        return
    if head == ZIP_LOCAL_HEADER_MAGIC:
        raise InputError(
            path,
            "truncated torch.save zip container (no zip central directory at the end)",
            "the download or extraction was cut short; re-download it (merge split archives with `zip -F`)",
        )
    raise InputError(
        path,
        "not a torch.save zip container",
        "expected a .pth written by torch.save (torch >= 1.6); re-download or re-extract the file",
    )


def _refusal(path: Path, err: pickle.UnpicklingError) -> InputError:
    """Name the globals outside the allow-list (scanned statically, never executed) or torch's reason."""
    import torch

    try:
        offending = sorted(torch.serialization.get_unsafe_globals_in_checkpoint(str(path)))
    except (RuntimeError, ValueError, OSError):
        offending = []
    hint = (
        "the file is not a plain SceneVerse .pth (numpy arrays, dicts, lists); do not load it with "
        "weights_only=False unless you trust where it came from"
    )
    if offending:
        problem = f"refusing to unpickle {', '.join(offending)}: not on the allow-list of numpy globals"
        return InputError(path, problem, hint)
    after_marker = str(err).split("WeightsUnpickler error:", 1)[-1]
    reason = next((line.strip() for line in after_marker.splitlines() if line.strip()), "no detail")
    return InputError(path, f"refusing to unpickle content outside the allow-list ({reason})", hint)


def load_pth(path: Path) -> object:
    """``torch.load`` a downloaded file under the numpy allow-list; raise InputError for anything else."""
    import torch

    path = as_path(path)
    _check_zip_container(path)
    with torch.serialization.safe_globals(numpy_allow_list()):
        try:
            if isinstance(path, S3Path):  # read whole in one GET; torch parses the zip in memory
                with open_whole(path) as f:
                    return torch.load(f, weights_only=True, map_location="cpu")
            return torch.load(path, weights_only=True, map_location="cpu")
        except pickle.UnpicklingError as err:
            raise _refusal(path, err) from None
        except (RuntimeError, EOFError, OSError, KeyError, ValueError) as err:
            first_line = str(err).splitlines()[0] if str(err) else "no detail"
            raise InputError(
                path,
                f"corrupt torch.save file ({type(err).__name__}: {first_line})",
                "re-download or re-extract the file",
            ) from None
