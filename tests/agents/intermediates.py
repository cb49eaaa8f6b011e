"""Small MDPs with intermediate variables for the tests, and ``compose``: the same MDP with its deterministic
intermediates folded into the tables that read them (the undecomposed MDP).

``or_tree_mdp``: boolean state variables x_0..x_{k-1} and z; flat actions noop and set(i) (max one at a time);
x_i' persists noisily or is set; intermediates y_b = OR of a block of two inputs, then an OR tree up to the root;
z' reads (z, root) and a reward term reads the root, another the action.

``side_by_side``: one seeded episode played by an agent on the whole compilation, the same agent on the decomposed
one asked at every state.

``tree_mdp``: one state variable and one intermediate of it, read by the dynamics and the reward: the factor graph of
every slice is a chain, so message passing and the local-polytope LP are exact on it.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator

import numpy as np

from planner.agents.base import Agent, Diagnostics
from planner.mdp import FactoredMDP, RewardTerm, Transition
from planner.paper.tables import compress_actions, single_fluent_actions
from planner.simulator import Simulator


def _or_table(arity: int, n_actions: int) -> Transition:
    """A deterministic OR of ``arity`` booleans, action-independent: table (2,)*arity + (1, 2)."""
    p_true = np.indices((2,) * arity).any(axis=0).astype(float)
    return Transition(tuple(range(arity)), np.zeros(n_actions, dtype=np.int32),
                      np.stack([1.0 - p_true, p_true], axis=-1)[..., None, :])


def or_tree_mdp(rng: np.random.Generator, k: int = 5, block: int = 2, horizon: int = 4,
                stochastic_root: bool = False) -> FactoredMDP:
    """The OR-tree MDP above with ``k`` inputs, intermediates over blocks of ``block``; ``stochastic_root``: the root
    is an RDDL-style interm-fluent (the OR flipped with probability 0.2) instead of a decomposition one."""
    n, n_a = k + 1, k + 1
    actions = np.zeros((n_a, k), dtype=bool)
    actions[np.arange(1, n_a), np.arange(k)] = True
    transitions = []
    for i in range(k):
        cls = np.zeros(n_a, dtype=np.int32)
        cls[i + 1] = 1
        p = np.array([[rng.uniform(0.05, 0.3), 0.95], [rng.uniform(0.6, 0.9), 0.95]])  # (x_i, class)
        transitions.append(Transition((i,), cls, np.stack([1 - p, p], axis=-1)))
    intermediates: list[Transition] = []
    level = list(range(k))
    while len(level) > 1:
        nxt = []
        for start in range(0, len(level), block):
            members = tuple(level[start:start + block])
            if len(members) == 1:
                nxt.append(members[0])
                continue
            tr = _or_table(len(members), n_a)
            intermediates.append(Transition(members, tr.action_class, tr.table))
            nxt.append(n + len(intermediates) - 1)
        level = nxt
    root = level[0]
    kinds = ["decomposition"] * len(intermediates)
    if stochastic_root:
        last = intermediates[-1]
        flip = 0.2
        table = last.table * (1 - flip) + last.table[..., ::-1] * flip
        intermediates[-1] = Transition(last.parents, last.action_class, table)
        kinds[-1] = "interm"
    pz = np.array([[0.1, 0.8], [0.3, 0.95]])  # (z, root)
    transitions.append(Transition((k, root), np.zeros(n_a, dtype=np.int32),
                                  np.stack([1 - pz, pz], axis=-1)[:, :, None, :]))
    cost = np.zeros(n_a, dtype=np.int32)
    cost[1:] = 1
    rewards = (RewardTerm((root,), np.zeros(n_a, dtype=np.int32), np.array([[0.0], [1.0]]), "root"),
               RewardTerm((k,), np.zeros(n_a, dtype=np.int32), np.array([[0.0], [2.0]]), "z"),
               RewardTerm((), cost, np.array([0.0, -0.1]), "cost"))
    return FactoredMDP(
        name=f"or_tree_{k}", domain="or_tree", state_names=tuple([f"x{i}" for i in range(k)] + ["z"]),
        cardinality=np.full(n, 2), action_fluents=tuple(f"set{i}" for i in range(k)), actions=actions,
        transitions=tuple(transitions), rewards=rewards, init_state=np.zeros(n, dtype=np.int64), horizon=horizon,
        intermediates=tuple(intermediates), intermediate_names=tuple(f"y{j}" for j in range(len(intermediates))),
        intermediate_kinds=tuple(kinds)).validate()


def tree_mdp(rng: np.random.Generator, coupled: bool, n_values: int = 4, n_actions: int = 3,
             card_y: int = 3) -> FactoredMDP:
    """One state variable x and one deterministic intermediate y = f(x) (``coupled`` False; then x' reads (y, a) and
    a reward R(y, a)) or y = f(x, a) (``coupled``; x' reads y alone, a state reward R(y)): a chain per slice."""
    fluents, actions = single_fluent_actions(n_actions)
    y_of = rng.integers(card_y, size=(n_values, n_actions if coupled else 1))
    y_of[:card_y, 0] = np.arange(card_y)                                     # every value of y is reached
    y_cls, y_table = compress_actions(np.eye(card_y)[y_of], 1) if coupled else (
        np.zeros(n_actions, dtype=np.int32), np.eye(card_y)[y_of])
    x_shape = (card_y,) + ((1,) if coupled else (n_actions,))
    x_cls, x_table = compress_actions(rng.dirichlet(np.full(n_values, 0.7), size=x_shape), 1)
    if coupled:
        x_cls = np.zeros(n_actions, dtype=np.int32)
    reward = rng.normal(size=(card_y, 1 if coupled else n_actions))
    r_cls, r_table = (np.zeros(n_actions, dtype=np.int32), reward) if coupled else compress_actions(reward, 1)
    return FactoredMDP(
        name="tree", domain="synthetic", state_names=("x0",), cardinality=np.array([n_values]),
        action_fluents=fluents, actions=actions, transitions=(Transition((1,), x_cls, x_table),),
        rewards=(RewardTerm((1,), r_cls, r_table),), init_state=np.array([1]), horizon=6,
        intermediates=(Transition((0,), y_cls, y_table),), intermediate_names=("y",),
        intermediate_kinds=("decomposition",)).validate()


def compose(mdp: FactoredMDP) -> FactoredMDP:
    """``mdp`` without intermediates: every transition and reward term that reads one gets the table over the state
    variables its intermediates read (enumerated: small MDPs only); each flat action its own class there."""
    n = mdp.n_states

    def composed(parents: tuple[int, ...], action_class: np.ndarray, table: np.ndarray
                 ) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
        if all(p < n for p in parents):
            return parents, action_class, table
        base = mdp.state_ancestors(parents)
        cards = tuple(int(mdp.cardinality[p]) for p in base)
        out = np.zeros(cards + (mdp.n_actions,) + table.shape[len(parents) + 1:])
        for values in itertools.product(*(range(c) for c in cards)):
            state = np.zeros(n, dtype=np.int64)
            state[list(base)] = values
            for a in range(mdp.n_actions):
                ext = mdp.evaluate_intermediates(state, a)
                out[values + (a,)] = table[tuple(ext[list(parents)]) + (action_class[a],)]
        return base, np.arange(mdp.n_actions, dtype=np.int32), out

    transitions = tuple(Transition(*composed(t.parents, t.action_class, t.table)) for t in mdp.transitions)
    rewards = tuple(RewardTerm(*composed(t.parents, t.action_class, t.table), label=t.label)
                    for t in mdp.rewards)
    return dataclasses.replace(mdp, transitions=transitions, rewards=rewards, intermediates=(),
                               intermediate_names=(), intermediate_kinds=()).validate()


def side_by_side(mdp: FactoredMDP, whole: Agent, parts: Agent, decisions: int | None = None,
                 seed: int = 0) -> Iterator[tuple[Diagnostics, Diagnostics]]:
    """Play the first ``decisions`` (default: all) of the seeded episode of ``mdp`` with ``whole``, asking ``parts``
    (the same agent on a decomposed compilation of ``mdp``) at every state: asserts that both choose the same action
    and yields both agents' diagnostics of each decision."""
    whole.reset(seed)
    parts.reset(seed)
    sim = Simulator(mdp, seed)
    state = sim.reset()
    for t in range(mdp.horizon if decisions is None else decisions):
        action = whole.act(state, mdp.horizon - t)
        assert parts.act(state, mdp.horizon - t) == action
        yield whole.last, parts.last
        state, _ = sim.step(state, action, t)
