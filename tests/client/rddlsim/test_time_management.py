"""Time management in competition play: on a short session of ``ippc host`` whose clock only the agent moves (by
the whole budget it was given, and then some), the per-step budgets never add up past the server's time-left, so
every round is played in full; with an agent's schedule, each decision gets its weight's share of the time left."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from client.rddlsim.bridge import Player, SessionInfo, play_session
from client.rddlsim.players import SAFETY_FRACTION, SAFETY_SECONDS, _Budget, local_player
from planner.agents import REGISTRY, Agent, Diagnostics
from planner.agents.schedule import capped_weights, linear_weights
from planner.rddl import catalog
from tests.client.rddlsim.hosting import ManualClock, running_host

SYSADMIN = "sysadmin_inst_mdp__1"
ROUNDS = 3
HORIZON = 40
OVERRUN = 1.04          # each decision takes 4% more than its budget (the search's trial in flight)


class SpendingAgent(Agent):
    """Plays noop after spending ``OVERRUN`` times its budget (the deadline less now) on the server's clock."""

    name = "spender"
    clock: ManualClock | None = None
    budgets: list[float] = []
    weights: np.ndarray | None = None           # what schedule_weights reports (None: even)

    def schedule_weights(self) -> np.ndarray | None:
        return self.weights

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        assert deadline is not None and self.clock is not None
        budget = deadline - time.monotonic()
        self.budgets.append(budget)
        self.clock.advance(OVERRUN * max(0.0, budget))
        return Diagnostics(action=0)


@pytest.mark.parametrize(("time_limit", "scheduled"), [(30.0, False), (12.0, False), (30.0, True), (12.0, True)])
def test_the_budgets_never_plan_past_the_servers_time_left(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                           time_limit: float, scheduled: bool) -> None:
    monkeypatch.setitem(REGISTRY, "spender", f"{__name__}:SpendingAgent")
    clock = ManualClock()
    monkeypatch.setattr(SpendingAgent, "clock", clock)
    monkeypatch.setattr(SpendingAgent, "budgets", [])
    weights = capped_weights(linear_weights(HORIZON), 1.6) if scheduled else np.ones(HORIZON)
    monkeypatch.setattr(SpendingAgent, "weights", weights if scheduled else None)
    monkeypatch.setattr(time, "monotonic", clock)     # the agent's deadlines on the server's clock: exact budgets
    mdp = catalog.load(SYSADMIN)
    seen: list[tuple[int, float | None]] = []

    def make_player(info: SessionInfo) -> Player:
        player = local_player(mdp, "spender")
        decide = player.decide

        def recorded(state: dict[str, bool | str], steps_left: int, time_left: float | None) -> dict[str, bool]:
            seen.append((steps_left, time_left))
            return decide(state, steps_left, time_left)

        player.decide = recorded
        return player

    with running_host(tmp_path / "h.sqlite", [SYSADMIN], rounds=ROUNDS, time_limit=time_limit,
                      clock=clock) as server:
        result = play_session(server.address, SYSADMIN, make_player, reply_timeout=30)
    assert not result.time_limited and [r.turns for r in result.rounds] == [HORIZON] * ROUNDS
    assert not any(r.cut or r.out_of_time for r in result.rounds)
    budgets = SpendingAgent.budgets
    assert len(budgets) == len(seen) == ROUNDS * HORIZON
    for t, (budget, (steps_left, time_left)) in enumerate(zip(budgets, seen, strict=True)):
        assert time_left is not None and steps_left == HORIZON - t % HORIZON
        # the weight of the decisions left in the session, this one included
        in_session = weights[:steps_left].sum() + (ROUNDS - 1 - t // HORIZON) * weights.sum()
        usable = time_left * (1 - SAFETY_FRACTION) - SAFETY_SECONDS
        assert budget == pytest.approx(usable * weights[steps_left - 1] / in_session, rel=1e-9)
        assert 0.0 < budget * in_session / weights[steps_left - 1] <= usable + 1e-6
    first, last = budgets[0], budgets[HORIZON - 1]                             # of the first round
    assert first > 10 * last if scheduled else first < 1.2 * last
    spent = OVERRUN * sum(budgets)
    assert spent < time_limit
    assert spent > 0.9 * (time_limit * (1 - SAFETY_FRACTION) - SAFETY_SECONDS)  # the time is used, not hoarded
    assert result.rounds[-1].time_left_ms is not None and result.rounds[-1].time_left_ms > 0


def test_the_budget_counts_from_the_connection_and_learns_the_rounds_length(monkeypatch: pytest.MonkeyPatch) -> None:
    """With no time-left from the server (pyRDDLGym's), the session's time runs from the connection, so compiling
    and building the agent are counted; later rounds are counted at the length of this one (pyRDDLGym plays
    horizon - 1 turns)."""
    import client.rddlsim.players as players

    now = [100.0]
    monkeypatch.setattr(players.time, "monotonic", lambda: now[0])
    budget = _Budget(horizon=40, step_seconds=None, session_seconds=1080.0, started=90.0)  # connected 10 s ago
    budget.start_round(29)
    usable = 1070.0 * (1 - SAFETY_FRACTION) - SAFETY_SECONDS
    assert budget.seconds(39, None) == pytest.approx(usable / (30 * 39))
    budget.record(0.8, 0.7)
    now[0] += 1.0
    assert budget.seconds(38, None) == pytest.approx((1069.0 * (1 - SAFETY_FRACTION) - SAFETY_SECONDS) / (38 + 29 * 39))
    budget.record(0.85, 0.9)
    assert budget.round_summary() == "per-step budget median 0.825 s, time left 1069.0 s"
    budget.start_round(28)
    assert budget.round_summary() == "time left 1069.0 s"
