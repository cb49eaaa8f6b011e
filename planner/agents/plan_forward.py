"""The product-approximation forward pass of ``planner.agents.marginals`` for deterministic action sequences.

When every batch element takes one flat action (CSVI's sampled action sequences), each factor reads one action class
per element, so contracting the whole table (all K classes) and then weighting the classes does K times the work
needed. Here every group's flat actions are grouped by their *signature*, the class each factor of the group gives
them; the table at a signature's classes, (G, L, R*C'), is cut once per model, and a step contracts each signature's
batch elements with its table only (when a batch holds more signatures than the group has classes, the whole table
once and a per-element selection of the class is cheaper). Parent joints come from ``planner.agents.joints``. The
values are those of ``ForwardModel.step`` and ``expected_reward`` with one-hot action distributions, up to rounding.

``branch`` gives the step from a batch of marginals under every flat action at once: one contraction of the whole
table per distinct marginal, then the per-action selection of its classes.

``final`` terms (a leaf value, ``planner.agents.leaf``) are reward terms read at the last step only: ``last=True``
adds them to ``expected_reward`` and ``branch``.

Arrays: flattened marginals ``flat`` (n*C, B), the batch last and contiguous (``planner.agents.marginals`` keeps
(B, n, C)); flat actions ``actions`` (B,) int; C' is max(card, 1) (1 for reward terms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.agents.joints import JointGroup
from planner.agents.marginals import ForwardModel, _flat_marginals, _Group
from planner.mdp import RewardTerm


@dataclass(frozen=True)
class _PlanGroup:
    """One group of ``ForwardModel`` prepared for deterministic actions: ``joints`` contracts it; ``of_action``
    (N_a,) gives each flat action's signature, ``classes`` (U, G) the class of each factor under signature u, and
    ``tables`` (U, G, R*C', L) the transposed table at those classes."""

    joints: JointGroup
    of_action: np.ndarray
    classes: np.ndarray
    tables: np.ndarray

    @classmethod
    def build(cls, group: _Group, n_values: int) -> _PlanGroup:
        g, left, k = group.size, group.left_size, group.n_classes
        per_action = group.classes.reshape(-1, g, k).argmax(axis=2)                           # (N_a, G)
        classes, of_action = np.unique(per_action, axis=0, return_inverse=True)
        table = group.table.reshape(g, left, group.right_size, k, max(group.card, 1))
        rows = np.arange(g)
        tables = np.stack([np.ascontiguousarray(np.swapaxes(table[rows, :, :, sig, :].reshape(g, left, -1), 1, 2))
                           for sig in classes])
        return cls(JointGroup.build(group, n_values), of_action.reshape(-1), classes, tables)

    @property
    def group(self) -> _Group:
        return self.joints.group

    def mixed(self, flat: np.ndarray, table_t: np.ndarray | None = None) -> np.ndarray:
        """(G, W, B): ``table_t`` (G, R*W, L; default every class) summed over the parents' joint of ``flat``."""
        return self.joints.mixed(flat, table_t)


class PlanForwardModel:
    """Steps and expected rewards of one ``ForwardModel`` under deterministic flat actions, on flattened marginals
    ``flat`` (n*C, B), the batch last and contiguous (so that a factor's parent rows are read in one piece)."""

    def __init__(self, model: ForwardModel, final: tuple[RewardTerm, ...] = ()) -> None:
        self.model = model
        self.transitions = [_PlanGroup.build(g, model.n_values) for g in model.transition_groups]
        self.rewards = [_PlanGroup.build(g, model.n_values) for g in model.reward_groups]
        self.final = [_PlanGroup.build(g, model.n_values) for g in model.final_groups(final)] if final else []
        self.shape = (model.mdp.n_states, model.n_values)

    def point(self, state: np.ndarray) -> np.ndarray:
        """(n*C, 1): the delta marginals of a known state."""
        return np.ascontiguousarray(_flat_marginals(self.model.point_marginals(state)))

    @staticmethod
    def _chosen(plan: _PlanGroup, flat: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(G, C', B): each factor's table summed over its parents' joint at the class of each element's action,
        for ``flat`` (n*C, B|1)."""
        group = plan.group
        ids = plan.of_action[actions]
        present = np.flatnonzero(np.bincount(ids, minlength=plan.classes.shape[0]))
        if flat.shape[1] == 1 or present.size > group.n_classes:
            # one marginal, or more signatures than classes: contract every class once, then select
            mixed = plan.mixed(flat).reshape(group.size, group.n_classes, max(group.card, 1), -1)
            chosen = plan.classes[ids].T[:, None, :]                                          # (G, 1, B)
            result = np.array(np.broadcast_to(mixed[:, 0], chosen.shape[:1] + mixed.shape[2:3] + chosen.shape[2:]))
            for k in range(1, group.n_classes):
                np.copyto(result, mixed[:, k], where=chosen == k)
            return result
        result = np.empty((group.size, max(group.card, 1), actions.shape[0]))
        for u in present:
            members = np.flatnonzero(ids == u)
            result[:, :, members] = plan.mixed(flat[:, members], plan.tables[u])
        return result

    def step(self, flat: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The next marginals (n*C, B) from ``flat`` (n*C, B|1) under ``actions`` (B,)."""
        nxt = np.zeros(self.shape + (actions.shape[0],))
        for plan in self.transitions:
            nxt[plan.group.outputs, :plan.group.card] = self._chosen(plan, flat, actions)
        return nxt.reshape(-1, actions.shape[0])

    def expected_reward(self, flat: np.ndarray, actions: np.ndarray, last: bool = False) -> np.ndarray:
        """E[R(s_t, a_t)] (B,) under the product of ``flat`` (n*C, B|1) and ``actions`` (B,); with ``last``, plus
        the final terms."""
        total = np.zeros(actions.shape[0])
        for plan in self.rewards + self.final if last else self.rewards:
            total += self._chosen(plan, flat, actions).sum(axis=(0, 1))
        return total

    def branch(self, flat: np.ndarray, last: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """From ``flat`` (n*C, S) under every flat action: the expected rewards (S, N_a; with ``last``, plus the
        final terms) and the next marginals (n*C, S*N_a), element s*N_a + a for sequence s and action a."""
        n_seq, n_a = flat.shape[1], self.model.mdp.n_actions
        rewards = np.zeros((n_seq, n_a))
        nxt = np.zeros(self.shape + (n_seq, n_a))
        for plans, is_reward in ((self.rewards + self.final if last else self.rewards, True),
                                 (self.transitions, False)):
            for plan in plans:
                group = plan.group
                out = max(group.card, 1)
                mixed = plan.mixed(flat).reshape(group.size, group.n_classes, out, n_seq)
                chosen = mixed[np.arange(group.size)[:, None, None, None],
                               plan.classes[plan.of_action].T[:, None, None, :],
                               np.arange(out)[None, :, None, None], np.arange(n_seq)[None, None, :, None]]
                if is_reward:                                                                 # (G, 1, S, N_a)
                    rewards += chosen.sum(axis=(0, 1))
                else:
                    nxt[group.outputs, :group.card] = chosen
        return rewards, nxt.reshape(-1, n_seq * n_a)
