"""Which safety values two configs disagree on: a reload applies them all at once or is refused."""

from __future__ import annotations

from typing import Any

from arsc_rt.config.schema import JobConfig

#: The safety values, as dotted keys. ``safe_command_v`` is the derived feed-hold command
#: (:attr:`JobConfig.safe_command_v`); ``backend.value_range`` is the selected backend's.
SAFETY_VALUES: tuple[str, ...] = (
    *(f"safety.{name}" for name in JobConfig.model_fields["safety"].annotation.model_fields),  # type: ignore[union-attr]
    "actuator.min_v",
    "actuator.max_v",
    "actuator.rate_v_per_s",
    "actuator.feed_per_volt_mm_min",
    "limits.feed_min_mm_min",
    "limits.feed_max_mm_min",
    "limits.feed_max_tolerance_pct",
    "safe_command_v",
    "backend.value_range",
)


def _value(cfg: JobConfig, key: str) -> Any:
    if key == "safe_command_v":
        return cfg.safe_command_v
    if key == "backend.value_range":
        section = getattr(cfg.backend, cfg.backend.name, None)
        return tuple(getattr(section, "value_range", ())) or None
    node: Any = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return node


def safety_changes(old: JobConfig, new: JobConfig) -> list[str]:
    """The dotted names of the safety values that differ between ``old`` and ``new`` (in SAFETY_VALUES order)."""
    return [key for key in SAFETY_VALUES if _value(old, key) != _value(new, key)]
