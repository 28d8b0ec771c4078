#!/usr/bin/env python3
"""A simulated cutting-force sensor as a LinuxCNC userspace HAL component (``forcesim``).

It stands in for a dynamometer on a machine with no spindle, so a real LinuxCNC can close
the loop with arsc-rt. It is the simulated bench's cutting process (``arsc_rt.sim.cutting``),
driven by the machine instead of the bench's servo model:

- pins ``forcesim.feed`` (in, machine units/s: ``motion.current-vel``), ``forcesim.position``
  (in, the X position that the depth of cut follows), ``forcesim.force`` (out, N),
  ``forcesim.depth`` (out, mm);
- every ``PERIOD_S`` (1 ms): ``Tf dF/dt + F = Kc δ(x) v``, the same first-order lag as the
  bench, discretized exactly over the measured time step; the signal is F shaped by the
  tooth passes of an end mill (``FLUTES``, ``SPINDLE_RPM``, ``ENGAGEMENT``) plus seeded
  Gaussian noise, as the bench's dynamometer.

Its parameters are the ``[ARSC_SIM]`` section of the INI file that LinuxCNC names in
``$INI_FILE_NAME``. ``SPIKE_AT_X`` injects a fault: from that X on the force reads
``SPIKE_N`` for ``SPIKE_S`` seconds (a hard-limit test).

LinuxCNC's Python HAL module is ``hal.py`` over the ``_hal`` extension; arsc-rt has its own
top-level package ``hal``, so this program loads the extension by path (see
``hal.linuxcnc.linuxcnc_hal``).
"""

from __future__ import annotations

import configparser
import math
import os
import signal
import sys
import time


def _ini_section(path: str, name: str) -> dict[str, str]:
    # LinuxCNC INI files may repeat keys (HALFILE) and use '#' comments; take the last value.
    parser = configparser.ConfigParser(
        strict=False, interpolation=None, inline_comment_prefixes=None, comment_prefixes=("#", ";")
    )
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    with open(path, encoding="utf-8") as fh:
        parser.read_file(fh)
    return dict(parser[name]) if parser.has_section(name) else {}


def main() -> int:
    from arsc_rt.sim.cutting import DepthProfile, NoiseStream
    from hal.linuxcnc import linuxcnc_hal

    ini = os.environ.get("INI_FILE_NAME", "")
    cfg = _ini_section(ini, "ARSC_SIM") if ini else {}

    def num(key: str, default: float) -> float:
        raw = cfg.get(key, "").strip()
        return float(raw) if raw else default

    points = [tuple(float(v) for v in p.split(",")) for p in cfg.get("DEPTH_PROFILE", "0,0.2 500,1.0 1000,0.2").split()]
    depth = DepthProfile(points)
    coefficient = num("COEFFICIENT", 0.25)
    tau = num("TIME_CONSTANT_S", 0.2)
    flutes = int(num("FLUTES", 4))
    tooth_hz = num("SPINDLE_RPM", 300.0) / 60.0 * flutes
    engagement = num("ENGAGEMENT", 0.5)
    sigma = num("NOISE_PCT", 1.0) / 100.0 * num("NOISE_REF_N", 150.0)
    noise = NoiseStream(int(num("SEED", 1)))
    spike_at = num("SPIKE_AT_X", math.nan)
    spike_n, spike_s = num("SPIKE_N", 0.0), num("SPIKE_S", 0.05)
    period = num("PERIOD_S", 0.001)

    hal = linuxcnc_hal()
    comp = hal.component("forcesim")
    comp.newpin("feed", hal.HAL_FLOAT, hal.HAL_IN)
    comp.newpin("position", hal.HAL_FLOAT, hal.HAL_IN)
    comp.newpin("force", hal.HAL_FLOAT, hal.HAL_OUT)
    comp.newpin("depth", hal.HAL_FLOAT, hal.HAL_OUT)
    comp.ready()
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    # A DAQ's HAL component is realtime: a sensor that stalls for 8 samples reads as frozen
    # (stale_sensor). Above arsc-rt's sampler (85), below LinuxCNC's servo thread (90).
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(88))
    except (OSError, AttributeError):
        pass  # without the privilege the sensor runs at normal priority
    F = 0.0
    t0 = last = time.monotonic()
    deadline = t0
    spike_end = math.nan
    while not stop:
        deadline += period
        pause = deadline - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        else:
            deadline = time.monotonic()  # late: no burst to catch up
        now = time.monotonic()
        dt, last = now - last, now
        v = abs(comp["feed"]) * 60.0  # mm/min
        x = comp["position"]
        d = depth(x)
        a = math.exp(-dt / tau)
        F = a * F + (1.0 - a) * coefficient * d * v
        teeth = (now - t0) * tooth_hz
        psi = teeth - int(teeth)
        shape = math.sin(math.pi * psi / engagement) if psi < engagement else 0.0
        sig = F * shape + (sigma * noise.next() if sigma else 0.0)
        if spike_at == spike_at and x >= spike_at and spike_end != spike_end:
            spike_end = now + spike_s
        if spike_end == spike_end and now < spike_end:
            sig = spike_n
        comp["force"] = sig
        comp["depth"] = d
    comp["force"] = 0.0  # a sensor that leaves HAL reads 0, not its last value
    comp.exit()
    return 0


if __name__ == "__main__":
    sys.exit(main())
