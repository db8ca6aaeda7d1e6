"""Shared fixtures: an isolated teacher cache and one finished pendulum run reused by tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# A small but real budget: the suite exercises every code path, reproductions use the defaults.
# The pendulum's expert makes 10 rollouts a task in well under a second; the shipped 40 are for
# the boards, and would make every plumbing run 4x longer.
SMALL_ROLLOUTS = 10
SMALL_DATA = [f"teacher.trajectories_per_condition={SMALL_ROLLOUTS}"]
SMALL = ["epochs=5", "protocol.eval_limit=8", *SMALL_DATA]
SEQ = "pendulum@0,pendulum@1"


def aware(method: str) -> bool:
    """Whether a method must be handed the task identity (``--task-aware``, PackNet)."""
    from clbench.registry import METHODS

    return bool(METHODS.get(method).needs_task_identity)


@pytest.fixture(scope="session", autouse=True)
def isolated_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cache = Path(os.environ.get("CLBENCH_TEST_CACHE") or tmp_path_factory.mktemp("cache"))
    os.environ["CLBENCH_CACHE"] = str(cache)
    return cache


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory: pytest.TempPathFactory):
    from clbench.protocol import run

    out = tmp_path_factory.mktemp("runs")
    return run("finetune", SEQ, seed=0, out=out, overrides=SMALL)
