"""``key=value`` settings applied to a config dataclass, checked against its fields: the one way every command-line
setting that has no flag of its own reaches a config (``g3dlf-data ingest ... --option``, ``g3dlf train --set``).

In: a dataclass instance (nested dataclasses, dicts, lists and tuples allowed) and assignments such as
``frame_skip=2``, ``views=[panorama]`` or, for a nested field, ``loss_weights.bev_object=0.5``. Values are YAML
scalars or lists (``null``, ``true``, ``2e-4``, ``[a, b]``), converted to the field's type by OmegaConf.
Out: a new instance of the same class (the input is left as it is). An unknown key, a value of the wrong type or an
assignment without ``=`` is one `DatasetError` line naming the key and, for a typo, its nearest field names. Keys of
a dict-valued field are settings of their own (``batch_size.hm3d=1``; a new key is refused like a typo); the whole
dict can be given at once (``batch_size={scannet: 2}``).
`assignments` turns nested data (a preset, a YAML / JSON file read by `file_assignments`) into such assignments, so
files and presets reach a config through the same checks.
"""

from __future__ import annotations

import difflib
import json
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence, TypeVar

from g3dlf_data.errors import DatasetError

T = TypeVar("T")
LISTED_KEYS = 30  # an unknown key's message lists every key when there are at most this many


def field_names(config: Any, prefix: str = "") -> list[str]:
    """Every settable key of a dataclass, dotted for nested dataclasses (``model.view.sparse``) and for the keys of
    non-empty dict fields (``batch_size.hm3d``)."""
    names = []
    for item in fields(config):
        value, key = getattr(config, item.name), f"{prefix}{item.name}"
        if is_dataclass(value):
            names += field_names(value, key + ".")
        elif isinstance(value, dict) and value:
            names += [f"{key}.{name}" for name in value]
        else:
            names.append(key)
    return names


def assignments(data: Mapping[str, Any], prefix: str = "") -> list[str]:
    """``key=value`` assignments (dotted keys, JSON values, which YAML reads alike) of nested data."""
    out = []
    for key, value in data.items():
        if isinstance(value, Mapping) and value:
            out += assignments(value, f"{prefix}{key}.")
        else:
            out.append(f"{prefix}{key}={json.dumps(value)}")
    return out


def file_assignments(path: str | Path) -> list[str]:
    """The `assignments` of a YAML or JSON file holding one mapping; a file that is not is one `DatasetError` line."""
    from omegaconf import DictConfig, OmegaConf
    from omegaconf.errors import OmegaConfBaseException
    from yaml import YAMLError

    try:
        loaded = OmegaConf.load(path)
    except (OSError, UnicodeDecodeError, YAMLError, OmegaConfBaseException) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise DatasetError(f"{path}: not a readable YAML or JSON file ({reason})") from None
    if not isinstance(loaded, DictConfig):
        raise DatasetError(f"{path}: expected a mapping of settings (key: value), found a list")
    return assignments(OmegaConf.to_container(loaded))


def apply_overrides(config: T, assignments: Sequence[str], *, what: str = "--option", label: str | None = None) -> T:
    """``config`` with each ``key=value`` of ``assignments`` applied (later ones win); ``what`` names the option
    and ``label`` the config (default: its class name) in error messages."""
    if not assignments:
        return config
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    label = label or type(config).__name__
    base = OmegaConf.structured(config)
    known = field_names(config)
    for assignment in assignments:
        key, sep, value = assignment.partition("=")
        key = key.strip()
        if not sep or not key:
            raise DatasetError(f"{what} {assignment!r}: expected KEY=VALUE, e.g. {what} {known[0]}=...")
        top = key.split(".")[0]
        if key not in known and not any(k.startswith(key + ".") or key.startswith(k + ".") for k in known):
            near = difflib.get_close_matches(key, known, n=3, cutoff=0.5) or difflib.get_close_matches(top, known, n=3)
            listed = f"; all: {', '.join(known)}" if len(known) <= LISTED_KEYS else ""
            raise DatasetError(
                f"{what} {assignment!r}: {label} has no setting {key!r} (near: {', '.join(near) or 'none'}{listed})"
            )
        try:
            base = OmegaConf.merge(base, OmegaConf.from_dotlist([f"{key}={value}"]))
        except OmegaConfBaseException as err:
            reason = str(err).splitlines()[0].strip()
            raise DatasetError(f"{what} {assignment!r}: {reason}") from None
    try:
        return OmegaConf.to_object(base)
    except (OmegaConfBaseException, TypeError, ValueError) as err:
        raise DatasetError(f"{what} {label} would not be valid: {err}") from None
