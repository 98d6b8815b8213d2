"""ovmap.utils.progress: a tqdm bar on a terminal, the iterable untouched otherwise; the frame
loop keeps its log lines when no one watches."""

from __future__ import annotations

import logging
import sys

import pytest
from tqdm import tqdm

from ovmap.pipeline import iter_frame_batches
from ovmap.synthetic import SimulatedSegmenter, make_synthetic_scene
from ovmap.utils.progress import bar_enabled, progress


def _pretend_stderr_is_a_terminal(monkeypatch):
    # In the test body: pytest swaps sys.stderr between fixture setup and the call.
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)


def test_disabled_returns_the_iterable_itself():
    items = [1, 2, 3]
    assert progress(items, desc="scene", enabled=False) is items


def test_enabled_draws_a_bar_on_stderr_and_yields_the_same_items(capsys):
    bar = progress(iter("abc"), total=3, desc="scene0000_00", unit="frame", enabled=True)
    assert isinstance(bar, tqdm)
    assert list(bar) == ["a", "b", "c"]
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "scene0000_00" in captured.err and "3/3" in captured.err and "frame" in captured.err


def test_none_follows_whether_stderr_is_a_terminal(capsys, monkeypatch):
    items = [1, 2]
    assert not bar_enabled() and progress(items) is items  # captured stderr is no TTY
    _pretend_stderr_is_a_terminal(monkeypatch)
    assert bar_enabled() and list(progress(items)) == items
    assert "2/2" in capsys.readouterr().err


def test_no_stderr_means_no_bar(monkeypatch):
    monkeypatch.setattr(sys, "stderr", None)
    assert not bar_enabled()


@pytest.fixture(scope="module")
def tiny_scene():
    return make_synthetic_scene("tiny", seed=0, frames=5)


def _frames_lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if " frames (" in r.getMessage()]


def test_frame_loop_without_terminal_logs_as_before(tiny_scene, caplog, capsys):
    n = len(tiny_scene.frames)
    with caplog.at_level(logging.INFO, logger="ovmap.pipeline"):
        seen = sum(len(f) for f, _ in iter_frame_batches(tiny_scene, SimulatedSegmenter(), 4, 2))
    assert seen == n
    lines = _frames_lines(caplog)
    steps = [*range(2, n + 1, 2), *([n] if n % 2 else [])]
    assert [line.split(" (")[0] for line in lines] == [
        f"{tiny_scene.name}: {i}/{n} frames" for i in steps
    ]
    assert capsys.readouterr().err == ""


def test_frame_loop_on_a_terminal_draws_a_bar_instead(tiny_scene, caplog, capsys, monkeypatch):
    _pretend_stderr_is_a_terminal(monkeypatch)
    n = len(tiny_scene.frames)
    with caplog.at_level(logging.INFO, logger="ovmap.pipeline"):
        seen = sum(len(f) for f, _ in iter_frame_batches(tiny_scene, SimulatedSegmenter(), 4, 2))
    assert seen == n
    assert _frames_lines(caplog) == []
    err = capsys.readouterr().err
    # tqdm redraws at most every 0.1 s and an inner bar is cleared when done, so under load the
    # last state drawn may be short of n/n: check the bar, not its final count.
    assert tiny_scene.name in err and f"0/{n}" in err and "frame" in err
