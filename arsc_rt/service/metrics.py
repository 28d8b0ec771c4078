"""Prometheus metrics of the daemon: an HTTP endpoint and a node_exporter text file.

What is exported (every metric carries the labels ``machine`` and ``job``):

- per task (``task`` = ``sampler``, ``estimator``, ``gain``), the way ros2_control's
  controller manager keeps an execution-time and a periodicity statistic per controller:
  ``arsc_task_execution_seconds`` and ``arsc_task_period_seconds`` histograms (the period
  is the measured interval between two cycle starts; ros2_control reports its inverse, the
  rate), and for the sampler ``arsc_sampler_wake_lateness_seconds`` (its jitter);
- counters: ``arsc_overruns_total{task}``, ``arsc_late_commands_total``,
  ``arsc_gain_rejections_total``, ``arsc_faults_total{reason}``,
  ``arsc_reactions_total{kind}``, ``arsc_backend_counter_total{counter}`` (the backend's
  ``stats()``: CRC errors, lost frames, ...), ``arsc_control_steps_total``;
- gauges: the regulated force, its set point, the feed, the feed scale (the commanded feed
  over ``limits.feed_max_mm_min``), the command, the lifecycle state and the control mode
  (one series per value, 1 for the present one), the tool, the process-gain estimate and
  the wear fraction.

Timing is recorded in the tasks by :class:`~arsc_rt.runtime.loopstats.LoopRecorder` (a few
stores per cycle) and aggregated here, off the hot path. The exporter thread drains the
recorders and renders the exposition (prometheus_client's ``generate_latest``) once every
``RENDER_S``, in slices of a few hundred microseconds, each started right after a sampler
cycle, so that the work, which holds the interpreter, falls between two sampler deadlines
rather than on one (in thread mode the sampler shares this interpreter). A scrape and the
text file get those bytes: at most ``RENDER_S`` old during the run, and complete at stop.
The exporter and HTTP threads run under SCHED_FIFO one priority below the gain task when
``timing.realtime.sched_fifo`` (and it is permitted): a thread that holds the interpreter
while the sampler waits for it must not be descheduled by the host's other work. The HTTP
server answers one request at a time (no thread per request), each also started right
after a sampler cycle, and so is each write of the text file.

In process mode (``timing.sampler: process``) the sampler's recorder is in shared memory,
so its histograms and its overruns (counted from the recorded lateness, by the sampler's
own rule) are live as in thread mode; the late commands come with each boundary, as the
runtime mirrors them; the backend's counters are published by the sampler process into
the same shared memory at each control boundary, and taken from its final report at the
end. The gauges are read from the parent's objects (the last control step) at each
rendering.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import structlog

from arsc_rt.errors import ConfigError
from arsc_rt.runtime.loopstats import LoopRecorder
from arsc_rt.runtime.supervisor import Mode, State
from arsc_rt.service.metricsdata import LawProvider, ShopAttributes, ShopProvider, TaskStats, static_process_gain

__all__ = ["LawProvider", "MetricsExporter", "ShopAttributes", "ShopProvider", "start_metrics", "static_process_gain"]

log = structlog.get_logger("arsc_rt.metrics")

#: Seconds between two renderings of the exposition (the exporter thread's tick).
RENDER_S = 1.0


class MetricsExporter:
    """The metrics of one real-time run: recorders in the tasks, a collector, the endpoint.

    Build it after the :class:`~arsc_rt.runtime.realtime.RealtimeRunner` and before
    ``runner.run()`` (it attaches the recorders), :meth:`start` it, and :meth:`close` it
    after the run: the final drain and text file then hold every cycle of the run.
    """

    def __init__(self, cfg: Any, job: Any, runner: Any, *, provider: ShopProvider | None = None) -> None:
        self.cfg = cfg
        self.job = job
        self.runner = runner
        #: The shop-floor supervision's view (tool table, reactions, wear); replace to wire it.
        self.provider: ShopProvider = provider or LawProvider(job)
        self.machine = cfg.labels.machine or socket.gethostname()
        self.job_label = cfg.labels.job or job.cfg.job.name
        self._lock = threading.Lock()
        self._stop = threading.Event()
        #: CPU time this exporter has used, by part (its own cost; ``arsc_metrics_cpu_seconds_total``).
        self.cpu_s = {"render": 0.0, "http": 0.0}
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._server_thread: threading.Thread | None = None
        self.registry: Any = None
        self.port: int | None = None
        self.tasks: list[TaskStats] = []
        self._body = b""
        if runner.process is not None:
            rec = LoopRecorder.shared("sampler")
            runner.process.loop_recorder = rec.shm_name
        else:
            rec = LoopRecorder("sampler")
            runner.loop.recorder = rec
        self.tasks.append(TaskStats("sampler", rec, job.period_s))
        est = LoopRecorder("estimator")
        job.estimator.stats.recorder = est
        self.tasks.append(TaskStats("estimator", est, job.control_period_s))
        if job.gain_task is not None:
            gain = LoopRecorder("gain")
            job.gain_task.stats.recorder = gain
            self.tasks.append(TaskStats("gain", gain, job.control_period_s * job.cfg.control.gain_update_every))

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Register the collector, listen on ``address:port``, start the exporter thread."""
        try:
            from prometheus_client import CollectorRegistry
        except ImportError:
            raise ConfigError(
                "metrics.enabled: got true, but the prometheus_client package is not installed; "
                "expected it installed (pip install 'arsc-rt[metrics]') or metrics.enabled: false"
            ) from None
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(self)
        cfg = self.cfg
        self.render()
        try:
            self._server, self._server_thread = _serve(
                cfg.address,
                cfg.port,
                self._app,
                on_start=self._realtime,
                before_request=self._after_sampler_cycle,
                on_request=self._count_http,
            )
        except OSError as err:
            raise ConfigError(
                f"metrics.port: cannot listen on {cfg.address}:{cfg.port} ({err.strerror or err}); "
                f"expected a free port (0 = any)"
            ) from None
        self.port = int(self._server.server_address[1])
        log.info(
            "metrics_serving",
            address=cfg.address,
            port=self.port,
            textfile=cfg.textfile,
            machine=self.machine,
            job=self.job_label,
        )
        self._thread = threading.Thread(target=self._run, name="arsc-metrics", daemon=True)
        self._thread.start()

    def _realtime(self) -> None:
        """SCHED_FIFO for the calling exporter thread, one priority below the gain task's."""
        realtime = self.job.cfg.timing.realtime
        if realtime.sched_fifo and hasattr(os, "sched_setscheduler"):
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, realtime.gain_priority - 1)))
            except OSError as err:  # not permitted: the normal scheduler, as for the other tasks
                log.debug("metrics_normal_scheduler", error=str(err))

    def _run(self) -> None:
        self._realtime()
        every = self.cfg.textfile_every_s
        next_file = time.monotonic() + every
        while not self._stop.wait(RENDER_S):
            cpu0 = time.thread_time()
            try:
                self.render(sliced=True)
                if self.cfg.textfile is not None and time.monotonic() >= next_file:
                    next_file = time.monotonic() + every
                    self._after_sampler_cycle()
                    self.write_textfile()
            except Exception as err:  # noqa: BLE001 - metrics must never stop the daemon
                log.error("metrics_failed", error=f"{type(err).__name__}: {err}")
            self.cpu_s["render"] += time.thread_time() - cpu0

    def _count_http(self, cpu_s: float) -> None:
        self.cpu_s["http"] += cpu_s

    def _after_sampler_cycle(self) -> None:
        """Return just after the sampler recorded a cycle (or after two periods without one)."""
        rec, period = self.tasks[0].rec, self.job.period_s
        n0, give_up = rec.count, time.monotonic() + 2 * period
        while rec.count == n0 and time.monotonic() < give_up:
            time.sleep(period / 8)

    def render(self, *, sliced: bool = False) -> bytes:
        """Drain the recorders and render the exposition that scrapes and the text file get.

        ``sliced``: one family group at a time, each right after a sampler cycle (the
        exporter thread during the run); the bytes are the same as in one go.
        """
        from prometheus_client import generate_latest

        if sliced:
            self._after_sampler_cycle()
        families = list(self.collect())  # one consistent snapshot
        parts = []
        for group in _groups(families):
            if sliced:
                self._after_sampler_cycle()
            parts.append(generate_latest(_Families(group)))
        body = b"".join(parts)
        self._body = body
        return body

    def _app(self, environ: dict[str, Any], start_response: Any) -> list[bytes]:
        from prometheus_client import CONTENT_TYPE_LATEST

        if environ.get("PATH_INFO", "/") not in ("/", "/metrics"):
            start_response("404 Not Found", [("Content-Type", "text/plain")])
            return [b"not found; the metrics are at /metrics\n"]
        body = self._body
        start_response("200 OK", [("Content-Type", CONTENT_TYPE_LATEST), ("Content-Length", str(len(body)))])
        return [body]

    def close(self) -> None:
        """Final drain and text file, then stop serving and free the recorders (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        try:
            if self.registry is not None:
                self.render()
                if self.cfg.textfile is not None:
                    self.write_textfile()
        except Exception as err:  # noqa: BLE001 - the run's own results stand
            log.error("metrics_failed", error=f"{type(err).__name__}: {err}", stage="stop")
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            if self._server_thread is not None:
                self._server_thread.join(timeout=2.0)
        self._detach()
        for task in self.tasks:
            task.rec.close()

    def _detach(self) -> None:
        if self.runner.process is None:
            self.runner.loop.recorder = None
        self.job.estimator.stats.recorder = None
        if self.job.gain_task is not None:
            self.job.gain_task.stats.recorder = None

    def write_textfile(self) -> None:
        """The last rendering for node_exporter: written to a temporary file, then renamed over it."""
        path = self.cfg.textfile
        assert path is not None
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "wb") as f:
            f.write(self._body)
        os.replace(tmp, path)  # node_exporter never reads a half-written file

    def drain(self) -> None:
        with self._lock:
            for task in self.tasks:
                task.drain()

    # -- the collector ---------------------------------------------------------------
    def collect(self) -> Iterator[Any]:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

        self.drain()
        base = [self.machine, self.job_label]
        lab = ["machine", "job"]
        job = self.job

        def family(kind: Any, name: str, doc: str, extra: tuple[str, ...] = (), unit: str = "") -> Any:
            return kind(name, doc, labels=lab + list(extra), unit=unit)

        hists = {
            "execution": family(
                HistogramMetricFamily, "arsc_task_execution_seconds", "Execution time of each task cycle", ("task",)
            ),
            "period": family(
                HistogramMetricFamily,
                "arsc_task_period_seconds",
                "Measured interval between two starts of a task's cycle",
                ("task",),
            ),
        }
        late = family(
            HistogramMetricFamily,
            "arsc_sampler_wake_lateness_seconds",
            "How late the sampler woke after its absolute deadline",
        )
        overruns = family(
            CounterMetricFamily, "arsc_overruns", "Task overruns (the sampler: skipped periods)", ("task",)
        )
        dropped = family(
            CounterMetricFamily,
            "arsc_task_records_dropped",
            "Task cycles the exporter read too late to aggregate",
            ("task",),
        )
        with self._lock:
            for t in self.tasks:
                for key, h in (("execution", t.exec), ("period", t.period)):
                    hists[key].add_metric(base + [t.name], h.buckets(), h.sum)
                dropped.add_metric(base + [t.name], float(t.reader.dropped))
                if t.name == "sampler":
                    late.add_metric(base, t.late.buckets(), t.late.sum)
                    overruns.add_metric(base + ["sampler"], float(t.skipped))
        yield from hists.values()
        yield late
        yield dropped
        overruns.add_metric(base + ["estimator"], float(job.estimator.stats.overruns))
        if job.gain_task is not None:
            overruns.add_metric(base + ["gain"], float(job.gain_task.stats.overruns))
        yield overruns

        def counter(name: str, doc: str, value: float) -> Any:
            c = family(CounterMetricFamily, name, doc)
            c.add_metric(base, float(value))
            return c

        yield counter(
            "arsc_late_commands", "Control boundaries that held the previous command", job.sampler.late_commands
        )
        yield counter(
            "arsc_gain_rejections", "Gain updates refused by the acceptance policy", job.estimator.gain_rejected
        )
        yield counter("arsc_control_steps", "Control steps of the input task", len(job.rows))
        cpu = family(CounterMetricFamily, "arsc_metrics_cpu_seconds", "CPU time of the metrics themselves", ("part",))
        for part, seconds in self.cpu_s.items():
            cpu.add_metric(base + [part], seconds)
        yield cpu
        faults = family(CounterMetricFamily, "arsc_faults", "Faults of this run (feed hold)", ("reason",))
        reason = job.fault_fields.get("reason") if job.fault_fields else None
        if reason is not None:
            faults.add_metric(base + [str(reason)], 1.0)
        yield faults
        reactions = family(CounterMetricFamily, "arsc_reactions", "Overload reactions fired", ("kind",))
        for kind, n in sorted(self.provider.reaction_counts().items()):
            reactions.add_metric(base + [str(kind)], float(n))
        yield reactions
        backend = family(CounterMetricFamily, "arsc_backend_counter", "The backend's own counters", ("counter",))
        stats = job.backend.stats()
        if not stats and self.runner.process is not None:
            stats = self.tasks[0].rec.counters()  # published by the sampler process at each boundary
        for key, value in sorted(stats.items()):
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                backend.add_metric(base + [str(key)], float(value))
        yield backend
        yield from self._gauges(GaugeMetricFamily, family, base)

    def _gauges(self, gauge: Any, family: Any, base: list[str]) -> Iterator[Any]:
        job = self.job
        row = job.rows[-1] if job.rows else None

        def one(name: str, doc: str, value: float | None) -> Any:
            g = family(gauge, name, doc)
            if value is not None:
                g.add_metric(base, float(value))
            return g

        cfg = job.cfg
        scale = None
        if row is not None and row.u == row.u:
            scale = row.u * cfg.actuator.feed_per_volt_mm_min / cfg.limits.feed_max_mm_min
        yield one(
            "arsc_force_newtons",
            "The regulated output (peak force) of the last control step",
            row.output if row is not None else None,
        )
        yield one(
            "arsc_setpoint_newtons",
            "The set point of the last control step",
            row.reference if row is not None else None,
        )
        yield one(
            "arsc_feed_mm_per_minute",
            "The measured feed of the last control step",
            row.feed_mm_min if row is not None else None,
        )
        yield one(
            "arsc_command_volts", "The drive command of the last control step", row.u if row is not None else None
        )
        yield one("arsc_feed_scale_ratio", "The commanded feed over limits.feed_max_mm_min", scale)
        state = family(gauge, "arsc_state", "Lifecycle state (1 for the present one)", ("state",))
        for s in State:
            state.add_metric(base + [s.value], 1.0 if job.lifecycle.state is s else 0.0)
        yield state
        mode = family(gauge, "arsc_mode", "Control mode of the last step (1 for the present one)", ("mode",))
        for m in Mode:
            mode.add_metric(base + [m.value], 1.0 if row is not None and row.mode == m.value else 0.0)
        yield mode
        p = self.provider
        yield one("arsc_tool_number", "The tool in the spindle", p.tool())
        yield one(
            "arsc_process_gain_newtons_per_mm_per_minute",
            "On-line estimate of the process gain (force per feed)",
            p.process_gain(),
        )
        yield one("arsc_wear_ratio", "Wear fraction of the tool (1 = its wear limit)", p.wear_fraction())
        info = family(
            gauge, "arsc_run_info", "The run's backend, law and sampler mode", ("backend", "law", "sampler_mode")
        )
        info.add_metric(base + [cfg.backend.name, job.law_kind, self.runner.mode], 1.0)
        yield info


class _Families:
    """A collector of given families (what ``generate_latest`` renders)."""

    def __init__(self, families: list[Any]) -> None:
        self.families = families

    def collect(self) -> list[Any]:
        return self.families


def _groups(families: list[Any], max_samples: int = 40) -> Iterator[list[Any]]:
    """Consecutive families, about ``max_samples`` samples a group (a few hundred µs to render)."""
    group: list[Any] = []
    size = 0
    for fam in families:
        if group and size + len(fam.samples) > max_samples:
            yield group
            group, size = [], 0
        group.append(fam)
        size += len(fam.samples)
    if group:
        yield group


def _serve(
    address: str, port: int, app: Any, *, on_start: Any = None, before_request: Any = None, on_request: Any = None
) -> tuple[Any, threading.Thread]:
    """A WSGI server for ``app`` on ``address:port``: one request at a time, in a daemon thread.

    ``before_request`` is called before a request is read and answered (to start right after
    a sampler cycle); ``on_request`` receives the CPU time each request took to answer.
    """
    from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

    class Quiet(WSGIRequestHandler):
        timeout = 5.0  # a stalled client cannot hold the endpoint

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
            pass

    class Server(WSGIServer):
        address_family = socket.AF_INET6 if ":" in address else socket.AF_INET

        def process_request(self, request: Any, client_address: Any) -> None:
            if before_request is not None:
                before_request()
            cpu0 = time.thread_time()
            try:
                super().process_request(request, client_address)
            finally:
                if on_request is not None:
                    on_request(time.thread_time() - cpu0)

    server = make_server(address, port, app, server_class=Server, handler_class=Quiet)

    def serve() -> None:
        if on_start is not None:
            on_start()
        server.serve_forever()

    thread = threading.Thread(target=serve, name="arsc-metrics-http", daemon=True)
    thread.start()
    return server, thread


def start_metrics(job: Any, runner: Any, *, provider: ShopProvider | None = None) -> MetricsExporter | None:
    """Start the metrics of ``runner`` when ``metrics.enabled``; None otherwise."""
    cfg = job.cfg.metrics
    if not cfg.enabled:
        return None
    exporter = MetricsExporter(cfg, job, runner, provider=provider)
    try:
        exporter.start()
    except BaseException:
        exporter.close()
        raise
    return exporter
