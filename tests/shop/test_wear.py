"""Wear tracking on the bench with the tool-wear model: a series of jobs with the same tool."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from tests.shop.helpers import wear_series

JOBS = 7
WEAR_PER_M = 0.12  # the coefficient rises 12 % of the fresh tool's per metre: 1.5x after ~4.2 m
LIMIT, WARNING, REF = 1.5, 1.3, 0.25


def first_job(series, predicate) -> int | None:
    return next((i for i, j in enumerate(series) if predicate(j)), None)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_history_follows_the_true_coefficient_and_wear_limit_fires_within_one_job(tmp_path: Path, seed: int):
    series = wear_series(
        tmp_path,
        jobs=JOBS,
        seed=seed,
        wear_per_m=WEAR_PER_M,
        tool={"wear": {"reference_coefficient": REF, "warning": WARNING, "limit": LIMIT}},
    )
    for j in series:
        tool = j["summary"]["shop"]["tools"][0]
        assert tool["coefficient_samples"] > 100
        # Each job's estimate within 10 % of the bench's true coefficient over the same periods.
        assert abs(tool["coefficient"] - j["true_median"]) <= 0.10 * j["true_median"], (tool["coefficient"], j)
    estimates = [j["summary"]["shop"]["tools"][0]["coefficient"] for j in series]
    assert all(b > a for a, b in zip(estimates, estimates[1:])), estimates  # the trend rises job by job
    # The true crossing: the first job at whose end the tool is over the limit.
    true_limit = first_job(series, lambda j: j["true_end"] >= LIMIT * REF)
    true_warning = first_job(series, lambda j: j["true_end"] >= WARNING * REF)
    fired_limit = first_job(series, lambda j: "wear_limit" in {e["event"] for e in j["summary"]["shop"]["events"]})
    fired_warning = first_job(series, lambda j: "wear_warning" in {e["event"] for e in j["summary"]["shop"]["events"]})
    assert true_limit is not None and true_limit < JOBS - 1, "the series must cross the limit inside it"
    assert fired_limit is not None and abs(fired_limit - true_limit) <= 1, (fired_limit, true_limit)
    assert fired_warning is not None and abs(fired_warning - true_warning) <= 1
    assert fired_warning <= fired_limit
    # No event at all before the tool is worn to its warning.
    assert all(not j["summary"]["shop"]["events"] for j in series[: max(true_warning - 1, 0)])
    # The history database holds one row per job, in order, with the estimate and its spread.
    with sqlite3.connect(tmp_path / "runs" / "history.sqlite") as db:
        rows = db.execute(
            "SELECT tool, coefficient, coefficient_std, coefficient_samples FROM tool_runs ORDER BY job_id"
        ).fetchall()
    assert [r[0] for r in rows] == [1] * JOBS
    assert [r[1] for r in rows] == pytest.approx(estimates)
    assert all(r[2] is not None and r[2] > 0 and r[3] > 100 for r in rows)


def test_without_wear_the_estimate_stays_and_nothing_fires(tmp_path: Path):
    series = wear_series(tmp_path, jobs=2, seed=4, wear_per_m=0.0, tool={"wear": {"reference_coefficient": REF}})
    for j in series:
        tool = j["summary"]["shop"]["tools"][0]
        assert abs(tool["wear_fraction"] - 1.0) < 0.05
        assert not [e for e in j["summary"]["shop"]["events"] if e["event"].startswith("wear_")]


def test_the_teach_in_reference_is_the_first_job_of_the_tool(tmp_path: Path):
    series = wear_series(
        tmp_path, jobs=3, seed=5, wear_per_m=WEAR_PER_M, tool={"wear": {"reference_coefficient": None}}
    )
    first = series[0]["summary"]["shop"]["tools"][0]
    assert first["reference_coefficient"] is None
    for j in series[1:]:
        tool = j["summary"]["shop"]["tools"][0]
        assert tool["reference_coefficient"] == pytest.approx(first["coefficient"])
        assert tool["wear_fraction"] == pytest.approx(tool["coefficient"] / first["coefficient"])
