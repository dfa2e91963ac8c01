"""``key=value`` settings applied to a config dataclass, checked against its fields: the one way every command-line
setting that has no flag of its own reaches a config (``g3dlf-data ingest ... --option``, ``g3dlf train --set``).

In: a dataclass instance (nested dataclasses, dicts, lists and tuples allowed) and assignments such as
``frame_skip=2``, ``views=[panorama]`` or, for a nested field, ``loss_weights.bev_object=0.5``. Values are YAML
scalars or lists (``null``, ``true``, ``2e-4``, ``[a, b]``), converted to the field's type by OmegaConf.
Out: a new instance of the same class (the input is left as it is). An unknown key, a value of the wrong type or an
assignment without ``=`` is one `DatasetError` line naming the key and, for a typo, its nearest field names.
"""

from __future__ import annotations

import difflib
from dataclasses import fields, is_dataclass
from typing import Any, Sequence, TypeVar

from g3dlf_data.errors import DatasetError

T = TypeVar("T")


def field_names(config: Any, prefix: str = "") -> list[str]:
    """Every settable key of a dataclass, dotted for nested dataclasses (``model.view.sparse``)."""
    names = []
    for item in fields(config):
        value = getattr(config, item.name)
        names += field_names(value, f"{prefix}{item.name}.") if is_dataclass(value) else [f"{prefix}{item.name}"]
    return names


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
            raise DatasetError(
                f"{what} {assignment!r}: {label} has no setting {key!r}"
                f" (near: {', '.join(near) or 'none'}; all: {', '.join(known)})"
            )
        try:
            base = OmegaConf.merge(base, OmegaConf.from_dotlist([f"{key}={value}"]))
        except OmegaConfBaseException as err:
            reason = str(err).splitlines()[0].strip()
            raise DatasetError(f"{what} {assignment!r}: {reason}") from None
    try:
        return OmegaConf.to_object(base)
    except (OmegaConfBaseException, TypeError, ValueError) as err:
        raise DatasetError(f"{what}: the settings do not make valid {label}: {err}") from None
