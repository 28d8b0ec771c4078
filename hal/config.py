"""The shared vocabulary of config sections: strict pydantic models and physical types.

The job schema (:mod:`arsc_rt.config.schema`) and every backend's own config model are
built from these, so a backend section is validated with the same rules (unknown keys
refused, strict types, finite numbers) wherever it is defined.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True, strict=True, allow_inf_nan=False)


PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]


def _list_as_tuple(value: Any) -> Any:
    """YAML has no tuples: a list stands for a fixed-length pair (still type-checked item by item)."""
    return tuple(value) if isinstance(value, list) else value


Pair = Annotated[tuple[float, float], BeforeValidator(_list_as_tuple)]


def _ordered(pair: tuple[float, float]) -> tuple[float, float]:
    if not pair[0] < pair[1]:
        raise ValueError(f"low {pair[0]} is not below high {pair[1]}")
    return pair


#: A physical range [low, high] with low < high.
Range = Annotated[Pair, AfterValidator(_ordered)]

#: The command that stops the feed, in volts: the drive's feed is
#: ``actuator.feed_per_volt_mm_min`` × command, so zero feed is a zero command. Feed hold
#: (every fault, activate, deactivate) writes exactly this.
FEED_STOP_V = 0.0
