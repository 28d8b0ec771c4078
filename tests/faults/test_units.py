"""In-process checks of the fault paths.

- The record off the control path: a slow, hung or full disk never blocks the caller, and a
  failure is reported once; summary.json survives a full disk; a record that cannot be
  opened leaves nothing behind.
- The virtual clock: a task that raises is a fault there too.
- The sampler's own stall check: commands that come late are held, no command at all for
  more than QUIET_K periods is a stall with feed hold.
"""

from __future__ import annotations

import errno
import json
import threading
import time

import pytest

from arsc_rt.runtime.engine import Job
from arsc_rt.service.record import RecordError, RecordWriter, RunRecord
from tests.conftest import CUTTING, load
from tests.faults import inject

pytestmark = pytest.mark.timeout(30)


class HungRecord(RunRecord):
    """A record on a disk that stops answering after the first row."""

    release = threading.Event()

    def row(self, values):
        if self.rows >= 1:
            self.release.wait(10)
        super().row(values)


def test_a_hung_disk_never_blocks_the_control_path_and_a_full_queue_is_a_failure(tmp_path):
    failures: list[BaseException] = []
    rec = HungRecord(tmp_path / "run", ["a", "b"])
    writer = RecordWriter(rec, failures.append, capacity=64)
    t0 = time.perf_counter()
    for i in range(1000):
        writer.row([i, i])
    elapsed = time.perf_counter() - t0
    HungRecord.release.set()
    writer.close()
    print(f"\nFIGURES 1000 rows handed to a hung record in {elapsed * 1e3:.1f} ms")
    assert elapsed < 0.5
    assert len(failures) == 1 and "cannot keep up" in str(failures[0])
    assert writer.dropped > 0


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO])
def test_a_full_or_failing_disk_is_reported_once_and_later_rows_are_dropped(tmp_path, code):
    failures: list[BaseException] = []

    class Full(RunRecord):
        def _open_stream(self, path):
            return inject.FullDiskFile(super()._open_stream(path), 3, code)

    writer = RecordWriter(Full(tmp_path / "run", ["a"]), failures.append)
    for i in range(50):
        writer.row([i])
    writer.close()
    assert len(failures) == 1 and isinstance(failures[0], OSError) and failures[0].errno == code
    assert writer.dropped > 0


def test_the_summary_goes_into_its_reserved_space_on_a_full_disk(tmp_path):
    from tests.faults.test_exits import tmpfs

    with tmpfs(tmp_path / "disk", "32k") as disk:
        rec = RunRecord(disk / "run", ["a"], flush_rows=1)
        with pytest.raises(OSError) as info:
            for i in range(100_000):
                rec.row([i] * 1)
        assert info.value.errno == errno.ENOSPC
        summary = {"final_state": "FAULT", "fault": {"reason": "record_failed"}, "pad": "x" * 3000}
        rec.write_summary(summary)
        assert json.loads((disk / "run" / "summary.json").read_text())["pad"] == "x" * 3000


def test_a_record_that_cannot_be_opened_leaves_nothing(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(RecordError, match="record folder"):
        RunRecord(blocker / "run", ["a"], config={"x": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@pytest.mark.parametrize("spec, task", [("estimator:raise:12", "estimator"), ("gain:raise:3", "gain")])
def test_a_raising_task_on_the_virtual_clock_is_a_fault_with_feed_hold(tmp_path, monkeypatch, spec, task):
    inject.install(spec, monkeypatch.setattr)
    cfg, raw = load(CUTTING)
    job = Job(cfg, raw, tmp_path / "run")
    summary = job.run_virtual()
    assert summary["final_state"] == "FAULT"
    assert summary["fault"]["reason"] == "task_failed" and summary["fault"]["task"] == task
    assert "InjectedFault" in summary["fault"]["error"]
    assert summary["last_command_v"] == summary["safe_command_v"]
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["final_state"] == "FAULT"


def _boundaries(job, n, post):
    """Tick the job's sampler through ``n`` boundaries; ``post(j)`` may post after boundary j."""
    seen = []
    while len(seen) < n:
        b = job.sampler.tick()
        if b is None:
            continue
        seen.append(b)
        if b.fault is not None:
            break
        post(b.index)
    return seen


def test_a_lagging_estimator_is_held_but_a_silent_one_is_a_stall():
    from arsc_rt.runtime.supervisor import QUIET_K

    cfg, raw = load(CUTTING, "timing.sampler=thread")
    lagging = Job(cfg, raw, None)
    lagging.configure()
    lagging.activate()
    # Every command arrives one boundary too late: held (late_commands), never a stall.
    seen = _boundaries(lagging, 20, lambda j: lagging.slot.post(j, (1.0,)))
    assert all(b.fault is None for b in seen) and lagging.sampler.late_commands == 19
    silent = Job(cfg, raw, None)
    silent.configure()
    silent.activate()
    silent.slot.post(2, (1.0,))
    seen = _boundaries(silent, 20, lambda j: None)
    assert seen[-1].fault == "task_stalled" and silent.fault_fields["task"] == "estimator"
    assert silent.fault_fields["quiet_periods"] == QUIET_K + 1
    assert silent.backend.last_command == silent.backend.safe_command()
