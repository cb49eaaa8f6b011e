"""The most-likely-outcome determinization of a FactoredMDP, searched breadth first (the idea of PROST's IDS heuristic).

In the determinization every next-state variable takes its most probable value given (parents, action) (ties go to
the lowest value), so a state and an action have one successor. Intermediate variables (``FactoredMDP.intermediates``)
are computed first, in index order, each at its likeliest value given its parents and the action (the value of a
deterministic row), and the rewards and transitions read that extended state: the determinization of the MDP with
its deterministic intermediates folded into the tables that read them.

``Determinization.search`` expands a batch of root states to a fixed depth ``d``: layer ``j`` holds the distinct
states reachable in ``j`` deterministic steps (from any root; duplicates are merged, which keeps the layers of
navigation- or crossing-like instances tiny), every layer is expanded with every flat action in one gather, and the
values are backed up by

    Q_j(x, a) = R(x, a) + V_{j+1}(succ(x, a)),    V_j(x) = max_a Q_j(x, a),    V_d = 0,

so ``q`` is the optimal ``d``-step return of the determinized MDP from every root and first action. The search also
returns the smallest and largest immediate reward met anywhere in each root's determinized tree (a cheap necessary
condition for a reward lock, see ``planner.agents.reward_lock``).

``max_depth`` picks the depth of an instance once, deterministically: the deepest search whose expansion work
(layer size x actions x tables) stays within a budget, from a batch of roots together or (``per_root``) from each of
them alone; ``training_states`` gives seeded roots that look like play (random and near-greedy episodes), so a depth
chosen on them bounds the work of a search from the states the planner meets, not only from the initial state (where
sysadmin's layers stay one state deep while a state with a few computers down branches on every reboot). A search
also stops deepening at ``SEARCH_WORK_CAP`` (a memory bound that the chosen depths leave far away on the IPPC 2011
instances), so a heuristic value is a pure function of (state, depth) and can be cached across decisions and
episodes except where that cap binds.

Arrays: states are ``(B, n)`` of ``state_dtype(mdp)``; rewards and Q-values ``(B, N_a)``; transition rows
``(B, n, N_a)`` index ``mdp.stacked_transitions.values``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.dynamics import StackedTables
from planner.mdp import FactoredMDP
from planner.simulator import Simulator

# The fixed cost of a search layer (about a dozen numpy calls) in units of table entries, so that a deep search over
# tiny layers is not taken as free.
LAYER_WORK = 2000
# The most work (layer states x actions x tables, summed over the layers) one search call may spend: about 8 bytes
# of transition rows per unit at its largest layer, so at most a few hundred MB.
SEARCH_WORK_CAP = 1 << 25
TRAINING_GREEDY_EPSILON = 0.3


def state_dtype(mdp: FactoredMDP) -> np.dtype:
    """The compact integer type of states in search structures (uint8 unless a variable has more than 256 values)."""
    return np.dtype(np.uint8) if int(mdp.cardinality.max(initial=2)) <= 256 else np.dtype(np.int32)


def unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of ``rows`` (X, n): ``(first index of each distinct row (U,), inverse (X,))``."""
    contiguous = np.ascontiguousarray(rows)
    keys = contiguous.view(np.dtype((np.void, contiguous.dtype.itemsize * contiguous.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return first, inverse.ravel()


@dataclass(frozen=True)
class Expansion:
    """One batch of states expanded with every flat action: ``rewards`` (B, N_a) = R(s, a); ``rows`` (B, D, N_a) the
    table rows of the D action-dependent transitions (``Determinization.dependent``: their table reads the action, or
    an intermediate that does) and ``fixed`` (B, n - D) those of the others, so ``canonical[rows]`` tells which
    actions have the same next-state distribution."""

    rewards: np.ndarray
    rows: np.ndarray
    fixed: np.ndarray


@dataclass(frozen=True)
class SearchResult:
    """A determinized search of ``depth`` steps from B roots: ``expansion`` of the roots, ``q`` (B, N_a) the
    determinized ``depth``-step Q-values, ``reward_min`` / ``reward_max`` (B,) the extreme immediate rewards met in
    each root's determinized tree (every action at every layer)."""

    depth: int
    expansion: Expansion
    q: np.ndarray
    reward_min: np.ndarray
    reward_max: np.ndarray


def back_up(expansion: Expansion, layer_rewards: list[np.ndarray], layer_links: list[np.ndarray]) -> SearchResult:
    """The search result of a breadth-first layering: ``layer_rewards[d]`` (L_d, N_a) the rewards of layer d's
    states, ``layer_links[d]`` (L_d, N_a) the position in layer d + 1 of each (state, action)'s successor; the roots'
    ``expansion`` is layer 0's. Backward induction over the layers gives the roots' q (B, N_a) and the least and
    largest reward in each root's tree."""
    value = layer_rewards[-1].max(axis=1)
    low, high = layer_rewards[-1].min(axis=1), layer_rewards[-1].max(axis=1)
    q = layer_rewards[-1]
    for j in range(len(layer_rewards) - 2, -1, -1):
        links = layer_links[j]
        q = layer_rewards[j] + value[links]
        value = q.max(axis=1)
        low = np.minimum(layer_rewards[j].min(axis=1), low[links].min(axis=1))
        high = np.maximum(layer_rewards[j].max(axis=1), high[links].max(axis=1))
    return SearchResult(depth=len(layer_rewards), expansion=expansion, q=q, reward_min=low, reward_max=high)


class Determinization:
    """The most-likely-outcome model of one MDP: per transition row its likeliest value and a canonical id (rows with
    identical distributions share the id). Tables that do not read the action (one action class) are looked up once
    per state, not once per (state, action)."""

    def __init__(self, mdp: FactoredMDP) -> None:
        self.mdp = mdp
        self.dtype = state_dtype(mdp)
        tables = mdp.stacked_transitions
        values = tables.values
        self.likeliest = values.argmax(axis=1).astype(self.dtype)                      # (rows,)
        if len(values):
            _, canonical = np.unique(values, axis=0, return_inverse=True)
            self.canonical = canonical.ravel().astype(np.int64)
        else:
            self.canonical = np.zeros(0, dtype=np.int64)
        self._intermediates = _Intermediates(mdp) if mdp.intermediates else None
        reads = self._intermediates.reads_dependent if self._intermediates else (lambda parents: False)
        dependent = np.array([tr.n_classes > 1 or reads(tr.parents) for tr in mdp.transitions], dtype=bool)
        self.dependent = np.flatnonzero(dependent)                                       # (D,)
        self.independent = np.flatnonzero(~dependent)
        self._transitions = tables
        rewards = mdp.stacked_rewards
        reward_dependent = np.array([term.n_classes > 1 or reads(term.parents) for term in mdp.rewards], dtype=bool)
        self._reward_values = rewards.values[:, 0]
        self._rewards = rewards
        self._reward_dependent = np.flatnonzero(reward_dependent)
        self._reward_independent = np.flatnonzero(~reward_dependent)
        if self._intermediates:
            self._transition_links = self._intermediates.links(tables, self.dependent)
            self._reward_links = self._intermediates.links(rewards, self._reward_dependent)

    def expand(self, states: np.ndarray, transitions: bool = True) -> Expansion:
        """Rewards and (unless ``transitions`` is False) transition rows of every state in ``states`` (B, n) under
        every flat action. With intermediates, the rows are those of the extended states of the determinization
        (every intermediate at its likeliest value, ``_Intermediates``)."""
        b, n_a = states.shape[0], self.mdp.n_actions
        if self._intermediates:
            extended, per_action = self._intermediates.extend(states)              # (B, n + m), (B, N_a, m)
        else:
            extended, per_action = states, None
        base = self._rewards.batch_rows(extended)                                     # (B, m_r)
        rewards = np.zeros((b, n_a))
        if self._reward_independent.size:
            rows = base[:, self._reward_independent] + self._rewards.class_of[self._reward_independent, 0]
            rewards += self._reward_values[rows].sum(axis=1)[:, None]
        if self._reward_dependent.size:
            rows = base[:, self._reward_dependent, None] + self._rewards.class_of[self._reward_dependent][None]
            if per_action is not None:
                _add_links(rows, per_action, self._reward_links)
            rewards += self._reward_values[rows].sum(axis=1)
        if not transitions:
            return Expansion(rewards=rewards, rows=np.zeros((b, 0, n_a), dtype=np.int64),
                             fixed=np.zeros((b, 0), dtype=np.int64))
        base = self._transitions.batch_rows(extended)                                     # (B, n)
        rows = base[:, self.dependent, None] + self._transitions.class_of[self.dependent][None]
        if per_action is not None:
            _add_links(rows, per_action, self._transition_links)
        fixed = base[:, self.independent] + self._transitions.class_of[self.independent, 0]
        return Expansion(rewards=rewards, rows=rows, fixed=fixed)

    def successors(self, expansion: Expansion) -> np.ndarray:
        """The determinized successor of every (state, action): (B, N_a, n)."""
        b, _, n_a = expansion.rows.shape
        succ = np.empty((b, n_a, self.mdp.n_states), dtype=self.dtype)
        succ[:, :, self.dependent] = self.likeliest[expansion.rows].transpose(0, 2, 1)
        succ[:, :, self.independent] = self.likeliest[expansion.fixed][:, None, :]
        return succ

    @property
    def work_per_state(self) -> int:
        """The work units of expanding one state with every action (actions x (transition + reward tables)). The
        intermediates are not counted, so an instance whose CPFs were decomposed gets the depth of its whole
        compilation (and the same search)."""
        return self.mdp.n_actions * (self.mdp.n_states + len(self.mdp.rewards))

    def _layers(self, states: np.ndarray, depth: int, work: int | None = None
                ) -> tuple[Expansion, list[np.ndarray], list[np.ndarray]]:
        """The roots' expansion, the rewards (U_j, N_a) of every layer j < ``depth`` and the links (U_j, N_a) from
        layer j to the positions of the successors in layer j + 1; fewer layers (at least one) if the next layer
        would take the search's work (see ``max_depth``) past ``work`` (default ``SEARCH_WORK_CAP``)."""
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        layer = np.asarray(states, dtype=self.dtype)
        root_expansion = expansion = self.expand(layer)             # the roots' rows are wanted even at depth 1
        layer_rewards, layer_links = [expansion.rewards], []
        spent = layer.shape[0] * self.work_per_state + LAYER_WORK
        for j in range(1, depth):
            succ = self.successors(expansion).reshape(-1, layer.shape[1])
            first, inverse = unique_rows(succ)
            spent += first.size * self.work_per_state + LAYER_WORK
            if spent > (SEARCH_WORK_CAP if work is None else work):
                break
            layer_links.append(inverse.reshape(layer.shape[0], -1))
            layer = succ[first]
            expansion = self.expand(layer, transitions=j < depth - 1)
            layer_rewards.append(expansion.rewards)
        return root_expansion, layer_rewards, layer_links

    def search(self, states: np.ndarray, depth: int) -> SearchResult:
        """Breadth-first search of the determinization, ``depth`` >= 1 steps from every root of ``states`` (B, n);
        the result's ``depth`` is smaller where ``SEARCH_WORK_CAP`` stopped it."""
        root_expansion, layer_rewards, layer_links = self._layers(states, depth)
        return back_up(root_expansion, layer_rewards, layer_links)

    def values(self, states: np.ndarray, depth: int) -> np.ndarray:
        """The determinized optimal values of every root of ``states`` (B, n) for 1 .. ``depth`` steps: (depth, B),
        from one forward search (row d-1 backs up the first d layers); ``ValueError`` if ``SEARCH_WORK_CAP`` stops
        it (callers choose ``depth`` with ``max_depth`` on the same roots, far below the cap)."""
        _, layer_rewards, layer_links = self._layers(states, depth)
        if len(layer_rewards) < depth:
            raise ValueError(f"a determinized search of depth {depth} from {len(states)} roots exceeds "
                             f"SEARCH_WORK_CAP ({SEARCH_WORK_CAP} units)")
        out = np.empty((depth, np.asarray(states).shape[0]))
        for d in range(1, depth + 1):
            value = layer_rewards[d - 1].max(axis=1)
            for j in range(d - 2, -1, -1):
                value = (layer_rewards[j] + value[layer_links[j]]).max(axis=1)
            out[d - 1] = value
        return out

    def max_depth(self, work: int, limit: int, roots: np.ndarray | None = None, per_root: bool = False) -> int:
        """The deepest search (1 .. ``limit``) from ``roots`` (B, n) (default: the initial state) whose expansion work,
        the sum over layers of states x actions x (transition + reward tables) plus ``LAYER_WORK`` per layer (the
        fixed cost of a layer's numpy calls), stays within ``work`` (at least depth 1): from all roots together, or
        with ``per_root`` from each root alone (the smallest such depth over the roots)."""
        layer = np.asarray(self.mdp.init_state if roots is None else roots, dtype=self.dtype).reshape(-1,
                                                                                                     self.mdp.n_states)
        if per_root:
            depth = limit
            for root in layer:
                depth = self.max_depth(work, depth, root[None])        # a root can only lower the depth
                if depth == 1:
                    break
            return depth
        return len(self._layers(layer, limit, work)[1])


class _Intermediates:
    """The intermediates of the determinization: each at its likeliest value given its parents and the action (the
    value of a deterministic row; the most probable one, ties to the lowest, of a stochastic row). An intermediate is
    *action-dependent* when its table reads the action or it reads an action-dependent intermediate; the others are
    computed once per state, the dependent ones once per (state, action). A table that reads a dependent
    intermediate gets, per flat action, its row at the state's extension (dependent intermediates 0) plus
    ``value x stride`` for each dependent intermediate it reads (``links``)."""

    def __init__(self, mdp: FactoredMDP) -> None:
        self.n, self.m, self.n_actions = mdp.n_states, mdp.n_intermediates, mdp.n_actions
        self.tables = mdp.stacked_intermediates
        self.likeliest = self.tables.values.argmax(axis=1).astype(np.int64)            # (rows,)
        dependent = np.zeros(self.m, dtype=bool)
        for j, tr in enumerate(mdp.intermediates):                                     # index order is topological
            dependent[j] = tr.n_classes > 1 or self._reads(dependent, tr.parents)
        self.dependent = dependent
        self.independent_order = np.flatnonzero(~dependent)
        self.dependent_order = np.flatnonzero(dependent)
        self.own_links = [self._links_of(self.tables, j) for j in range(self.m)]

    def _reads(self, dependent: np.ndarray, parents: tuple[int, ...]) -> bool:
        return any(p >= self.n and dependent[p - self.n] for p in parents)

    def reads_dependent(self, parents: tuple[int, ...]) -> bool:
        """Whether a table with ``parents`` (extended indices) reads an action-dependent intermediate."""
        return self._reads(self.dependent, parents)

    def _links_of(self, tables: StackedTables, t: int) -> list[tuple[int, int]]:
        """(intermediate j, stride) for every action-dependent intermediate that table ``t`` of ``tables`` reads."""
        return [(int(p) - self.n, int(stride)) for p, stride in zip(tables.parent_index[t], tables.strides[t],
                                                                     strict=True)
                if self.n <= p < self.n + self.m and self.dependent[p - self.n]]

    def links(self, tables: StackedTables, selected: np.ndarray) -> list[tuple[int, int, int]]:
        """(position in ``selected``, intermediate j, stride) of every dependent intermediate the ``selected``
        tables (D,) of ``tables`` read."""
        return [(k, j, stride) for k, t in enumerate(selected) for j, stride in self._links_of(tables, int(t))]

    def extend(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The determinized extension of ``states`` (B, n): ``(B, n + m)`` with the action-independent intermediates
        (the dependent ones 0), and ``(B, N_a, m)`` the dependent ones under every flat action (the others 0)."""
        n, t = self.n, self.tables
        b = states.shape[0]
        extended = np.zeros((b, n + self.m + 1), dtype=np.int64)           # the last slot: the padding's constant 0
        extended[:, :n] = states
        for j in self.independent_order:
            row = t.offsets[j] + (extended[:, t.parent_index[j]] * t.strides[j]).sum(axis=1) + t.class_of[j, 0]
            extended[:, n + j] = self.likeliest[row]
        per_action = np.zeros((b, self.n_actions, self.m), dtype=np.int64)
        for j in self.dependent_order:
            row = (t.offsets[j] + (extended[:, t.parent_index[j]] * t.strides[j]).sum(axis=1))[:, None] \
                + t.class_of[j][None, :]                                                  # (B, N_a)
            for i, stride in self.own_links[j]:
                row += per_action[:, :, i] * stride
            per_action[:, :, j] = self.likeliest[row]
        return extended[:, :-1], per_action


def _add_links(rows: np.ndarray, per_action: np.ndarray, links: list[tuple[int, int, int]]) -> None:
    """Add to ``rows`` (B, D, N_a) the rows' offsets of the dependent intermediates ``per_action`` (B, N_a, m) that
    the tables read (``links``: (position in D, intermediate, stride)), in place."""
    for k, j, stride in links:
        rows[:, k, :] += per_action[:, :, j] * stride


def training_states(det: Determinization, episodes: int, limit: int, rng: np.random.Generator) -> np.ndarray:
    """Distinct states (B, n) of ``episodes`` seeded episodes (simulator seed = episode index; at most ``limit``, a
    subsample drawn with ``rng``): even episodes uniformly random, odd ones greedy in the three-step determinization
    with probability 1 - ``TRAINING_GREEDY_EPSILON`` (``rng`` draws the actions and breaks the ties)."""
    mdp = det.mdp
    seen = [np.asarray(mdp.init_state, dtype=det.dtype)]
    for e in range(episodes):
        sim = Simulator(mdp, e)
        state = sim.reset()
        for t in range(mdp.horizon - 1):
            legal = mdp.legal_mask(state) if mdp.legality else None  # the simulator refuses illegal actions
            if e % 2 and rng.random() >= TRAINING_GREEDY_EPSILON:
                q = det.search(state[None].astype(det.dtype), min(3, mdp.horizon - t)).q[0]
                q = q if legal is None else np.where(legal, q, -np.inf)
                action = int(rng.choice(np.flatnonzero(q >= q.max() - 1e-9)))
            else:
                action = int(rng.integers(mdp.n_actions)) if legal is None else int(rng.choice(np.flatnonzero(legal)))
            state, _ = sim.step(state, action, t)
            seen.append(state.astype(det.dtype))
    stacked = np.stack(seen)
    distinct = stacked[np.sort(unique_rows(stacked)[0])]
    if len(distinct) > limit:
        distinct = distinct[np.sort(rng.choice(len(distinct), limit, replace=False))]
    return distinct
