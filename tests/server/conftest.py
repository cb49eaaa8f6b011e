"""Fixtures of the PlannerCore tests: a small MDP file and a real spawn worker pool, per test module."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from server.pool import WorkerPool
from tests.server.fake_agents import AGENTS
from tests.server.helpers import boolean_mdp


@pytest.fixture(scope="module")
def mdp_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("core") / "small.npz"
    boolean_mdp(seed=1, n=5, n_actions=4, horizon=10).save(path)
    return path


@pytest.fixture(scope="module")
def pool() -> Iterator[WorkerPool]:
    workers = WorkerPool(2, AGENTS)
    yield workers
    workers.stop(timeout=5.0)
