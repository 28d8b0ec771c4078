"""Per-task loop statistics, recorded in the hot loop at the cost of a few stores per cycle.

A :class:`LoopRecorder` keeps, pre-allocated, the start time, the execution time and the
wake-up lateness of a task's last ``capacity`` cycles, and the count of cycles recorded.
The task's own thread is its only writer: :meth:`LoopRecorder.record` writes one slot of
each column and then the count, with no lock and no allocation. One reader (the metrics
exporter, off the hot path) takes what is new with :meth:`LoopReader.drain`.

The columns may live in ``multiprocessing.shared_memory``: the sampler process writes
them, the daemon reads them (``timing.sampler: process``). The count is written after the
slot it covers, so a reader that sees the count sees the slot (stores are not reordered
with other stores on x86-64; on a weaker memory model the newest slot may be read stale).

A reader that falls more than ``capacity - MARGIN`` cycles behind loses the oldest ones:
they are counted as dropped, never read half-overwritten.

A recorder also carries a few named counters (:meth:`LoopRecorder.publish`, read with
:meth:`LoopRecorder.counters`): the sampler process publishes its backend's counters there
at each control boundary.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import time
from multiprocessing import shared_memory

import numpy as np

#: Slots a drain leaves unread at the old end of the ring: the writer may overwrite that
#: many while the reader copies (0.16 s of a 400 Hz sampler).
MARGIN = 64
#: Default capacity: 41 s of a 400 Hz sampler between two drains.
CAPACITY = 1 << 14
_COLUMNS = 3  # start_s, exec_s, late_s
_HEADER = 8  # the count, int64
#: Named counters a recorder carries: their values, and their names as JSON.
COUNTER_SLOTS = 32
_NAMES_BYTES = 2048


def _columns_end(capacity: int) -> int:
    return _HEADER + 8 * _COLUMNS * capacity


def _size(capacity: int) -> int:
    return _columns_end(capacity) + 8 + 8 * COUNTER_SLOTS + _NAMES_BYTES


class LoopRecorder:
    """Writer side: one :meth:`record` per task cycle.

    Parameters
    ----------
    task:
        The task's name (``sampler``, ``estimator``, ``gain``).
    capacity:
        Slots of the ring, a power of two of at least ``2 * MARGIN``.
    shm_name:
        Put the ring in this shared-memory block (``create`` it, or attach to it).
    """

    def __init__(
        self, task: str, capacity: int = CAPACITY, *, shm_name: str | None = None, create: bool = True
    ) -> None:
        if capacity < 2 * MARGIN or capacity & (capacity - 1):
            raise ValueError(f"capacity {capacity} is not a power of two of at least {2 * MARGIN}")
        self.task = task
        self.capacity = int(capacity)
        self._mask = self.capacity - 1
        self._shm: shared_memory.SharedMemory | None = None
        self._owner = create
        if shm_name is None:
            self._buf: memoryview = memoryview(bytearray(_size(capacity)))
        else:
            self._shm = shared_memory.SharedMemory(name=shm_name, create=create, size=_size(capacity) if create else 0)
            self._buf = self._shm.buf
        self.shm_name = shm_name
        self._count = self._buf[:_HEADER].cast("q")
        end = _columns_end(capacity)
        cols = self._buf[_HEADER:end].cast("d")
        c = self.capacity
        self._start = cols[:c]
        self._exec = cols[c : 2 * c]
        self._late = cols[2 * c :]
        self._n = int(self._count[0])
        self._names_len = self._buf[end : end + 8].cast("q")
        self._values = self._buf[end + 8 : end + 8 + 8 * COUNTER_SLOTS].cast("d")
        self._names = self._buf[end + 8 + 8 * COUNTER_SLOTS : _size(capacity)]
        self._published: tuple[str, ...] = ()

    @classmethod
    def shared(cls, task: str, capacity: int = CAPACITY) -> "LoopRecorder":
        """A recorder in a new shared-memory block; another process attaches by ``shm_name``."""
        name = f"arsc_loop_{task}_{os.getpid()}_{secrets.token_hex(4)}"
        return cls(task, capacity, shm_name=name, create=True)

    @classmethod
    def attach(cls, task: str, shm_name: str, capacity: int = CAPACITY) -> "LoopRecorder":
        return cls(task, capacity, shm_name=shm_name, create=False)

    @property
    def count(self) -> int:
        """Cycles recorded so far (by whichever process writes)."""
        return int(self._count[0])

    def record(self, start_s: float, exec_s: float, late_s: float = 0.0) -> None:
        """One cycle: when it started, how long it took, how late it woke (hot path)."""
        n = self._n
        i = n & self._mask
        self._start[i] = start_s
        self._exec[i] = exec_s
        self._late[i] = late_s
        n += 1
        self._n = n
        self._count[0] = n

    def record_end(self, exec_s: float) -> None:
        """A cycle that ends now and took ``exec_s`` (its start is now − ``exec_s``)."""
        self.record(time.perf_counter() - exec_s, exec_s)

    def publish(self, counters: dict[str, float | int]) -> None:
        """Set the named counters (the first ``COUNTER_SLOTS``; numbers only)."""
        keys = tuple(k for k, v in counters.items() if isinstance(v, (int, float)))[:COUNTER_SLOTS]
        if keys != self._published:
            data = json.dumps(keys).encode()
            if len(data) > _NAMES_BYTES:
                return
            self._names_len[0] = 0  # a reader sees no names while they change
            for i, k in enumerate(keys):
                self._values[i] = float(counters[k])
            self._names[: len(data)] = data
            self._names_len[0] = len(data)
            self._published = keys
            return
        values = self._values
        for i, k in enumerate(keys):
            values[i] = float(counters[k])

    def counters(self) -> dict[str, float]:
        """The named counters last published (empty before the first)."""
        n = int(self._names_len[0])
        if n <= 0:
            return {}
        try:
            keys = json.loads(bytes(self._names[:n]))
        except ValueError:
            return {}  # changing under the reader: the next reading has them
        return {str(k): float(self._values[i]) for i, k in enumerate(keys[:COUNTER_SLOTS])}

    def reader(self) -> "LoopReader":
        return LoopReader(self)

    def close(self) -> None:
        """Release the views; the creator of a shared block also removes it."""
        for view in (self._start, self._exec, self._late, self._count, self._names_len, self._values, self._names):
            view.release()
        if self._shm is not None:
            self._shm.close()
            if self._owner:
                try:
                    self._shm.unlink()
                except FileNotFoundError:
                    pass
            self._shm = None


class LoopReader:
    """Reader side of a :class:`LoopRecorder` (one reader; not thread-safe itself)."""

    def __init__(self, rec: LoopRecorder) -> None:
        self.rec = rec
        self.read = 0
        self.dropped = 0
        self._last_start = math.nan

    def drain(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What is new since the last drain: (periods, exec, late, start) in seconds.

        ``periods`` are the intervals between consecutive cycle starts, one fewer than the
        cycles over the whole run (the first cycle has no predecessor) and none across a gap
        of dropped cycles.
        """
        rec = self.rec
        n = rec.count
        new = n - self.read
        keep = min(new, rec.capacity - MARGIN)
        if new > keep:
            self.dropped += new - keep
            self._last_start = math.nan
        idx = np.arange(n - keep, n, dtype=np.int64) & rec._mask
        start = np.asarray(rec._start)[idx]
        exec_s = np.asarray(rec._exec)[idx]
        late = np.asarray(rec._late)[idx]
        self.read = n
        if keep == 0:
            return start[:0], exec_s, late, start
        prev = np.concatenate(([self._last_start], start))
        periods = np.diff(prev)
        if math.isnan(self._last_start):
            periods = periods[1:]
        self._last_start = float(start[-1])
        return periods, exec_s, late, start
