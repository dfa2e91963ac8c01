"""load_pth: numpy-bearing torch.save files load; anything naming other globals is refused unexecuted."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from g3dlf_data.errors import InputError
from g3dlf_data.scan.safe_load import load_pth


def write_marker(path: str) -> None:
    """What a malicious pickle would run: proof of execution if the marker file ever appears."""
    Path(path).write_text("executed")


class MarkerPayload:
    """Pickles as a call to ``write_marker`` (a custom global, not on the allow-list)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (write_marker, (self.marker,))


class SystemPayload:
    """Pickles as ``os.system("touch <marker>")``."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_loads_sceneverse_tuple_and_label_dict(tmp_path):
    xyz = np.array([[0.5, 1.0, 0.0], [1.5, -2.0, 2.25]], dtype=np.float64)
    instance = np.array([3, -100], dtype=np.int64)
    torch.save((xyz, xyz * 100, np.array([5, 0], dtype=np.int64), instance), tmp_path / "scan.pth")
    torch.save({0: "chair", 3: "coffee table"}, tmp_path / "labels.pth")
    safe_globals_before = set(torch.serialization.get_safe_globals())

    loaded = load_pth(tmp_path / "scan.pth")
    assert isinstance(loaded, tuple) and len(loaded) == 4
    np.testing.assert_array_equal(loaded[0], xyz)
    assert loaded[0].dtype == np.float64 and loaded[3].dtype == np.int64
    assert loaded[3].tolist() == [3, -100]
    assert load_pth(tmp_path / "labels.pth") == {0: "chair", 3: "coffee table"}
    assert set(torch.serialization.get_safe_globals()) == safe_globals_before  # scoped, not global state


def test_loads_file_written_under_numpy_1(tmp_path):
    """numpy 1.x pickles name ``numpy.core.multiarray``; rewrite a file the way numpy 1 would have."""
    torch.save((np.arange(6, dtype=np.float32).reshape(2, 3), np.float64(2.5)), tmp_path / "new.pth")
    with zipfile.ZipFile(tmp_path / "new.pth") as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    pickle_name = next(name for name in members if name.endswith("/data.pkl"))
    assert b"numpy._core.multiarray" in members[pickle_name]
    members[pickle_name] = members[pickle_name].replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    with zipfile.ZipFile(tmp_path / "old.pth", "w", zipfile.ZIP_STORED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)

    points, scalar = load_pth(tmp_path / "old.pth")
    assert points.tolist() == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]
    assert points.dtype == np.float32 and scalar == 2.5


@pytest.mark.parametrize("payload_class, global_name", [(MarkerPayload, "write_marker"), (SystemPayload, "system")])
def test_refuses_non_allow_listed_global_without_running_it(tmp_path, payload_class, global_name):
    marker = tmp_path / "marker"
    torch.save((np.zeros((2, 3)), payload_class(marker)), tmp_path / "evil.pth")

    with pytest.raises(InputError) as caught:
        load_pth(tmp_path / "evil.pth")
    message = str(caught.value)
    assert message.startswith(str(tmp_path / "evil.pth"))
    assert "refusing to unpickle" in message and "not on the allow-list" in message
    assert global_name in caught.value.problem
    assert not marker.exists()


def test_refuses_object_arrays(tmp_path):
    torch.save((np.array(["a", 1], dtype=object),), tmp_path / "objects.pth")
    with pytest.raises(InputError, match="refusing to unpickle") as caught:
        load_pth(tmp_path / "objects.pth")
    assert caught.value.path == str(tmp_path / "objects.pth")


def test_truncated_file(tmp_path):
    torch.save((np.zeros((50, 3)),), tmp_path / "full.pth")
    data = (tmp_path / "full.pth").read_bytes()
    (tmp_path / "cut.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated") as caught:
        load_pth(tmp_path / "cut.pth")
    assert caught.value.path == str(tmp_path / "cut.pth")


@pytest.mark.parametrize("content", [b"", b"not a torch file\n", b"\x80\x02}q\x00."])
def test_not_a_torch_zip(tmp_path, content):
    (tmp_path / "bad.pth").write_bytes(content)
    with pytest.raises(InputError, match="not a torch.save zip container") as caught:
        load_pth(tmp_path / "bad.pth")
    assert caught.value.path == str(tmp_path / "bad.pth")


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="cannot read file") as caught:
        load_pth(tmp_path / "absent.pth")
    assert caught.value.path == str(tmp_path / "absent.pth")
