"""Simulated backends: the end-milling bench (``sim``) and the robot joint (``robot_sim``).

They are selected by the same config string as real hardware (see
:mod:`arsc_rt.backends`) and behave like a DAQ with its own sample clock: every ``read()``
advances the plant by exactly one sample period under the last command written, so a run
is deterministic for a given seed whatever the wall clock does (a virtual-clock run and a
real-time run see the same samples). They live with the simulator, not in ``hal``: the
hardware layer knows nothing of the plant models.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hal.base import Backend, HalConfigError, HalError, Sample


class _SimBackend(Backend):
    plant: Any
    config_key = "sim"

    @classmethod
    def config_model(cls) -> type[Any]:
        from arsc_rt.config.schema import SimSection

        return SimSection

    offline_configure = True
    config_hints = (("depth_profile", "[x_mm, depth_mm] points with x_mm strictly increasing and depth_mm >= 0"),)
    #: The plant model (``backend.sim.plant``) this backend simulates.
    plant_kind = ""

    @classmethod
    def check_job(cls, own: Mapping[str, Any], job: Mapping[str, Any]) -> None:
        if own.get("plant") != cls.plant_kind:
            name = job["backend"]["name"]
            raise HalConfigError(
                f"backend.sim.plant: got {own.get('plant')!r}; expected {cls.plant_kind!r} for backend {name!r}"
            )

    @classmethod
    def section_for_job(cls, own: Mapping[str, Any], job: Mapping[str, Any]) -> dict[str, Any]:
        """The plant's section plus what the simulation takes from the job (path, set point)."""
        setpoint = job["setpoint"]
        return {
            "sim": dict(own),
            "job": job["job"],
            "noise_ref_n": abs(setpoint["value"]) or 1.0,
            "plant_period_s": own["robot"]["period_s"],
            "amplitude_rad": setpoint["amplitude"],
            "frequency_hz": setpoint["frequency_hz"],
        }

    def _command(self) -> float:
        cmd = self.last_command
        return cmd[0] if cmd is not None else self.safe_command()[0]

    def _configure(self) -> None:
        self.plant = self._make_plant()

    def _write(self, command: tuple[float, ...]) -> None:
        return None  # the held command is read back through last_command

    def _close(self) -> None:
        return None

    def _make_plant(self) -> Any:
        raise HalConfigError("a simulated backend must define its plant")

    def _check_link(self) -> None:
        if self.plant.faults.disconnected(self.plant.t_s):
            raise HalError(f"simulated link lost at t={self.plant.t_s:.4f} s (fault injection)")

    def finished(self) -> bool:
        return bool(self.plant.finished())


class SimBench(_SimBackend):
    """Servo feed drive + cutting process + dynamometer + linear encoder."""

    channels = ("force_n", "position_mm")
    n_commands = 1
    plant_kind = "cutting"

    def _make_plant(self) -> Any:
        from arsc_rt.sim.cutting import CuttingBench

        try:
            return CuttingBench(
                self.section["sim"],
                self.section["job"],
                sample_period_s=self.sample_period_s,
                noise_ref_n=float(self.section.get("noise_ref_n", 150.0)),
            )
        except KeyError as err:
            raise HalConfigError(f"backend.sim: missing key {err.args[0]!r}") from None

    def _read(self) -> Sample:
        self._check_link()
        t, force, pos = self.plant.step(self._command())
        return Sample(t, self.plant.k, (force, pos))

    def truth(self) -> dict[str, float]:
        p = self.plant
        return {
            "depth_mm": p.depth_mm,
            "feed_true_mm_min": p.feed_mm_min,
            "force_true_n": p.force_n,
            "coefficient_true": p.cut_coefficient,
            "cut_length_mm": p.cut_length_mm,
        }


class RobotSim(_SimBackend):
    """The single-joint robot arm of 001 §5."""

    channels = ("angle_rad",)
    n_commands = 1
    plant_kind = "robot"

    def _make_plant(self) -> Any:
        from arsc_rt.sim.robot import RobotArm

        s: Mapping[str, Any] = self.section
        try:
            return RobotArm(
                s["sim"],
                sample_period_s=self.sample_period_s,
                plant_period_s=float(s["plant_period_s"]),
                amplitude_rad=float(s["amplitude_rad"]),
                frequency_hz=float(s["frequency_hz"]),
            )
        except KeyError as err:
            raise HalConfigError(f"backend.sim: missing key {err.args[0]!r}") from None

    def _read(self) -> Sample:
        self._check_link()
        t, angle = self.plant.step(self._command())
        return Sample(t, self.plant.k, (angle,))

    def truth(self) -> dict[str, float]:
        return {"angle_true_rad": self.plant.theta}
