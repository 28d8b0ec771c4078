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
TOOLS = CONFIGS / "tools" / "table.yaml"


def tool_table(**edits: dict[str, Any]) -> dict[str, Any]:
    """configs/tools/table.yaml with per-tool edits: ``tool_table(**{"1": {"overload": {...}}})``."""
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
    job["shop"]["tools_file"] = "tools.yaml"
    (tmp / "tools.yaml").write_text(yaml.safe_dump(table if table is not None else tool_table()))
    path = tmp / "job.yaml"
    path.write_text(yaml.safe_dump(job, sort_keys=False))
    return path


def run(path: Path, *overrides: str, name: str = "run", record: bool = True) -> tuple[Job, dict[str, Any]]:
    cfg, raw = load_job(path, list(overrides))
    out = Path(cfg.record.dir) / name if record else None
    job = Job(cfg, raw, out)
    return job, job.run_virtual()


def wear_series(
    tmp: Path, *, jobs: int, seed: int, wear_per_m: float, depth_mm: float = 0.5, tool: dict[str, Any] | None = None
) -> list[dict[str, Any]]:
    """``jobs`` jobs in a row with tool 1 on the bench with the wear model, its cut length carried.

    Returns per job: the shop summary, the bench's true coefficient over the job's wear periods
    (start, median, end) and the tool's cut length at its end (from the bench, for the comparison).
    """
    table = tool_table(**{"1": tool or {}})
    path = write_job(
        tmp,
        table,
        shop={"tool_changes": [], "engagement_mm": depth_mm},
        backend={
            "name": "sim",
            "sim": {
                "depth_profile": [[0.0, depth_mm], [1000.0, depth_mm]],
                "noise_pct": 1.0,
                "seed": seed,
                "cutting": {"coefficient": 0.25, "wear_per_m": wear_per_m},
            },
        },
    )
    cut_mm = 0.0
    out = []
    for i in range(jobs):
        job, s = run(
            path,
            f"backend.sim.cutting.initial_cut_length_mm={cut_mm}",
            f"backend.sim.seed={seed * 100 + i}",
            name=f"job{i:02d}",
        )
        true = [r.extra["coefficient_true"] for r in job.rows if r.mode == "AUTO" and "coefficient_true" in r.extra]
        start = job.backend.plant.coefficient_at(cut_mm)
        cut_mm = job.backend.plant.cut_length_mm
        out.append(
            {
                "summary": s,
                "true_start": start,
                "true_end": job.backend.plant.cut_coefficient,
                "true_median": float(sorted(true)[len(true) // 2]) if true else float("nan"),
                "cut_length_mm": cut_mm,
            }
        )
    return out


#: The bench of the two-model job: tool 1 cuts 0.5 mm, the path leaves the cut for the tool
#: change at x = 500 mm, and tool 2 cuts 1.0 mm from x = 530 mm: twice the process gain (the
#: force is the cutting coefficient × the depth × the feed), as a tool twice as hard to push.
TWO_MODEL_DEPTHS = [[0.0, 0.5], [470.0, 0.5], [470.01, 0.0], [530.0, 0.0], [530.01, 1.0], [1000.0, 1.0]]


def learn_tool_models(tmp: Path, coefficients: tuple[float, ...] = (0.25, 0.5)) -> tuple[list[Path], dict[str, Any]]:
    """One ``arsc-rt learn --out`` fragment per tool, each learned on the bench with its cutting
    coefficient (at the job's 0.5 mm), and the ``design --auto`` control section for the first."""
    from arsc_rt.commission import auto_job
    from arsc_rt.runtime.learn import run_learning, write_snippet

    paths = []
    for i, k in enumerate(coefficients):
        over = [f"backend.sim.cutting.coefficient={k}"]
        cfg, _ = load_job(JOB, over)
        path = tmp / f"tool{i + 1}.model.yaml"
        write_snippet(run_learning(cfg), cfg, path)
        paths.append(path)
    _, text = auto_job(JOB, [f"backend.sim.cutting.coefficient={coefficients[0]}"], model_fragment=paths[0])
    return paths, yaml.safe_load(text)["control"]


def two_model_job(tmp: Path, models: list[Path], control: dict[str, Any], *, seed: int, tool2_model: bool) -> Path:
    """The tools job with the learned models: tool 1's always, tool 2's if ``tool2_model``."""
    t2: dict[str, Any] = {"setpoint_n": 150.0, "feed_min_mm_min": 200.0, "feed_max_mm_min": 6000.0}
    if tool2_model:
        t2["learned_model"] = str(models[1])
    t1 = {"setpoint_n": 150.0, "feed_min_mm_min": 200.0, "learned_model": str(models[0])}
    path = write_job(
        tmp,
        tool_table(**{"1": t1, "2": t2}),
        backend={"name": "sim", "sim": {"depth_profile": TWO_MODEL_DEPTHS, "seed": seed, "noise_pct": 1.0}},
    )
    job = yaml.safe_load(path.read_text())
    job["control"] = control  # the design for tool 1's model replaces the hand-placed one
    path.write_text(yaml.safe_dump(job, sort_keys=False))
    return path
