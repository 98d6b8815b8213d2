"""ovmap.utils.io's atomic writes: files follow the umask, a failed write changes nothing."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from ovmap.utils.io import atomic_path, write_json_atomic, write_text_atomic


@pytest.fixture(params=[0o022, 0o002])
def umask(request):
    """Runs the test under each umask and restores the process's own afterwards."""
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return path.stat().st_mode & 0o777


def test_written_files_follow_the_umask(tmp_path, umask):
    expected = 0o666 & ~umask  # 0644 under 022, 0664 under 002
    write_text_atomic(tmp_path / "config.yaml", "a: 1\n")
    write_json_atomic(tmp_path / "metrics.json", {"ap": 0.5})
    with atomic_path(tmp_path / "maps" / "scene.npz") as tmp:
        np.savez_compressed(tmp, x=np.zeros(3))
    for name in ("config.yaml", "metrics.json", "maps/scene.npz"):
        assert _mode(tmp_path / name) == expected, name


def test_a_replaced_file_follows_the_umask_too(tmp_path, umask):
    path = tmp_path / "metrics.json"
    path.write_text("{}")
    path.chmod(0o600)
    write_json_atomic(path, {"ap": 1.0})
    assert _mode(path) == 0o666 & ~umask


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "metrics.json"
    write_text_atomic(path, "old\n")
    with pytest.raises(RuntimeError, match="killed"):
        with atomic_path(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_a_failed_first_write_leaves_nothing(tmp_path):
    with pytest.raises(ValueError, match="bad"):
        with atomic_path(tmp_path / "scene.npz") as tmp:
            np.savez(tmp, x=np.zeros(2))
            raise ValueError("bad")
    assert list(tmp_path.iterdir()) == []


def test_the_temporary_keeps_the_suffix_and_is_unique(tmp_path):
    path = tmp_path / "map.npz"
    with atomic_path(path) as a, atomic_path(path) as b:
        assert a.suffix == b.suffix == ".npz"
        assert a != b and a.parent == b.parent == tmp_path
