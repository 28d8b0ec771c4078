"""Run records: ``steps.csv`` (flushed every N rows), ``summary.json``, a copy of the config.

``steps.csv`` is appended row by row and flushed to the kernel every ``flush_rows`` rows,
so after SIGKILL it parses up to its last flush (a torn last line is the only possible
damage, and :func:`read_steps` drops it). ``summary.json`` is written atomically
(temporary file, fsync, rename), so it is either the old one or the new one, never half.

Space for ``summary.json`` is set aside when the record is opened (a reserve file of
``SUMMARY_RESERVE_BYTES``, released just before the summary is written), so that a disk
that filled up during the run still takes the summary. A record that cannot be opened
(folder unwritable, disk full at start) raises :class:`RecordError` and leaves nothing
behind: what the failed opening created is removed again.

:class:`RecordWriter` takes the writing off the control path: the estimator task hands it
rows through a bounded queue and a writer thread writes them; a write that fails (disk
full, I/O error) or a queue that overflows is reported once through ``on_failure`` and
the writer stops writing, so that the record can never stop the control loop.
"""

from __future__ import annotations

import csv
import errno
import json
import math
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from arsc_rt.errors import RuntimeFault

#: Bytes set aside for summary.json while the run writes its record.
SUMMARY_RESERVE_BYTES = 8192
#: Items the writer queue holds (rows and raw-sample blocks) before it counts as failed.
QUEUE_ITEMS = 512


class RecordError(RuntimeFault):
    """The run record cannot be written (folder unwritable, disk full, I/O error)."""


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return f"{value:.9g}"
    return str(value)


class RunRecord:
    def __init__(
        self,
        out_dir: str | Path,
        columns: Sequence[str],
        *,
        flush_rows: int = 20,
        config: Mapping[str, Any] | None = None,
        raw_columns: Sequence[str] | None = None,
    ) -> None:
        self.dir = Path(out_dir)
        self.columns = list(columns)
        self.flush_rows = max(1, int(flush_rows))
        self._pending = 0
        self.rows = 0
        self._raw: Any = None
        self._steps: Any = None
        self._created: list[Path] = []
        self._created_dirs: list[Path] = []
        self._reserve = self.dir / ".summary.reserve"
        try:
            self._open(config, raw_columns)
        except OSError as err:
            self.discard()
            raise RecordError(f"record folder {str(self.dir)!r}: {err.strerror or err}") from None

    def _open(self, config: Mapping[str, Any] | None, raw_columns: Sequence[str] | None) -> None:
        missing = [p for p in (self.dir, *self.dir.parents) if not p.exists()]
        self.dir.mkdir(parents=True, exist_ok=True)
        self._created_dirs = missing  # innermost first
        self._new_file(self._reserve, "wb").close()
        fd = os.open(self._reserve, os.O_WRONLY)
        try:
            os.posix_fallocate(fd, 0, SUMMARY_RESERVE_BYTES)
        finally:
            os.close(fd)
        if config is not None:
            with self._new_file(self.dir / "config.yaml", "w") as fh:
                yaml.safe_dump(dict(config), fh, sort_keys=False)
                fh.flush()
        self._steps = self._open_stream(self.dir / "steps.csv")
        self._steps.write(",".join(self.columns) + "\n")
        self._steps.flush()
        if raw_columns is not None:
            self._raw = self._open_stream(self.dir / "raw_samples.csv")
            self._raw.write(",".join(raw_columns) + "\n")
            self._raw.flush()

    def _new_file(self, path: Path, mode: str) -> Any:
        fh = open(path, mode, encoding=None if "b" in mode else "utf-8", newline=None if "b" in mode else "")
        self._created.append(path)
        return fh

    def _open_stream(self, path: Path) -> Any:
        """Open one of the record's CSV streams (a subclass may wrap the file object)."""
        return self._new_file(path, "w")

    def discard(self) -> None:
        """Remove what this record created (a run that never started leaves no folder)."""
        for fh in (self._steps, self._raw):
            if fh is not None:
                try:
                    fh.close()
                except OSError:
                    pass
        for path in self._created:
            try:
                path.unlink()
            except OSError:
                pass
        for folder in self._created_dirs:
            try:
                folder.rmdir()
            except OSError:
                break
        self._created, self._created_dirs = [], []

    def row(self, values: Sequence[Any]) -> None:
        self._steps.write(",".join(_fmt(v) for v in values) + "\n")
        self.rows += 1
        self._pending += 1
        if self._pending >= self.flush_rows:
            self.flush()

    def raw(self, rows: Iterable[Sequence[float]]) -> None:
        if self._raw is None:
            return
        self._raw.writelines(",".join(_fmt(float(v)) for v in r) + "\n" for r in rows)

    def flush(self) -> None:
        if not self._steps.closed:
            self._steps.flush()
        if self._raw is not None and not self._raw.closed:
            self._raw.flush()
        self._pending = 0

    def write_summary(self, summary: Mapping[str, Any]) -> Path:
        """Write summary.json atomically, into the space reserved for it if the disk is full.

        Falls back to a compact summary of the essentials (state, fault, reason) when even
        the reserve cannot hold the full one; raises :class:`RecordError` when nothing fits.
        """
        path = self.dir / "summary.json"
        try:
            self._reserve.unlink()
        except FileNotFoundError:
            pass
        except OSError:
            pass
        try:
            write_json_atomic(path, summary)
        except OSError as err:
            if err.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise RecordError(f"summary.json in {str(self.dir)!r}: {err.strerror or err}") from None
            keys = ("job", "final_state", "finished_reason", "fault", "control_steps", "machining_time_s")
            compact = {k: summary.get(k) for k in keys} | {"record_complete": False, "note": "disk full"}
            try:
                write_json_atomic(path, compact, indent=None)
            except OSError as err2:
                raise RecordError(f"summary.json in {str(self.dir)!r}: {err2.strerror or err2}") from None
        return path

    def close(self) -> None:
        """Flush and close the streams; the first OSError is raised after all are closed."""
        first: OSError | None = None
        for fh in (self._steps, self._raw):
            if fh is None or fh.closed:
                continue
            try:
                fh.flush()
                os.fsync(fh.fileno())
            except OSError as err:
                first = first or err
            try:
                fh.close()
            except OSError as err:
                first = first or err
        self._pending = 0
        if first is not None:
            raise first


