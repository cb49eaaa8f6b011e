"""pyRDDLGym 2.7 as an independent oracle for compiled RDDL instances (tests only).

``PyRDDLGymOracle(domain_path, instance_path)`` parses and grounds the files with pyRDDLGym's own parser and
grounder, then samples next states with pyRDDLGym's expression evaluator (``RDDLSimulator._sample``) on a
*batched* grounded model: in the grounded model every fluent is a scalar, so giving each state and action fluent
a vector of length B (one entry per sample) makes one CPF evaluation sample B next states at once. A few
evaluator methods short-circuit on Python truth values and draw one shared uniform for a scalar Bernoulli; the
subclass ``_BatchedSimulator`` overrides exactly those to be elementwise, and refuses expression kinds it has not
made batch-safe (so a new construct fails loudly instead of silently sharing randomness across the batch).
The batched Bernoulli draws ``u < p`` with one uniform ``u`` in [0, 1) per sample (pyRDDLGym writes ``u <= p``,
which differs only when ``u == p`` exactly, e.g. p = 0 and u = 0.0).
``lifted_counts`` runs pyRDDLGym's ordinary (lifted, unbatched) ``RDDLSimulator.step`` for cross-checking this
harness.

Names: pyRDDLGym grounds ``running(c1)`` as ``running___c1`` and ``at(x1,y2)`` as ``at___x1__y2``; the oracle
exposes our names (``fluent(obj1,obj2)``, no-arg ``fluent``), built from the lifted model's parameter types.

Reward: pyRDDLGym evaluates the reward expression after the CPFs, with the substitution holding both s_t
(unprimed fluents) and s_{t+1} (primed); the reward expression of every supported domain refers only to unprimed
fluents and actions (checked at construction), so it is R(s_t, a_t), the same quantity as ``FactoredMDP.reward``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pyRDDLGym.core.compiler.model import RDDLLiftedModel, RDDLPlanningModel
from pyRDDLGym.core.grounder import RDDLGrounder
from pyRDDLGym.core.parser.expr import Expression
from pyRDDLGym.core.parser.parser import RDDLParser
from pyRDDLGym.core.parser.reader import RDDLReader
from pyRDDLGym.core.simulator import RDDLSimulator

from planner.rddl.naming import ground_name

_SAFE_RANDOM = {"Bernoulli", "KronDelta", "DiracDelta"}
_SAFE_KINDS = {"constant", "pvar", "arithmetic", "relational", "boolean", "func"}
MAX_BATCH = 1 << 17


class OracleError(RuntimeError):
    """The oracle cannot evaluate this instance faithfully."""


@dataclass(frozen=True)
class Estimate:
    """Sampled next states of P (state, action) pairs.

    ``counts``: ``(P, n_state)`` number of the ``n_samples`` samples in which each next-state fluent is true;
    ``reward``: ``(P,)`` R(s, a); ``reward_spread``: ``(P,)`` max - min of the reward over the samples (0 when the
    reward is deterministic given (s, a)).
    """

    counts: np.ndarray
    n_samples: int
    reward: np.ndarray
    reward_spread: np.ndarray

    @property
    def frequency(self) -> np.ndarray:
        return self.counts / self.n_samples


class _BatchedSimulator(RDDLSimulator):
    """``RDDLSimulator`` on a grounded model whose fluents are vectors of length ``batch``."""

    batch = 1

    def _sample_product_grounded(self, args, subs):  # noqa: ANN001, ANN202 (pyRDDLGym signature)
        prod = 1
        for arg in args:
            prod = prod * self._sample(arg, subs)
        return prod

    def _sample_and_or_grounded(self, args, op, expr, subs):  # noqa: ANN001, ANN202
        values = [np.asarray(self._sample(arg, subs), dtype=bool) for arg in args]
        reduce = np.logical_and if op == "^" else np.logical_or
        return reduce.reduce(np.broadcast_arrays(*values), axis=0) if len(values) > 1 else values[0]

    def _sample_if(self, expr, subs):  # noqa: ANN001, ANN202
        pred, then_arg, else_arg = expr.args
        sample_pred = np.asarray(self._sample(pred, subs), dtype=bool)
        if sample_pred.ndim == 0:
            return self._sample(then_arg if bool(sample_pred) else else_arg, subs)
        return np.where(sample_pred, self._sample(then_arg, subs), self._sample(else_arg, subs))

    def _sample_bernoulli(self, expr, subs):  # noqa: ANN001, ANN202
        (pr,) = expr.args
        sample_pr = self._sample(pr, subs)
        RDDLSimulator._check_range(sample_pr, 0, 1, "Bernoulli p", expr)
        size = np.broadcast_shapes(np.shape(sample_pr), (self.batch,))
        return self.rng.uniform(size=size) < sample_pr


def _check_batch_safe(expr: Expression, where: str) -> None:
    kind, name = expr.etype
    if kind == "randomvar" and name not in _SAFE_RANDOM:
        raise OracleError(f"{where}: distribution {name} is not supported by the batched oracle")
    if kind == "control" and name != "if":
        raise OracleError(f"{where}: control {name} is not supported by the batched oracle")
    if kind not in _SAFE_KINDS | {"randomvar", "control"}:
        raise OracleError(f"{where}: expression kind {kind} is not supported by the batched oracle")
    if kind in ("pvar", "constant"):
        return
    for arg in expr.args:
        if isinstance(arg, Expression):
            _check_batch_safe(arg, where)


def _pvar_names(expr: Expression) -> set[str]:
    kind, _ = expr.etype
    if kind == "pvar":
        return {expr.args[0]}
    if kind == "constant":
        return set()
    return set().union(*(_pvar_names(a) for a in expr.args if isinstance(a, Expression)))


def _parse(domain_path: Path, instance_path: Path):  # noqa: ANN202 (pyRDDLGym AST)
    reader = RDDLReader(str(domain_path), str(instance_path))
    parser = RDDLParser(lexer=None, verbose=False)
    parser.build()
    return parser.parse(reader.rddltxt)


def _groundings(model: RDDLLiftedModel, fluents: dict) -> tuple[list[str], list[str]]:
    """``(our names, pyRDDLGym grounded names)`` of every grounding of the lifted ``fluents``, in model order."""
    ours, theirs = [], []
    for var in fluents:
        for objects in model.ground_types(model.variable_params[var]):
            ours.append(ground_name(var, objects))
            theirs.append(RDDLPlanningModel.ground_var(var, objects))
    return ours, theirs


class PyRDDLGymOracle:
    """pyRDDLGym's view of one instance: names, initial state, and batched sampling of (state, action) pairs."""

    def __init__(self, domain_path: str | Path, instance_path: str | Path) -> None:
        self.domain_path, self.instance_path = Path(domain_path), Path(instance_path)
        # Two parses: pyRDDLGym's tracer writes ids into the expression objects, so the lifted reference simulator
        # must not share them with the grounded model (tracing one would corrupt the other's cache).
        self.lifted = RDDLLiftedModel(_parse(self.domain_path, self.instance_path))
        ast = _parse(self.domain_path, self.instance_path)
        for var in list(self.lifted.state_fluents) + list(self.lifted.action_fluents):
            if self.lifted.variable_ranges[var] != "bool":
                raise OracleError(f"fluent {var} has range {self.lifted.variable_ranges[var]}; only bool is supported")
        self.state_names, self._state_keys = _groundings(self.lifted, self.lifted.state_fluents)
        self.action_names, self._action_keys = _groundings(self.lifted, self.lifted.action_fluents)
        grounded = RDDLGrounder(ast).ground()
        grounded.policy = None  # pyRDDLGym 2.7's grounder leaves {} here, which its tracer cannot read
        self._sim = _BatchedSimulator(grounded, rng=np.random.default_rng(0))
        self._grounded = grounded
        for cpf, expr, _ in self._sim.cpfs:
            _check_batch_safe(expr, f"CPF {cpf}")
        _check_batch_safe(grounded.reward, "reward")
        primed = {n for n in _pvar_names(grounded.reward) if n.endswith(RDDLPlanningModel.NEXT_STATE_SYM)}
        if primed or grounded.interm_fluents or grounded.derived_fluents:
            raise OracleError("the reward may depend on s_{t+1} or on intermediate fluents; not supported")
        missing = set(self._state_keys) - set(grounded.next_state)
        if missing:
            raise OracleError(f"grounded model has no next-state CPF for {sorted(missing)[:3]}")
        self.init_state = np.array([bool(self._sim.init_values[k]) for k in self._state_keys])
        self.horizon = int(self.lifted.horizon)
        self.discount = float(self.lifted.discount)
        self.max_nondef_actions = int(self.lifted.max_allowed_actions)

    # ------------------------------------------------------------------------------------------- names
    @staticmethod
    def _columns(mine: list[str], names: tuple[str, ...] | list[str], what: str) -> np.ndarray:
        position = {n: k for k, n in enumerate(mine)}
        unknown = [n for n in names if n not in position]
        if unknown or len(names) != len(mine):
            raise OracleError(f"{what} names differ from pyRDDLGym's: unknown {unknown[:3]}, "
                              f"{len(names)} given for {len(mine)}")
        return np.array([position[n] for n in names], dtype=np.int64)

    def state_columns(self, names: tuple[str, ...] | list[str]) -> np.ndarray:
        """``cols`` such that ``oracle_state[:, cols]`` is in the order of ``names`` (a permutation of ours)."""
        return self._columns(self.state_names, names, "state")

    def action_columns(self, names: tuple[str, ...] | list[str]) -> np.ndarray:
        return self._columns(self.action_names, names, "action")

    # ---------------------------------------------------------------------------------------- sampling
    def sample(self, states: np.ndarray, actions: np.ndarray, n_samples: int,
               rng: np.random.Generator) -> Estimate:
        """Sample ``n_samples`` next states for each pair: ``states (P, n_state)`` and ``actions (P, n_action)``,
        boolean, columns in the oracle's name order."""
        states = np.asarray(states, dtype=bool)
        actions = np.asarray(actions, dtype=bool)
        if states.ndim != 2 or states.shape[1] != len(self.state_names):
            raise OracleError(f"states must have shape (P, {len(self.state_names)}), got {states.shape}")
        if actions.shape != (states.shape[0], len(self.action_names)):
            raise OracleError(f"actions must have shape ({states.shape[0]}, {len(self.action_names)}), "
                              f"got {actions.shape}")
        if n_samples < 1:
            raise OracleError("n_samples must be positive")
        per_chunk = max(1, MAX_BATCH // n_samples)
        parts = [self._sample_chunk(states[k:k + per_chunk], actions[k:k + per_chunk], n_samples, rng)
                 for k in range(0, states.shape[0], per_chunk)]
        return Estimate(counts=np.concatenate([p[0] for p in parts]), n_samples=n_samples,
                        reward=np.concatenate([p[1] for p in parts]),
                        reward_spread=np.concatenate([p[2] for p in parts]))

    def _sample_chunk(self, states: np.ndarray, actions: np.ndarray, n_samples: int,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sim = self._sim
        batch = states.shape[0] * n_samples
        sim.batch, sim.rng = batch, rng
        subs = dict(sim.init_values)
        for col, key in enumerate(self._state_keys):
            subs[key] = np.repeat(states[:, col], n_samples)
        for col, key in enumerate(self._action_keys):
            subs[key] = np.repeat(actions[:, col], n_samples)
        for cpf, expr, dtype in sim.cpfs:
            value = np.broadcast_to(np.asarray(sim._sample(expr, subs)), (batch,))
            RDDLSimulator._check_type(value, dtype, cpf, expr)
            subs[cpf] = value
        nxt = self._grounded.next_state
        counts = np.stack([subs[nxt[key]].reshape(-1, n_samples).sum(axis=1) for key in self._state_keys], axis=1)
        reward = np.broadcast_to(np.asarray(sim._sample(self._grounded.reward, subs), dtype=float), (batch,))
        reward = reward.reshape(-1, n_samples)
        return counts.astype(np.int64), reward[:, 0].copy(), reward.max(axis=1) - reward.min(axis=1)

    def legal(self, action: np.ndarray) -> bool:
        """Whether pyRDDLGym's action preconditions (evaluated at the initial state) accept ``action`` (a boolean
        vector in the oracle's name order) and it sets at most ``max_nondef_actions`` fluents."""
        sim = RDDLSimulator(self.lifted, rng=np.random.default_rng(0))
        sim.reset()
        grounded_action = {key: True for key, on in zip(self._action_keys, action, strict=True) if on}
        prepared = sim.prepare_actions_for_sim(grounded_action)
        return int(np.sum(action)) <= self.max_nondef_actions and bool(
            sim.check_action_preconditions(prepared, silent=True))

    # ------------------------------------------------------------------------ lifted reference (slow)
    def lifted_counts(self, state: np.ndarray, action: np.ndarray, n_samples: int,
                      rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """pyRDDLGym's ordinary lifted ``RDDLSimulator.step``, one sample at a time: ``(counts (n_state,), reward)``.

        ``state``/``action``: boolean vectors in the oracle's name order.
        """
        sim = RDDLSimulator(self.lifted, rng=rng)
        sim.reset()
        grounded_action = {key: True for key, on in zip(self._action_keys, action, strict=True) if on}
        prepared = sim.prepare_actions_for_sim(grounded_action)
        counts = np.zeros(len(self._state_keys), dtype=np.int64)
        rewards = set()
        for _ in range(n_samples):
            sim.subs = dict(sim.init_values)
            for key, value in zip(self._state_keys, state, strict=True):
                var, objects = RDDLPlanningModel.parse_grounded(key)
                tensor = np.array(sim.subs[var], copy=True)
                tensor[self.lifted.object_indices(objects)] = bool(value)
                sim.subs[var] = tensor
            obs, reward, _ = sim.step({k: np.copy(v) for k, v in prepared.items()})
            counts += np.array([bool(obs[key]) for key in self._state_keys])
            rewards.add(float(reward))
        if len(rewards) != 1:
            raise OracleError(f"lifted reward varies over samples: {sorted(rewards)[:3]}")
        return counts, rewards.pop()
