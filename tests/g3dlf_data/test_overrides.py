"""`g3dlf_data.overrides`: key=value settings on dataclasses, nested data as assignments, YAML / JSON files."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from g3dlf_data.errors import DatasetError
from g3dlf_data.overrides import apply_overrides, assignments, field_names, file_assignments


@dataclass(frozen=True)
class Inner:
    size: int = 2
    name: str = "a"


@dataclass(frozen=True)
class Outer:
    rate: float = 0.5
    inner: Inner = field(default_factory=Inner)
    weights: dict[str, float] = field(default_factory=lambda: {"x": 1.0, "y": 2.0})
    views: list[str] = field(default_factory=list)


def test_field_names_list_nested_fields_and_dict_keys():
    assert field_names(Outer()) == ["rate", "inner.size", "inner.name", "weights.x", "weights.y", "views"]


def test_assignments_round_trip_through_apply_overrides():
    changed = Outer(0.1, Inner(7, "b"), {"x": 3.0, "y": 2.0}, ["p", "q"])
    data = {"rate": 0.1, "inner": {"size": 7, "name": "b"}, "weights": {"x": 3.0}, "views": ["p", "q"]}
    assert assignments(data) == ["rate=0.1", "inner.size=7", 'inner.name="b"', "weights.x=3.0", 'views=["p", "q"]']
    assert apply_overrides(Outer(), assignments(data)) == changed
    assert Outer() == Outer()  # the input is left as it is


def test_unknown_keys_are_refused_with_near_matches():
    with pytest.raises(
        DatasetError,
        match=r"--option 'weights.z=1': Outer has no setting 'weights.z' \(near: weights.y, weights.x; all: rate,",
    ):
        apply_overrides(Outer(), ["weights.z=1"])
    with pytest.raises(
        DatasetError, match=r"--set 'inner.sise=1': the thing has no setting 'inner.sise' \(near: inner.size"
    ):
        apply_overrides(Outer(), ["inner.sise=1"], what="--set", label="the thing")
    with pytest.raises(DatasetError, match="could not be converted to Integer"):
        apply_overrides(Outer(), ["inner.size=big"])


def test_file_assignments_read_yaml_and_json(tmp_path):
    (tmp_path / "a.yaml").write_text("rate: 0.25\ninner:\n  name: c\n")
    (tmp_path / "a.json").write_text('{"rate": 0.25, "inner": {"name": "c"}}')
    for name in ("a.yaml", "a.json"):
        assert apply_overrides(Outer(), file_assignments(tmp_path / name)) == Outer(0.25, Inner(2, "c"))
    (tmp_path / "bad.yaml").write_text("rate: [1,\n")
    with pytest.raises(DatasetError, match="bad.yaml: not a readable YAML or JSON file"):
        file_assignments(tmp_path / "bad.yaml")
