"""MFVI-Bwd: its bound against a dense reference, coordinate ascent (the bound never decreases, the fixed point is a
local maximum and the exact posterior when the evidence is one step), the shared evidence model, and the agent's
behaviour (action costs, seeded replay, lookahead, deadlines, options)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.special import expit, softmax

from planner.agents import AgentError, agent_names, build_agent
from planner.agents.evidence import EvidenceModel, em_prior, soften_table
from planner.agents.mfvi import Belief, MFVIAgent, colour_conflicts
from planner.mdp import FactoredMDP, RewardTerm
from planner.simulator import run_episode
from tests.agents import evidence_oracle as oracle
from tests.agents.mdps import build_mdp, independent_mdp, one_variable_mdp, random_factored_mdp


def uniform_prior(steps: int, n_actions: int) -> np.ndarray:
    return np.full((steps, n_actions), -np.log(n_actions))


def random_belief(agent: MFVIAgent, state: np.ndarray, steps: int, rng: np.random.Generator) -> Belief:
    """Random marginals of every free variable (slice 0 at ``state``)."""
    b = agent.model.initial(state, uniform_prior(steps, agent.mdp.n_actions))
    valid = agent.model.valid
    b.mu[1:] = rng.dirichlet(np.ones(b.mu.shape[2]), size=b.mu[1:].shape[:2]) * valid[None]
    b.mu[1:] /= b.mu[1:].sum(axis=-1, keepdims=True)
    b.q = rng.dirichlet(np.ones(agent.mdp.n_actions), size=steps)
    b.y, b.s = rng.random(b.y.shape), rng.random(b.s.shape)
    b.c[1:-1] = rng.random(steps - 1)
    b.contractions = None
    return b


def with_action_cost(mdp: FactoredMDP, costs: np.ndarray) -> FactoredMDP:
    """The MDP with one more reward term: -costs[a] on the flat action."""
    term = RewardTerm((), np.arange(mdp.n_actions, dtype=np.int32), -np.asarray(costs, dtype=float), "cost")
    return dataclasses.replace(mdp, rewards=mdp.rewards + (term,)).validate()


def cases() -> list[tuple[str, FactoredMDP]]:
    rng = np.random.default_rng(3)
    return [("one variable", one_variable_mdp(rng, n_values=3, n_actions=2, horizon=4)),
            ("two entities", random_factored_mdp(rng, cardinality=(2, 3), n_actions=3, horizon=4)),
            ("action cost", with_action_cost(independent_mdp(rng, (2, 2), 3, 4), [0.0, 0.5, 2.0]))]


# ------------------------------------------------------------------------------------------ the bound
@pytest.mark.parametrize("case", range(3))
@pytest.mark.parametrize("steps", [1, 2, 3])
def test_elbo_matches_the_dense_reference(case: int, steps: int) -> None:
    _, mdp = cases()[case]
    agent = MFVIAgent(mdp, lookahead=steps)
    rng = np.random.default_rng(steps)
    for _ in range(3):
        b = random_belief(agent, mdp.init_state, steps, rng)
        expected = oracle.mean_field_elbo(agent.evidence, b.mu, b.q, b.log_prior, b.y, b.s, b.c)
        assert agent.model.elbo(b) == pytest.approx(expected, rel=1e-10, abs=1e-9)


def assert_elbo_never_decreases(agent: MFVIAgent, state: np.ndarray, steps: int, rng: np.random.Generator,
                                sweeps: int) -> None:
    """From the agent's own start and from a random belief, ``sweeps`` sweeps of block updates in ``state`` (n,)
    over ``steps`` decisions: the ELBO after every block is at least the one before it (up to rounding)."""
    for start in ("initial", "random"):
        b = agent.model.initial(state, uniform_prior(steps, agent.mdp.n_actions)) if start == "initial" else \
            random_belief(agent, state, steps, rng)
        previous = agent.model.elbo(b)
        for _ in range(sweeps):
            for block in agent.model.blocks(steps):
                agent.model.update(b, block)
                now = agent.model.elbo(b)
                assert now >= previous - 1e-9 * max(1.0, abs(previous)), block.kind
                previous = now


@pytest.mark.parametrize("case", range(3))
def test_elbo_never_decreases_over_block_updates(case: int) -> None:
    _, mdp = cases()[case]
    agent = MFVIAgent(mdp, lookahead=4)
    assert_elbo_never_decreases(agent, mdp.init_state, 4, np.random.default_rng(case), sweeps=15)


def test_blocks_hold_variables_that_share_no_factor() -> None:
    """The colouring: no transition or reward term reads two state variables of one colour."""
    mdp = random_factored_mdp(np.random.default_rng(1), cardinality=(2, 2, 2, 2, 2), max_parents=3)
    colour = colour_conflicts(mdp)
    for parents in [tr.parents for tr in mdp.transitions] + [t.parents for t in mdp.rewards]:
        assert len({int(colour[p]) for p in parents}) == len(parents)
    agent = MFVIAgent(mdp, lookahead=5)
    covered = [(int(t), int(i)) for b in agent.model.blocks(5) if b.kind == "states" for t in b.slices
               for i in b.variables]
    assert sorted(covered) == [(t, i) for t in range(1, 5) for i in range(5)]


def test_state_messages_are_the_gradient_of_the_expected_log_factors() -> None:
    """Every colour block's message of a state value equals d(ELBO)/d mu + log mu + 1 (the entropy's part removed),
    by central differences; the readers' groups include ones whose colour parent closes the right side of the split
    (only its gradient is computed) and ones without a right side (the full gradient)."""
    rng = np.random.default_rng(11)
    mdp = random_factored_mdp(rng, cardinality=(2, 3, 2, 2, 3), n_actions=3, max_parents=4)
    agent = MFVIAgent(mdp, lookahead=4)
    readers = [g for _, trans, rew, _ in agent.model.colour_groups for g in trans + rew if g.parent_cards]
    assert {g.split < len(g.parent_cards) for g in readers} == {True, False}
    b = random_belief(agent, mdp.init_state, 4, rng)
    eps = 1e-6
    for block in agent.model.blocks(4):
        if block.kind != "states":
            continue
        msg = agent.model.state_messages(b, block.slices, block.colour)
        for k, t in enumerate(block.slices):
            for i in block.variables:
                for v in range(int(mdp.cardinality[i])):
                    values = []
                    for step in (eps, -eps):
                        b.mu[t, i, v] += step
                        b.contractions = None
                        values.append(agent.model.elbo(b))
                        b.mu[t, i, v] -= step
                    b.contractions = None
                    numeric = (values[0] - values[1]) / (2 * eps)
                    assert msg[k, i, v] == pytest.approx(numeric + np.log(b.mu[t, i, v]) + 1.0, abs=1e-5)


def _unpack(agent: MFVIAgent, base: Belief, x: np.ndarray) -> Belief:
    """Marginals from unconstrained logits ``x`` (softmax per categorical, sigmoid per binary)."""
    steps, cards = base.steps, [int(c) for c in agent.mdp.cardinality]
    mu, i = base.mu.copy(), 0
    for t in range(1, steps):
        for v, card in enumerate(cards):
            mu[t, v, :card] = softmax(x[i:i + card])
            i += card
    n_a, n_r = agent.mdp.n_actions, agent.evidence.n_terms
    q = softmax(x[i:i + steps * n_a].reshape(steps, n_a), axis=1)
    i += steps * n_a
    y = expit(x[i:i + steps * n_r]).reshape(steps, n_r)
    s = expit(x[i + steps * n_r:i + 2 * steps * n_r]).reshape(steps, n_r)
    c = base.c.copy()
    c[1:-1] = expit(x[i + 2 * steps * n_r:])
    return Belief(mu, q, base.log_prior, y, s, c)


def _pack(agent: MFVIAgent, b: Belief) -> np.ndarray:
    cards = [int(c) for c in agent.mdp.cardinality]
    parts = [np.log(b.mu[t, v, :card]) for t in range(1, b.steps) for v, card in enumerate(cards)]

    def logit(p: np.ndarray) -> np.ndarray:
        return np.log(p) - np.log1p(-p)

    return np.concatenate(parts + [np.log(b.q).ravel(), logit(b.y).ravel(), logit(b.s).ravel(), logit(b.c[1:-1])])


@pytest.mark.parametrize("case", range(3))
def test_fixed_point_is_a_local_maximum_of_its_bound(case: int) -> None:
    """Mean field is not concave here: the fixed point is a local maximum, which a quasi-Newton search of the same
    bound started there (and from small perturbations of it) cannot improve."""
    _, mdp = cases()[case]
    steps = 3
    agent = MFVIAgent(mdp, lookahead=steps)
    fixed = agent.model.initial(mdp.init_state, uniform_prior(steps, mdp.n_actions))
    for _ in range(5000):
        if max(agent.model.update(fixed, block) for block in agent.model.blocks(steps)) < 1e-13:
            break
    else:
        pytest.fail("coordinate ascent did not converge")
    elbo = agent.model.elbo(fixed)

    def negative(x: np.ndarray) -> float:
        return -agent.model.elbo(_unpack(agent, fixed, x))

    x0 = _pack(agent, fixed)
    rng = np.random.default_rng(case)
    for start in (x0, x0 + rng.normal(scale=1e-2, size=x0.shape)):
        found = minimize(negative, start, method="L-BFGS-B")
        assert -found.fun <= elbo + 1e-7


def test_mean_field_has_local_optima() -> None:
    """A limitation, pinned: from another start, coordinate ascent reaches a higher bound than the agent's fixed
    point on this one-variable MDP (so the agent's bound is a local, not a global, maximum)."""
    mdp = one_variable_mdp(np.random.default_rng(3), n_values=3, n_actions=2, horizon=4)
    agent = MFVIAgent(mdp, lookahead=3, tol=1e-12, iterations=3000)
    own = agent.infer(mdp.init_state, 3, uniform_prior(3, 2), None).elbo
    rng = np.random.default_rng(0)
    best = -np.inf
    for _ in range(8):
        b = random_belief(agent, mdp.init_state, 3, rng)
        for _ in range(300):
            if max(agent.model.update(b, block) for block in agent.model.blocks(3)) < 1e-12:
                break
        best = max(best, agent.model.elbo(b))
    assert best > own + 0.05


@pytest.mark.parametrize("seed", range(4))
def test_one_decision_is_the_exact_posterior(seed: int) -> None:
    """K = 1 with one reward term: the evidence pins y and the chain, and the fixed point is q(a) ~ pi(a) rho(x_0, a)
    with the bound log sum_a pi(a) rho(x_0, a), up to the softening."""
    rng = np.random.default_rng(seed)
    mdp = one_variable_mdp(rng, n_values=4, n_actions=3, horizon=3)
    agent = MFVIAgent(mdp, lookahead=1, soften=1e-6, tol=1e-12, iterations=1000)
    for state in range(4):
        agent.act([state], 1)
        term = agent.evidence.mdp.rewards[0]
        rho = agent.evidence.rho[0][state][term.action_class]
        posterior = rho / rho.sum()
        assert agent.last.value == pytest.approx(np.log(rho.mean()), abs=1e-4)
        assert agent.last.extra["q_first"] == pytest.approx(posterior.max(), abs=1e-4)
        assert agent.last.action == int(np.argmax(rho))


# ------------------------------------------------------------------------------------------ the model
def test_evidence_model_tables() -> None:
    mdp = with_action_cost(random_factored_mdp(np.random.default_rng(2), n_actions=3), [0.0, 1.0, 3.0])
    evidence = EvidenceModel.build(mdp, 1e-3)
    for raw, soft in zip(mdp.transitions, evidence.mdp.transitions, strict=True):
        np.testing.assert_allclose(soft.table, soften_table(raw.table, 1e-3))
        assert soft.table.min() >= 1e-3 and np.allclose(soft.table.sum(axis=-1), 1.0)
    evidence = EvidenceModel.build(mdp, 1e-10)          # rho is clipped to [soften, 1 - soften]: keep that tiny
    values = np.concatenate([t.table.ravel() for t in mdp.rewards])
    rhos = np.concatenate([r.ravel() for r in evidence.rho])
    assert np.all(np.diff(rhos[np.argsort(values)]) >= 0)              # one increasing affine map
    np.testing.assert_allclose(evidence.lo + (evidence.hi - evidence.lo) * rhos, values, atol=1e-8)
    assert rhos.min() > 0 and rhos.max() < 1
    # P(O = 1 | x, a) is the mean of rho over slices and terms, and expected_return inverts it to the return
    rng = np.random.default_rng(0)
    states = [np.array([int(rng.integers(c)) for c in mdp.cardinality]) for _ in range(4)]
    actions = rng.integers(mdp.n_actions, size=4)
    rho = [[r[tuple(x[list(t.parents)])][t.action_class[a]] for t, r in zip(mdp.rewards, evidence.rho, strict=True)]
           for x, a in zip(states, actions, strict=True)]
    total = sum(mdp.reward(x, int(a)) for x, a in zip(states, actions, strict=True))
    assert evidence.expected_return(float(np.mean(rho)), 4) == pytest.approx(total)


def test_em_prior_floors_and_renormalizes() -> None:
    q = np.array([[1.0, 0.0, 0.0], [0.5, 0.5, 0.0]])
    prior = np.exp(em_prior(q))
    np.testing.assert_allclose(prior.sum(axis=1), 1.0)
    assert prior.min() > 0 and prior[0, 0] > 0.999


# ------------------------------------------------------------------------------------------ the agent
@pytest.mark.parametrize("name", ["csvi"])
def test_one_decision_with_action_costs_takes_the_best_reward(name: str) -> None:
    """With one decision left, P(O = 1 | a) is the normalized R(x_0, a), action costs included, and the collapsed
    posterior is exact. (Mean field is not: with several reward terms its fixed point on the averaging chain can
    switch a term's variable off and explain the evidence by the others; with one term it is exact, see
    ``test_one_decision_is_the_exact_posterior``.)"""
    rng = np.random.default_rng(4)
    base = independent_mdp(rng, (2, 3), 4, 5)
    mdp = with_action_cost(base, [0.0, 0.2, 5.0, 0.1])
    agent = build_agent(name, mdp, soften=1e-8, tol=1e-12, iterations=500)
    for state in ([0, 0], [1, 2], [0, 1]):
        best = int(np.argmax([mdp.reward(np.array(state), a) for a in range(mdp.n_actions)]))
        assert agent.act(state, 1) == best
        assert agent.last.extra["lookahead"] == 1


@pytest.mark.parametrize("name", ["mfvi", "csvi"])
def test_seeded_runs_replay_identically(name: str) -> None:
    mdp = random_factored_mdp(np.random.default_rng(6), horizon=6)
    agent = build_agent(name, mdp, lookahead=3, **({"samples": 4} if name == "csvi" else {}))
    first = run_episode(mdp, agent, seed=5)
    run_episode(mdp, agent, seed=6)
    again = run_episode(mdp, agent, seed=5)
    np.testing.assert_array_equal(first.actions, again.actions)
    assert first.total == again.total


@pytest.mark.parametrize("name", ["mfvi", "csvi"])
def test_uniform_reward_shift_changes_nothing(name: str) -> None:
    """Adding one constant to every reward term leaves every rho, hence every decision and bound, unchanged."""
    mdp = random_factored_mdp(np.random.default_rng(7), horizon=5)
    terms = tuple(RewardTerm(t.parents, t.action_class, t.table + 3.5, t.label) for t in mdp.rewards)
    moved = dataclasses.replace(mdp, rewards=terms).validate()
    a, b = build_agent(name, mdp, lookahead=3), build_agent(name, moved, lookahead=3)
    np.testing.assert_array_equal(run_episode(mdp, a, 2).actions, run_episode(moved, b, 2).actions)
    a.act(mdp.init_state, 5)
    b.act(mdp.init_state, 5)
    assert a.last.value == pytest.approx(b.last.value, abs=1e-9)


@pytest.mark.parametrize("name", ["mfvi", "csvi"])
def test_lookahead_is_truncated_and_deadline_honoured(name: str) -> None:
    mdp = random_factored_mdp(np.random.default_rng(8), horizon=9)
    agent = build_agent(name, mdp, lookahead=6, tol=0.0)
    agent.act(mdp.init_state, 2)
    assert agent.last.extra["lookahead"] == 2
    agent.act(mdp.init_state, 9, deadline=time.monotonic() - 1.0)
    assert agent.last.converged is False and agent.last.iterations == 1
    assert 0 <= agent.last.action < mdp.n_actions and np.isfinite(agent.last.value)


@pytest.mark.parametrize("name", ["mfvi", "csvi"])
def test_em_rounds_run_and_are_reported(name: str) -> None:
    mdp = random_factored_mdp(np.random.default_rng(9), horizon=5)
    agent = build_agent(name, mdp, lookahead=3, em_steps=2)
    agent.act(mdp.init_state, 5)
    assert agent.last.extra["em_rounds"] == 2
    assert agent.last.iterations >= 3


@pytest.mark.parametrize("name", ["mfvi", "csvi"])
@pytest.mark.parametrize(("options", "message"), [
    ({"depth": 3}, "unknown option"),
    ({"soften": 0.5}, "above the maximum"),
    ({"iterations": 0}, "below the minimum"),
    ({"tol": -1.0}, "below the minimum"),
    ({"em_steps": "x"}, "not a valid int"),
    ({"leaf": "oracle"}, "leaf: 'oracle' is not one of"),
])
def test_bad_options_are_named(name: str, options: dict, message: str) -> None:
    mdp = random_factored_mdp(np.random.default_rng(0))
    with pytest.raises(AgentError, match=message):
        build_agent(name, mdp, **options)


def test_registered() -> None:
    assert {"mfvi", "csvi"} <= set(agent_names())


def test_mdp_without_rewards_is_uninformative() -> None:
    rng = np.random.default_rng(1)
    mdp = build_mdp("none", [2], [(0,)], [rng.dirichlet(np.ones(2), size=(2, 3))], [], 3, [0], 4)
    for name in ("mfvi", "csvi"):
        agent = build_agent(name, mdp, lookahead=3)
        assert 0 <= agent.act([0], 4) < 3


def goal_mdp(n_stay: int) -> FactoredMDP:
    """One binary variable from 0: actions 0 .. n_stay-1 keep it, action n_stay sets it to 1, 1 is absorbing;
    reward 1 at x = 1 (crossing_traffic's structure in one variable: a goal behind deterministic moves, and several
    actions that do not move)."""
    n_actions = n_stay + 1
    table = np.zeros((2, n_actions, 2))
    table[0, :, 0] = 1.0
    table[0, n_stay] = [0.0, 1.0]
    table[1, :, 1] = 1.0
    reward = np.array([[0.0] * n_actions, [1.0] * n_actions])
    return build_mdp("goal", [2], [(0,)], [table], [((0,), reward)], n_actions, [0], 6)


@pytest.mark.parametrize("steps", [2, 3, 4])
def test_majority_of_staying_actions_locks_mean_field_at_the_start(steps: int) -> None:
    """Why MFVI plays noop on crossing_traffic 1, in one variable: the exact optimum (and CSVI) moves to the goal,
    MFVI stays. Not a bug of the updates: started from the plan that moves, the same coordinate ascent reaches a
    fixed point that moves with a strictly higher bound. The agent's start (the forward pass of the uniform prior)
    puts x_1 = 1 at 1/3; the first action update scores each action by E[log P(x_1 | x_0, a)], which the two
    staying actions explain best (log soften on 1/3 of the mass, against 2/3 for the move), and every later update
    agrees with the stay: deterministic transitions make the mean-field bound zero-forcing, a local optimum."""
    mdp = goal_mdp(n_stay=2)
    move = 2
    assert build_agent("exact", mdp).act([0], steps) == move
    assert build_agent("csvi", mdp, lookahead=steps).act([0], steps) == move
    agent = MFVIAgent(mdp, lookahead=steps, tol=1e-9, iterations=2000)
    assert agent.act([0], steps) != move
    own = agent.last.value

    prior = uniform_prior(steps, 3)
    plan = np.log(np.full((steps, 3), 1e-6) + np.eye(3)[move])
    b = dataclasses.replace(agent.model.initial(np.array([0]), plan - np.log(1 + 2e-6)), log_prior=prior)
    for _ in range(2000):
        if max(agent.model.update(b, block) for block in agent.model.blocks(steps)) < 1e-9:
            break
    assert int(np.argmax(b.q[0])) == move
    assert agent.model.elbo(b) > own + 0.3

    first = agent.model.initial(np.array([0]), prior)
    scores = agent.model.action_messages(first)[0]
    assert scores[move] < scores[0] - 1.0


@pytest.mark.parametrize("case", range(3))
def test_leaf_model_ascends_and_its_state_messages_are_gradients(case: int) -> None:
    """With the exact leaf's final terms on the last slice (reward variables pinned to 0 before it): the ELBO never
    decreases over block updates, and the state messages of the last slice, which read the final terms, are the
    gradient of the expected log factors (central differences)."""
    _, mdp = cases()[case]
    agent = MFVIAgent(mdp, lookahead=3, leaf="exact")
    model = agent.model_for(1)
    assert model.final_groups and model is not agent.model
    rng = np.random.default_rng(case)
    b = model.initial(mdp.init_state, uniform_prior(3, mdp.n_actions))
    b.mu[1:] = rng.dirichlet(np.ones(b.mu.shape[2]), size=b.mu[1:].shape[:2]) * model.valid[None]
    b.mu[1:] /= b.mu[1:].sum(axis=-1, keepdims=True)
    b.y[-1] = rng.random(b.y.shape[1])
    b.contractions = None
    eps = 1e-6
    for block in model.blocks(3):
        if block.kind == "states" and 2 in block.slices:
            k = int(np.flatnonzero(block.slices == 2)[0])
            msg = model.state_messages(b, block.slices, block.colour)
            for i in block.variables:
                for v in range(int(mdp.cardinality[i])):
                    values = []
                    for step in (eps, -eps):
                        b.mu[2, i, v] += step
                        b.contractions = None
                        values.append(model.elbo(b))
                        b.mu[2, i, v] -= step
                    b.contractions = None
                    numeric = (values[0] - values[1]) / (2 * eps)
                    assert msg[k, i, v] == pytest.approx(numeric + np.log(b.mu[2, i, v]) + 1.0, abs=1e-5)
    previous = model.elbo(b)
    for _ in range(10):
        for block in model.blocks(3):
            model.update(b, block)
            now = model.elbo(b)
            assert now >= previous - 1e-9 * max(1.0, abs(previous)), block.kind
            previous = now
    assert np.all(b.y[:-1, model.n_step_terms:] == 0.0)


@pytest.mark.parametrize("steps", [2, 3, 4])
def test_starts_from_constant_plans_find_the_move(steps: int) -> None:
    """``starts=plans`` also starts from every constant plan and keeps the fixed point with the highest ELBO: on the
    goal MDP that is the one that moves (the exact optimum), and its bound is above the prior start's."""
    mdp = goal_mdp(n_stay=2)
    plain = MFVIAgent(mdp, lookahead=steps)
    plans = MFVIAgent(mdp, lookahead=steps, starts="plans")
    assert plain.act([0], steps) != 2
    assert plans.act([0], steps) == 2
    assert plans.last.value > plain.last.value + 0.3
    assert plans.last.iterations > plain.last.iterations
