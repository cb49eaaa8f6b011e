"""Fixtures shared by the evaluation tests."""

from __future__ import annotations

import pytest

from planner import agents
from tests.client.results.eval_fixtures import TEST_AGENTS


@pytest.fixture
def test_agents(monkeypatch: pytest.MonkeyPatch) -> None:
    for name, target in TEST_AGENTS.items():
        monkeypatch.setitem(agents.REGISTRY, name, target)
