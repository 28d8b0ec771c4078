"""Job configuration: strict schema, bounded YAML loading, ``--set`` overrides, start-up checks."""

from arsc_rt.config.loader import apply_overrides, load_job, read_yaml, validate
from arsc_rt.config.preflight import load_checked, preflight, run_dir
from arsc_rt.config.safety import SAFETY_VALUES, safety_changes
from arsc_rt.config.schema import JobConfig

__all__ = [
    "SAFETY_VALUES",
    "JobConfig",
    "apply_overrides",
    "load_checked",
    "load_job",
    "preflight",
    "read_yaml",
    "run_dir",
    "safety_changes",
    "validate",
]
