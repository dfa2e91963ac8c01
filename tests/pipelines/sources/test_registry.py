"""The scan-source registry: every entry's reader implements the interface, and a wrong name is one clear line."""

from __future__ import annotations

import dataclasses

import pytest

from g3dlf_data.errors import DatasetError
from pipelines.sources import LANGUAGE_INPUTS, SOURCES, scan_source
from pipelines.sources.base import ScanSource


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_every_registered_source_implements_the_interface(name):
    source = scan_source(name)
    assert source.name == name and isinstance(source.reader, ScanSource)
    assert dataclasses.is_dataclass(source.reader.options) and source.reader.options() is not None  # defaults suffice
    assert set(source.language_inputs) <= set(LANGUAGE_INPUTS) and source.splits


def test_unknown_source_names_its_near_match():
    with pytest.raises(DatasetError, match=r"unknown source 'scanet'.*near: scannet"):
        scan_source("scanet")


def test_a_source_missing_a_member_cannot_be_made():
    class Incomplete(ScanSource):
        options = dict

        def discover_scenes(self, root, options):
            return []

    with pytest.raises(TypeError, match="read_scene"):
        Incomplete()
