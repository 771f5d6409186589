"""The state writer: learned states written off the caller's thread, the newest per path, failures logged."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from shared.atomic import StateWriter, atomic_savez


def test_submitted_states_are_on_disk_after_flush(tmp_path: Path) -> None:
    writer = StateWriter()
    for k in range(3):
        writer.submit(tmp_path / f"s{k}.npz", a=np.full(10, k, np.float32))
    assert writer.flush(10.0)
    for k in range(3):
        with np.load(tmp_path / f"s{k}.npz") as data:
            np.testing.assert_array_equal(data["a"], np.full(10, k, np.float32))
    assert writer.writes == 3 and writer.failures == 0


def test_the_newest_state_of_a_path_wins(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """States submitted while the writer is busy replace each other: the last one is what ends up on disk."""
    gate = threading.Event()
    started = threading.Event()
    import shared.atomic as atomic

    def slow_savez(path: Path | str, **arrays: object) -> None:
        started.set()
        gate.wait(10.0)
        atomic_savez(path, **arrays)

    monkeypatch.setattr(atomic, "atomic_savez", slow_savez)
    writer = StateWriter()
    target = tmp_path / "bg.npz"
    writer.submit(tmp_path / "other.npz", a=np.zeros(1))
    assert started.wait(10.0)  # the writer is inside the first write
    for k in range(5):
        writer.submit(target, a=np.array([k]))
    assert not writer.flush(0.05)  # still busy: flush tells
    gate.set()
    assert writer.flush(10.0)
    with np.load(target) as data:
        assert data["a"].tolist() == [4]
    assert writer.writes == 2  # the first file and only the newest of the five


def test_a_failed_write_is_counted_and_the_writer_goes_on(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    writer = StateWriter()
    writer.submit(blocker / "bg.npz", a=np.zeros(2))
    writer.submit(tmp_path / "ok.npz", a=np.ones(2))
    assert writer.flush(10.0)
    assert writer.failures == 1 and writer.writes == 1
    assert "not written" in caplog.text
    assert (tmp_path / "ok.npz").is_file()


def test_savez_round_trip_keeps_every_dtype_and_shape(tmp_path: Path) -> None:
    import json

    arrays = {
        "meta": np.array(json.dumps({"k": 1, "name": "s00"})),
        "ema": np.linspace(0, 1, 334 * 22, dtype=np.float32).astype(np.float16).reshape(334, 22),
        "bits": np.packbits(np.arange(1000) % 3 == 0),
        "empty": np.zeros((0, 3), np.float64),
    }
    atomic_savez(tmp_path / "state.npz", **arrays)
    with np.load(tmp_path / "state.npz", allow_pickle=False) as data:
        assert sorted(data.files) == sorted(arrays)
        for name, value in arrays.items():
            assert data[name].dtype == value.dtype and data[name].shape == value.shape
            np.testing.assert_array_equal(data[name], value)
        assert json.loads(str(data["meta"]))["name"] == "s00"


def test_the_writer_thread_runs_below_the_frame_loops_priority(tmp_path: Path) -> None:
    import os

    import shared.atomic as atomic

    writer = StateWriter()
    writer.submit(tmp_path / "s.npz", a=np.zeros(4))
    assert writer.flush(10.0)
    thread = writer._thread
    assert thread is not None and thread.is_alive() and thread.native_id is not None
    own = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert os.getpriority(os.PRIO_PROCESS, thread.native_id) == min(19, own + atomic.WRITER_NICE)
