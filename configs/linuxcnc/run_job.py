#!/usr/bin/python3
"""A headless LinuxCNC DISPLAY program: home, run one G-code program, exit.

LinuxCNC starts it as ``run_job.py -ini INIFILE`` (``[DISPLAY] DISPLAY``) and shuts down
when it exits; its exit status becomes LinuxCNC's. It uses LinuxCNC's ``linuxcnc`` Python
module, so it runs under the Python that module was built for (Debian's ``/usr/bin/python3``).

``[DISPLAY]`` keys it reads:

- ``PROGRAM``: the G-code file (relative to the INI's folder);
- ``TRACE``: if set, ``halsampler -t`` runs for the program's whole length and writes the
  servo-rate trace of ``trace.hal``'s sampler there (one line per servo period);
- ``RESULT``: if set, a JSON file with the program's wall time (``machining_s``), its end
  (``idle``/``error``/``timeout``/``daemon_gone``) and LinuxCNC's error messages;
- ``TIMEOUT_S``: give up after this many seconds (abort, exit 1);
- ``STOP_WHEN_GONE``: a HAL component name; when it leaves HAL (a learning cut that
  finished), abort the program and exit 0;
- ``HOLD_PIN``, ``HOLD_S``: a bit pin that must stay true once it was (the fallback's select:
  the daemon is alive and active); if it is false for ``HOLD_S`` s, abort and exit 1 (``held``).
"""

import json
import os
import subprocess
import sys
import time

import linuxcnc

import hal  # LinuxCNC's own hal module: this program runs under Debian's python3, not arsc-rt's venv


def main() -> int:
    ini_path = sys.argv[sys.argv.index("-ini") + 1]
    ini = linuxcnc.ini(ini_path)
    folder = os.path.dirname(os.path.abspath(ini_path))

    def get(key, default=""):
        value = ini.find("DISPLAY", key)
        return default if value is None or value.strip() == "" else value.strip()

    program = os.path.join(folder, get("PROGRAM", "job.ngc"))
    trace, result_path = get("TRACE"), get("RESULT")
    timeout_s = float(get("TIMEOUT_S", "300"))
    stop_when_gone = get("STOP_WHEN_GONE")
    hold_pin, hold_s = get("HOLD_PIN"), float(get("HOLD_S", "0.5"))
    s, c, e = linuxcnc.stat(), linuxcnc.command(), linuxcnc.error_channel()
    if stop_when_gone or hold_pin:
        # hal.component_exists needs a component of this process.
        me = hal.component("run_job")
        me.ready()
    errors = []
    sampler = None
    if trace:
        sampler = subprocess.Popen(["halsampler", "-t"], stdout=open(trace, "w"))

    def drain_errors():
        while True:
            err = e.poll()
            if not err:
                return
            errors.append(str(err[1]))

    def wait(cond, limit_s):
        end = time.monotonic() + limit_s
        while time.monotonic() < end:
            s.poll()
            if cond():
                return True
            time.sleep(0.005)
        return False

    end = "error"
    t_start = t_end = None
    try:
        c.state(linuxcnc.STATE_ESTOP_RESET)
        c.state(linuxcnc.STATE_ON)
        if not wait(lambda: s.task_state == linuxcnc.STATE_ON, 10):
            raise RuntimeError("machine did not turn on")
        c.mode(linuxcnc.MODE_MANUAL)
        c.wait_complete()
        c.teleop_enable(0)
        c.home(-1)
        if not wait(lambda: all(s.homed[i] for i in range(s.joints)), 10):
            raise RuntimeError("joints did not home")
        c.mode(linuxcnc.MODE_AUTO)
        c.wait_complete()
        c.program_open(program)
        c.wait_complete()
        t_start = time.monotonic()
        c.auto(linuxcnc.AUTO_RUN, 0)
        wait(lambda: s.interp_state != linuxcnc.INTERP_IDLE, 5)
        end = "timeout"
        deadline = t_start + timeout_s
        was_on, off_since = False, None
        while time.monotonic() < deadline:
            s.poll()
            drain_errors()
            if s.interp_state == linuxcnc.INTERP_IDLE:
                end = "idle"
                break
            if stop_when_gone and not hal.component_exists(stop_when_gone):
                c.abort()
                end = "daemon_gone"
                break
            if hold_pin:
                on = bool(hal.get_value(hold_pin))
                now = time.monotonic()
                was_on = was_on or on
                off_since = None if on or not was_on else (off_since or now)
                if off_since is not None and now - off_since >= hold_s:
                    c.abort()
                    end = "held"
                    break
            time.sleep(0.005)
        t_end = time.monotonic()
        if end == "timeout":
            c.abort()
    except Exception as err:  # reported in RESULT and the exit status, never a traceback
        errors.append(f"{type(err).__name__}: {err}")
    finally:
        drain_errors()
        if sampler is not None:
            time.sleep(0.05)  # the trace's last samples
            sampler.terminate()
            sampler.wait()
    if result_path:
        out = {
            "end": end,
            "errors": errors,
            "machining_s": (t_end - t_start) if t_start is not None and t_end is not None else None,
        }
        tmp = result_path + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(out, fh)
        os.replace(tmp, result_path)
    for msg in errors:
        print(f"run_job: {msg}", file=sys.stderr)
    return 0 if end in ("idle", "daemon_gone") else 1


if __name__ == "__main__":
    sys.exit(main())
