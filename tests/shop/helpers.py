"""Shop tests: a bench job with a tool table written next to it (virtual clock)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml

from arsc_rt.config import load_job
from arsc_rt.runtime.engine import Job

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
JOB = CONFIGS / "tools_job.yaml"
TOOLS = CONFIGS / "tools.yaml"


def tool_table(**edits: dict[str, Any]) -> dict[str, Any]:
    """configs/tools.yaml with per-tool edits: ``tool_table(**{"1": {"overload": {...}}})``."""
    table = yaml.safe_load(TOOLS.read_text())
    for key, edit in edits.items():
        entry = table["tools"].setdefault(int(key), {})
        for k, v in edit.items():
            entry[k] = {**entry.get(k, {}), **v} if isinstance(v, dict) and isinstance(entry.get(k), dict) else v
    return table


def write_job(tmp: Path, table: dict[str, Any] | None = None, **sections: Any) -> Path:
    """configs/tools_job.yaml (sections replaced/merged) and its tool table, written into ``tmp``."""
    job = yaml.safe_load(JOB.read_text())
    for name, value in sections.items():
        if isinstance(value, dict) and isinstance(job.get(name), dict):
            merged = copy.deepcopy(job[name])
            merged.update(value)
            job[name] = merged
        else:
            job[name] = value
    job.setdefault("record", {})["dir"] = str(tmp / "runs")
    (tmp / "tools.yaml").write_text(yaml.safe_dump(table if table is not None else tool_table()))
    path = tmp / "job.yaml"
    path.write_text(yaml.safe_dump(job, sort_keys=False))
    return path


def run(path: Path, *overrides: str, name: str = "run", record: bool = True) -> tuple[Job, dict[str, Any]]:
    cfg, raw = load_job(path, list(overrides))
    out = Path(cfg.record.dir) / name if record else None
    job = Job(cfg, raw, out)
    return job, job.run_virtual()