def write_json_atomic(path: Path, data: Mapping[str, Any], *, indent: int | None = 2) -> None:
    """Write ``data`` as JSON to ``path``: temporary file, fsync, rename (never half a file).

    The temporary file is this process's own, so two writers of one file never share it.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=indent, sort_keys=True, default=_json_default)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    try:
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)  # the rename itself survives a power loss
    except OSError:
        pass
    finally:
        os.close(dir_fd)


class RecordWriter:
    """The run record written off the control path (see the module docstring).

    Parameters
    ----------
    record:
        The open :class:`RunRecord`.
    on_failure:
        Called once, from the writer thread (or the caller when not threaded), with the
        exception that stopped the record.
    threaded:
        True: a writer thread behind a bounded queue (real time). False: every item is
        written at once by the caller (the virtual clock, where runs must be reproducible).
    capacity:
        Items the queue holds; a full queue is a failure (the disk cannot keep up).
    """

    def __init__(
        self,
        record: RunRecord,
        on_failure: Callable[[BaseException], None],
        *,
        threaded: bool = True,
        capacity: int = QUEUE_ITEMS,
    ) -> None:
        self.record = record
        self.on_failure = on_failure
        self.threaded = threaded
        self.failed: BaseException | None = None
        self.dropped = 0
        self.written = 0
        #: Monotonic time the item being written was taken (0.0 while idle): the stall check.
        self.busy_since = 0.0
        self._queue: queue.Queue[tuple[str, Any] | None] = queue.Queue(maxsize=max(1, int(capacity)))
        self._thread: threading.Thread | None = None
        self._fail_lock = threading.Lock()
        if threaded:
            self._thread = threading.Thread(target=self._run, name="arsc-recorder", daemon=True)
            self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread is None or self._thread.is_alive()

    def row(self, values: Sequence[Any]) -> None:
        self._submit("row", values)

    def raw(self, rows: Any) -> None:
        self._submit("raw", rows)

    def _submit(self, kind: str, payload: Any) -> None:
        if self.failed is not None:
            self.dropped += 1
            return
        if not self.threaded:
            self._write(kind, payload)
            return
        try:
            self._queue.put_nowait((kind, payload))
        except queue.Full:
            self._fail(RecordError(f"record writer cannot keep up: {self._queue.maxsize} items queued"))

    def _write(self, kind: str, payload: Any) -> None:
        self.busy_since = time.monotonic()
        try:
            if kind == "row":
                self.record.row(payload)
            else:
                self.record.raw(payload)
            self.written += 1
        except BaseException as err:  # noqa: BLE001 - any failure of the record is reported, never raised here
            self._fail(err)
        finally:
            self.busy_since = 0.0

    def _fail(self, err: BaseException) -> None:
        with self._fail_lock:
            if self.failed is not None:
                return
            self.failed = err
        self.on_failure(err)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self.failed is None:
                self._write(*item)
            else:
                self.dropped += 1

    def close(self, timeout_s: float = 5.0) -> bool:
        """Write what is queued, then flush and close the record; False if the writer hung."""
        if self._thread is not None:
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    self._queue.put(None, timeout=0.1)
                    break
                except queue.Full:
                    if time.monotonic() > deadline or not self._thread.is_alive():
                        break
            self._thread.join(max(0.0, deadline - time.monotonic()))
            if self._thread.is_alive():
                return False
        try:
            self.record.close()
        except OSError as err:
            self._fail(err)
        return True


def _json_default(obj: Any) -> Any:
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:
        pass
    return str(obj)


def read_steps(path: str | Path) -> tuple[list[str], list[dict[str, float | str]]]:
    """Parse ``steps.csv``, dropping a torn last line left by a crash."""
    with open(path, encoding="utf-8", newline="") as fh:
        text = fh.read()
    lines = text.split("\n")
    if lines and lines[-1] != "":
        lines = lines[:-1]  # the last line was not terminated: torn by a crash
    reader = csv.reader(line for line in lines if line)
    header = next(reader)
    rows: list[dict[str, float | str]] = []
    for fields in reader:
        if len(fields) != len(header):
            break
        row: dict[str, float | str] = {}
        for key, val in zip(header, fields):
            try:
                row[key] = float(val)
            except ValueError:
                row[key] = val
        rows.append(row)
    return header, rows
