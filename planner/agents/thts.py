"""THTS: trial-based heuristic tree search over the whole remaining horizon (Keller and Helmert 2013; PROST).

The search graph has decision nodes ``(state, k)`` (k = steps left; transpositions share one node) and one chance
node per (decision node, representative action). Actions with the same next-state distribution as another action of
larger (or equal, lower index) immediate reward are folded into that representative: their futures are identical, so
``Q(s, a) = Q(s, rep) - R(s, rep) + R(s, a)`` exactly and the search never branches on them (PROST's reasonable-action
pruning).

A trial walks from the root: UCB1 picks an unsolved action (PROST's rule: the least visited one when the visit counts
drift apart by more than 50x, else ``Q + C sqrt(log N / n)`` with ``C = exploration * |V(s)|``), an outcome is drawn,
and the trial ends as soon as it created new decision nodes (one expansion per trial, PROST's "-ndn 1"), at a solved
node, or at a node with one step left. New nodes are made in batches: a chance node draws ``samples`` successors at
once from its next-state distribution (one vectorized draw), and every distinct new successor is initialized in one
batched call of the heuristic: the ``d``-step value of the most-likely-outcome determinization
(``planner.agents.determinization``), scaled to the ``k`` steps left as ``Q_d * k / d`` (PROST's IDS initialization;
exact when ``d = k``). The depth ``d`` is chosen once per instance: the deepest whose search from each of the initial
state and 64 training states (``determinization.training_states``: 8 seeded episodes, random and near-greedy) stays
within ``heuristic_work`` work units; measured from the initial state alone, sysadmin_5's depth was 20 and one search
from a state with a few computers down took 23 GB. With ``det_table`` (off by default) the determinization is read
from a transposition table of its values at every depth (``planner.agents.determinization_table``: each state's
determinized closure expanded once, for the whole run), at the same depth ``d`` (``det_depth=work``: the same values,
faster) or at ``d = min(max_depth, k)`` (``det_depth=full``: the exact ``k``-step determinized value). On recon_1 the
breadth-first search costs 1.2 ms per root at depth 4 and 59 ms at depth 9; the table takes 0.7 s for the 32,768
states of the initial state's closure, 6 s for the 255,512 of the training states', then about 5 us per root. Where
a closure does not fit in the table, that state is searched breadth first as without it, and where the initial and
training states' closures do not fit, the table is not used. Nodes with one step left are exact (``max_a R``), reward
locks (``planner.agents.reward_lock``) are exact (``k R``), and both are labeled solved.
The lock fixpoint only runs on states whose determinized tree earns one reward and whose actions all have the same
effect (in the IPPC domains every lock is such a state: a robot gone or at its goal).

Backups: a decision node's value is the max of its actions' Q; a chance node's future is the partial Bellman backup
``sum_j p_j V_j / sum_j p_j`` over its distinct successors once they cover its whole distribution (then it is exact and
can be solved), and while they do not, the seen successors' exact share plus the Monte-Carlo average of the draws for
the mass not seen yet, ``sum_j p_j V_j + (1 - sum_j p_j) sum_j n_j V_j / sum_j n_j`` (each draw counted as drawn, as
in MaxMC; measured on game_of_life_1, 5 paired episodes at 0.5 s: +3.6 per episode over the plain Monte-Carlo
average, better in every episode). A covered chance node draws its next outcome among its unsolved successors in
proportion to their probabilities; an uncovered one takes its next pre-drawn sample. A node is solved when every
action is; a solved root ends the decision.

Options that reduce the noise of sampled chance nodes (off by default): with ``common_draws`` every chance node of a
decision node draws its j-th sample from the same uniforms (common random numbers; on sysadmin_5, where a failure
is independent of the action, the actions' sampled successors then differ only in what the actions change; each
chance node's draws stay independent and identically distributed); with ``prior_visits`` the heuristic's value of a
chance node counts as that many draws in its Monte-Carlo average (PROST's initial visits), until its successors cover
its distribution. ``heuristic=auto`` takes ARollout's value where the determinization's depth (set by
``heuristic_work``) is below ``auto_depth``, else the determinization (sysadmin_5: depth 2, ARollout's 9 steps
play at ARollout's level; elevators_5: depth 3, the rollout's random policy loses about 24 per episode).
``heuristic=select`` measures instead of thresholding: each heuristic's greedy policy (the action of largest
heuristic Q, ties to the lowest) plays ``select_episodes`` seeded episodes, and the rollout is taken only where it
scores more. On traffic_1 the determinization (depth 3) values almost every action of almost every state alike (no
car arrives in the likeliest outcome, and a lone car costs nothing), so its greedy policy scores -53.8 against the
rollout's -4.8; on elevators_5 both score alike and the determinization stays. With ``select_guard`` the rollout
is taken only where the determinization is also uninformative, its depth below ``auto_depth`` or its greedy policy
no better than noop or random in the same episodes (traffic's determinization plays noop exactly): on
skill_teaching 5 and 10 the rollout's greedy policy scores more (-109 against -133 on skill_teaching_5), but THTS
with it loses far more to the optimum than with the determinization (regret 105 against 64, and 90 against 22 on
skill_teaching_10, 5 episodes each), so there the guard keeps the determinization.
With ``rollout_policy=plan`` (off by default) the rollout's steps after its first follow a plan instead of uniformly
random actions: at each decision SOGBOFA's gradient ascent (``planner.agents.sogbofa``, ``plan_updates`` updates,
warm-started from the previous decision's plan) optimizes the open-loop action marginals of ``rollout_depth`` steps
from the root, and a node d steps below the root continues its rollout with the plan's steps d + 1, d + 2, ...
(uniform past the plan's end); ``rollout_policy=rounded`` makes the plan deterministic first (the best by the forward
pass of its rounded restarts and the constant plans, SOGBOFA's polish seeds). The plan's CPU counts in the decision's
budget, and since the rollout values then depend on the decision, their cache is keyed by the steps left and emptied
at every decision (the select heuristic still compares the uniform rollout's greedy policy). Measured on traffic_1
with the competition preset (session 14, evaluation seeds): rounded -2.97 in 30 episodes, paired +0.23 +- 0.37 over
the uniform rollout and +0.03 +- 0.47 over sogbofa@9; the unrounded marginals -3.70 in 10 (uniform -3.60 there).

The rollout's cost per new node is every flat action's ``depth - 1`` steps of the forward pass, so with many actions
and large tables one batch of new nodes can outlast a decision's budget: ippc2018 chromatic_dice_1 (800 flat actions,
1.8M table entries per step) spent 1.3 CPU s per node at depth 9, and its decisions took 6 CPU s (median, max 14)
of their 0.9. ``rollout_work`` caps that work (flat actions x steps after the first x ``ForwardModel.step_work``;
default 10^8, about 11 ms at chromatic_dice_1's 1.1e-10 CPU s per unit): the rollout takes the deepest depth up to
``rollout_depth`` within it, and where not even two steps fit, the rewards alone (depth 1, scaled to the steps left
like every heuristic value). On every IPPC 2011 instance the preset's depth 9 is within it (at most 2.2e7,
skill_teaching_10), so no decision there changes; chromatic_dice_1 then decides in 0.90–1.01 CPU s (median; max
0.98–1.43, two runs).

Caching: the graph is kept for the whole episode (the next root is usually already in it; levels with more steps left
than the current decision are dropped), and so are the reward locks found (the detector answers from the locks it
found before, so its answers depend on the episode's history); what is a pure function of a state (rewards, action
representatives, the heuristic at each depth) or of a (state, action) (its next-state distribution and, where it is
enumerated, its successors with their probabilities) is cached across decisions and episodes, and the breadth-first
determinization walks a successor graph kept across searches (``planner.agents.determinization_graph``: each state
it meets is expanded once), so caching never changes a decision. These caches, the batched creation of the nodes'
infos and the tapeless forward pass of the rollout (``marginals._mixed``) are what the throughput rests on
(``bench/thts.py``, issue 12: 1.4x (sysadmin_10) to 4.6x (navigation_1) the trials per CPU second of the code
before them, recon_1 2.3x and traffic_1 1.9x; the same search bit for bit with a trial budget).
Intermediate variables (``FactoredMDP.intermediates``): the determinization computes them at every (state, action)
(``Determinization`` takes the likeliest value of each), a chance node's distribution is ``next_distributions`` of
its (state, action), the rollout heuristic's forward marginals complete them at every step, and the reward-lock
fixpoint closes their possible values. Only deterministic ones are supported: a stochastic intermediate is read by
several next-state variables, whose outcomes are then no product of independent marginals, so such an MDP is refused.

The agent's own generator draws every sample and breaks every tie, so with a trial budget (``trials``) and no time
limit a seeded episode replays exactly. With ``seconds`` (CPU time of the process per decision) or a deadline the
search is anytime: it stops after the trial in flight and recommends the action of largest Q at the root. With
``schedule=linear`` (off by default) a decision with k of the H steps left gets ``seconds * 2k / (H + 1)``: the
episode's total is the flat schedule's, spent where a decision has the most steps to influence (on recon_1 every
decision that the exact optimum tells apart from the search's choice is among the first 15 of 40). ``max_seconds``
caps every decision (the linear schedule's front decisions are clipped to it and the others scaled up,
``planner.agents.schedule.capped_weights``, keeping the total). ``schedule_weights`` tells the competition players and
the daemon the schedule, so that under ``ippc compete`` each decision's share of the time left follows it too.
"""

from __future__ import annotations

import gc
import itertools
import math
import time

import numpy as np

from planner.agents.base import SEED_OPTION, Agent, AgentError, Diagnostics, Option
from planner.agents.determinization import Determinization, Expansion, state_dtype, training_states
from planner.agents.determinization_graph import DeterminizedGraph
from planner.agents.determinization_table import DeterminizedTable
from planner.agents.marginals import ForwardModel
from planner.agents.reward_lock import RewardLockDetector
from planner.agents.schedule import capped_weights, linear_weights
from planner.agents.sogbofa import SogbofaAgent
from planner.mdp import FactoredMDP
from planner.simulator import Simulator

_COVER_TOL = 1e-9
_BALANCE = 50.0
_CACHE_LIMIT = 500_000
_TRANSITION_CACHE_LIMIT = 100_000   # (state, action) transitions kept (about 1 kB each)
_GRAPH_ENTRIES = 1 << 23             # (state, action) entries of the determinization's graph (16 bytes each)
_TRAINING_EPISODES = 8      # seeded episodes whose states set the heuristic's depth (half random, half greedy)
_TRAINING_STATES = 64


class _Info:
    """What a search needs of a state, a pure function of it: ``rewards`` (N_a,), ``rep_of`` (N_a,) the
    representative of each flat action, ``reps`` (R,) the representatives (sorted), ``rep_index`` (N_a,) the position
    of each action's representative in ``reps``; ``rep_rewards`` and ``rep_actions`` the representatives' rewards
    and indices as lists. ``batch_infos`` makes them; with the states' legal actions, only legal representatives are
    listed (all of them in a state where none is legal)."""

    __slots__ = ("rewards", "rep_of", "reps", "rep_index", "rep_rewards", "rep_actions")

    def __init__(self, rewards: np.ndarray, rep_of: np.ndarray, reps: np.ndarray, rep_index: np.ndarray) -> None:
        self.rewards = rewards
        self.rep_of = rep_of
        self.reps = reps
        self.rep_index = rep_index
        self.rep_rewards: list[float] = rewards[reps].tolist()      # plain floats for the hot loops
        self.rep_actions: list[int] = reps.tolist()


def batch_infos(rewards: np.ndarray, rep_of: np.ndarray, legal: np.ndarray | None = None) -> list[_Info]:
    """The ``_Info`` of B states from their ``rewards`` (B, N_a), representatives ``rep_of`` (B, N_a) and legal
    actions ``legal`` (B, N_a) bool (None: all legal), in a few numpy calls for the whole batch."""
    is_rep = rep_of == np.arange(rep_of.shape[1])[None, :]                             # (B, N_a)
    if legal is not None:
        is_rep &= legal | ~legal.any(axis=1, keepdims=True)
    rep_index = np.take_along_axis(np.cumsum(is_rep, axis=1) - 1, rep_of, axis=1)      # (B, N_a)
    reps = np.split(np.nonzero(is_rep)[1], np.cumsum(is_rep.sum(axis=1))[:-1])
    return [_Info(rewards[j], rep_of[j], reps[j], rep_index[j]) for j in range(rep_of.shape[0])]


class _Decision:
    """A decision node ``(state, steps)``: per representative action (lists of length R, plain Python floats: the
    hot loops run on a handful of actions, where lists beat numpy calls) its Q estimate ``q``, visits, chance node
    (None before its first expansion) and solved flag; ``value`` = max q, ``total`` = sum of visits, ``open`` the
    unsolved representatives in order (``solved`` when it is empty), ``key`` the state's bytes."""

    __slots__ = ("state", "key", "steps", "info", "q", "visits", "chances", "csolved", "open", "value", "solved",
                 "total", "blocks")

    def __init__(self, state: np.ndarray, key: bytes, steps: int, info: _Info, q: list[float], solved: bool) -> None:
        self.state = state
        self.key = key
        self.steps = steps
        self.info = info
        self.q = q
        self.visits = [1] * len(q)
        self.total = len(q)
        self.chances: list[_Chance | None] = [None] * len(q)
        self.csolved = [solved] * len(q)
        self.open: list[int] = [] if solved else list(range(len(q)))
        self.value = max(q)
        self.solved = solved
        self.blocks: list[np.ndarray] = []           # with common draws: the uniforms (samples, n) of every draw


class _Transition:
    """What a chance node needs of its (state, action), a pure function of them (cached across chance nodes,
    decisions and episodes): the next-state distribution ``dist`` (n, C), its cumulative ``cdf`` (n, C; computed at
    the first draw) and, where the successor support has at most ``enumerate_outcomes`` states, the enumeration:
    ``outcomes`` (X, n) the distinct successors, their ``keys`` and probabilities ``probs`` (lists of length X),
    ``index`` the position of each key and ``mass`` the probabilities' sum (added in order, as a chance node adds
    them)."""

    __slots__ = ("dist", "cdf", "outcomes", "keys", "probs", "index", "mass")

    def __init__(self, dist: np.ndarray) -> None:
        self.dist = dist
        self.cdf: np.ndarray | None = None
        self.outcomes: np.ndarray | None = None
        self.keys: list[bytes] = []
        self.probs: list[float] = []
        self.index: dict[bytes, int] = {}
        self.mass = 0.0


class _Chance:
    """A chance node: its (state, action)'s ``_Transition`` ``trans`` (the next-state distribution), the distinct
    successors drawn so far (``children``, their probabilities and how often each was drawn; ``unsolved`` the
    unsolved ones in order as of the agent's solve count ``pruned``), the probability mass they cover and the number
    of draws, the pool of drawn samples (child positions) with the number already visited, and the future value
    estimate."""

    __slots__ = ("trans", "children", "index", "probs", "counts", "unsolved", "pruned", "mass", "draws", "pool",
                 "drawn", "future", "solved", "blocks", "prior", "prior_visits")

    def __init__(self, trans: _Transition, prior: float = 0.0, prior_visits: float = 0.0) -> None:
        self.trans = trans
        self.children: list[_Decision] = []
        self.index: dict[bytes, int] = {}
        self.probs: list[float] = []
        self.counts: list[int] = []
        self.unsolved: list[int] = []
        self.pruned = 0
        self.mass = 0.0
        self.draws = 0
        self.pool: list[int] = []
        self.drawn = 0
        self.future = 0.0
        self.solved = False
        self.blocks = 0                              # draws of ``samples`` successors made so far
        self.prior = prior                           # the heuristic's future value, worth ``prior_visits`` draws
        self.prior_visits = prior_visits

    @property
    def covered(self) -> bool:
        return self.mass >= 1.0 - _COVER_TOL

    def open_children(self, solves: int) -> list[int]:
        """The positions of the unsolved children, in order: ``unsolved``, pruned of those solved since unless no
        decision node was solved since (``solves``, the agent's count of nodes solved in backups, is ``pruned``)."""
        if solves != self.pruned:
            children = self.children
            self.unsolved = [j for j in self.unsolved if not children[j].solved]
            self.pruned = solves
        return self.unsolved

    def backup(self, solves: int) -> None:
        """Partial Bellman backup once the successors cover the distribution; before, the seen successors' exact
        share plus the Monte-Carlo average of the draws for the mass not seen yet, where the heuristic's future
        ``prior`` counts as ``prior_visits`` draws (and is the whole average before any; ``solves``: see
        ``open_children``)."""
        if self.covered:
            self.future = sum([p * c.value for p, c in zip(self.probs, self.children, strict=True)]) / self.mass
            self.solved = not self.open_children(solves)
        else:
            values = [c.value for c in self.children]
            weight = self.prior_visits + self.draws
            # without draws (an enumeration cut short by the node limit) the unseen mass gets the heuristic's value
            mc = (self.prior_visits * self.prior + sum([k * v for k, v in zip(self.counts, values, strict=True)])) \
                / weight if weight else self.prior
            self.future = sum([p * v for p, v in zip(self.probs, values, strict=True)]) + (1.0 - self.mass) * mc


class THTSAgent(Agent):
    """UCT-style trial-based search over the full remaining horizon with a determinization heuristic."""

    name = "thts"
    supports_intermediates = True  # deterministic ones (see the module docstring)
    options = (
        SEED_OPTION,
        Option("trials", int, 0, "maximum trials per decision (0 = no limit; then seconds or the deadline stop it)",
               minimum=0),
        Option("seconds", float, 1.0, "CPU seconds of the process per decision (0 = no limit); with "
               "schedule=linear the mean over an episode's decisions", minimum=0.0),
        Option("schedule", str, "flat", "how the seconds are spread over an episode's H decisions: flat (every "
               "decision gets seconds) or linear (a decision with k steps left gets seconds * 2k / (H + 1): the same "
               "total, front-loaded where a decision has the most steps to influence, at most twice seconds)",
               choices=("flat", "linear")),
        Option("max_seconds", float, 0.0, "CPU seconds no decision exceeds (0 = no cap); with schedule=linear the "
               "decisions above it are clipped to it and the others get proportionally more, so the episode's total "
               "stays H * seconds when max_seconds >= seconds", minimum=0.0),
        Option("exploration", float, 1.0, "UCB1 constant as a multiple of |V(s)| (PROST's magic constant)",
               minimum=0.0),
        Option("samples", int, 8, "successors drawn at once when a chance node needs outcomes", minimum=1),
        Option("enumerate_outcomes", int, 16, "a new chance node whose next state takes at most this many values "
               "gets all of them at once (an exact expectation) instead of samples", minimum=0),
        Option("heuristic_work", int, 300_000, "expansion budget (states x actions x tables) that sets the depth of "
               "the determinization heuristic: the deepest search within it from each of the initial state and the "
               "training states", minimum=1),
        Option("max_depth", int, 40, "deepest determinization heuristic", minimum=1),
        Option("det_table", int, 0, "states of a transposition table of the determinization "
               "(planner.agents.determinization_table; 0 = none): where the closures of the initial and training "
               "states fit, the determinization heuristic is read from it instead of searched breadth first (a state "
               "whose closure alone does not fit is still searched)", minimum=0),
        Option("det_depth", str, "full", "depth of the determinization read from det_table: full (min(max_depth, "
               "steps left): the exact determinized value of the steps left, unscaled) or work (the heuristic_work "
               "depth: the breadth-first search's values, faster)", choices=("full", "work")),
        Option("heuristic", str, "determinized", "value of new nodes: determinized (most-likely-outcome search), "
               "rollout (ARollout's product-marginal value of rollout_depth steps, uniformly random after the first), "
               "auto (rollout where the determinization's depth is below auto_depth, else determinized) or select "
               "(the one of the two whose greedy policy scores more in select_episodes seeded episodes)",
               choices=("determinized", "rollout", "auto", "select")),
        Option("select_episodes", int, 4, "heuristic=select: seeded episodes (simulator seeds 0, 1, ...) each "
               "heuristic's greedy policy plays to choose between them", minimum=1),
        Option("select_guard", bool, False, "heuristic=select takes the rollout only where, besides scoring more, "
               "the determinization is uninformative: its depth is below auto_depth or its greedy policy scores no "
               "more than the better of noop and random in the same episodes"),
        Option("rollout_depth", int, 4, "steps of the rollout heuristic (at most; see rollout_work)", minimum=1),
        Option("rollout_work", int, 100_000_000, "work units of the rollout heuristic per new node: flat actions x "
               "steps after the first x the forward model's step_work; the rollout takes the deepest depth up to "
               "rollout_depth within it, at least 1 (the rewards alone)", minimum=0),
        Option("rollout_policy", str, "uniform", "the rollout heuristic's policy after its first step: uniform, or "
               "plan: SOGBOFA's open-loop action marginals of rollout_depth steps from the decision's root "
               "(plan_updates gradient updates, warm-started from the previous decision's), shifted by the node's "
               "depth below the root, uniform past their end; planned once per decision, in its CPU budget; "
               "rounded: the same plan made deterministic (the best of its rounding and the constant plans)",
               choices=("uniform", "plan", "rounded")),
        Option("plan_updates", int, 20, "rollout_policy=plan: gradient updates of the plan per decision", minimum=1),
        Option("auto_depth", int, 3, "heuristic=auto takes the rollout where the determinization's depth (set by "
               "heuristic_work) is below this", minimum=1),
        Option("max_nodes", int, 1_000_000, "decision nodes kept in the episode's search graph; no new node is "
               "created above it", minimum=1),
        Option("lock_detection", bool, True, "label reward locks solved (exact k * R)"),
        Option("prior_visits", float, 0.0, "the heuristic's value of a new chance node counts as this many draws "
               "in its Monte-Carlo average until its successors cover its distribution (PROST's initial visits)",
               minimum=0.0),
        Option("prior_heuristic", str, "any", "which heuristic's values prior_visits counts: any, or only the "
               "rollout's (an expectation over the outcomes; the determinization's likeliest outcome is not one: on "
               "crossing_traffic_10 it hides the cars)", choices=("any", "rollout")),
        Option("common_draws", bool, False, "common random numbers: the j-th sample drawn by every chance node of a "
               "decision node uses the same uniforms, so the actions' Monte-Carlo averages differ by their effects, "
               "not by the luck of their draws"),
    )

    presets = {
        # the competition configuration (planner.agents.PRESETS["competition"]): see the README's section "The
        # competition preset" for what it scores. Runs stored before common draws and the auto heuristic joined it
        # (bench/evaluations/competition_wip/README.md) were played with {"seconds": 0.9} alone, those before
        # heuristic=select with heuristic=auto (auto_depth 3, the default), those before session 14 without
        # select_guard and prior_visits (relabelled select_guard=False, prior_visits=0.0 in the published stores).
        "competition": {"seconds": 0.9, "common_draws": True, "heuristic": "select", "rollout_depth": 9,
                        "select_guard": True, "prior_visits": 32.0, "prior_heuristic": "rollout"},
    }

    def __init__(self, mdp: FactoredMDP, **options: object) -> None:
        super().__init__(mdp, **options)
        stochastic = [name for name, tr in zip(mdp.intermediate_names, mdp.intermediates, strict=True)
                      if not np.all(tr.table.max(axis=-1) >= 1.0 - 1e-9)]
        if stochastic:
            raise AgentError(f"agent thts: intermediate {stochastic[0]} of {mdp.name} is stochastic; only "
                             "deterministic intermediates are supported (a chance node's outcomes are a product)")
        self.det = Determinization(mdp)
        self.graph = DeterminizedGraph(self.det, min(_CACHE_LIMIT, _GRAPH_ENTRIES // mdp.n_actions))
        self.locks = RewardLockDetector(mdp) if self.config["lock_detection"] else None
        rollout_depth = min(int(self.config["rollout_depth"]), mdp.horizon)
        self.rollout = self.config["heuristic"] == "rollout"
        self.table: DeterminizedTable | None = None
        self.searched_depth = 1          # the breadth-first search's depth (with the rollout, only one-step nodes)
        if not self.rollout:
            training = training_states(self.det, _TRAINING_EPISODES, _TRAINING_STATES, np.random.default_rng(0))
            roots = np.vstack([np.asarray(mdp.init_state, dtype=self.det.dtype)[None], training])
            self.depth = self.det.max_depth(self.config["heuristic_work"], min(self.config["max_depth"], mdp.horizon),
                                            roots=roots, per_root=True)
            self.rollout = self.config["heuristic"] == "auto" and self.depth < int(self.config["auto_depth"])
            self.searched_depth = self.depth                   # of the breadth-first search (the table's fallback)
            if self.config["det_table"] and not self.rollout:
                full = self.config["det_depth"] == "full"
                table = DeterminizedTable(self.det, min(int(self.config["max_depth"]), mdp.horizon) if full
                                          else self.depth, int(self.config["det_table"]))
                if table.indices(roots) is not None:
                    self.table, self.depth = table, table.depth
        if self.rollout or self.config["heuristic"] == "select":
            self.forward = ForwardModel(mdp)
            rollout_depth = self._affordable_depth(rollout_depth)
        if self.config["heuristic"] == "select":
            episodes = range(int(self.config["select_episodes"]))
            self.greedy_returns = {name: float(np.mean([self._greedy_return(e, name == "rollout", rollout_depth)
                                                        for e in episodes]))
                                   for name in ("determinized", "rollout")}
            self.rollout = self.greedy_returns["rollout"] > self.greedy_returns["determinized"]
            if self.config["select_guard"]:
                for name in ("noop", "random"):
                    self.greedy_returns[name] = float(np.mean([self._baseline_return(e, name == "random")
                                                               for e in episodes]))
                floor = max(self.greedy_returns["noop"], self.greedy_returns["random"])
                self.rollout &= self.depth < int(self.config["auto_depth"]) \
                    or self.greedy_returns["determinized"] <= floor
        if self.rollout:
            self.depth = rollout_depth
        # rollout_policy=plan: the planner of the rollout's policy (none for a rollout of the rewards alone), the
        # current decision's plan (P, N_a) and steps left
        planned = self.rollout and self.config["rollout_policy"] != "uniform" and rollout_depth > 1
        self.planner = SogbofaAgent(mdp, lookahead=rollout_depth, updates=int(self.config["plan_updates"]),
                                    restarts=2, seed=int(self.config["seed"])) if planned else None
        self._plan: np.ndarray | None = None
        self._root_steps = 0
        self.dtype = state_dtype(mdp)
        self.n_values = int(mdp.cardinality.max())
        self.cards = mdp.cardinality
        rng = np.random.default_rng(12345)
        self._mult = rng.integers(1, 2**62, size=mdp.n_states, dtype=np.int64) | 1
        self._infos: dict[bytes, _Info] = {}
        # (state, depth) -> q over the representatives (a list), one reward in the tree, the depth searched (smaller
        # where the work cap binds)
        self._heuristic: dict[tuple[bytes, int], tuple[list[float], bool, int]] = {}
        self._locks: dict[bytes, float | None] = {}
        self._transitions: dict[tuple[bytes, int], _Transition] = {}
        self._graph: dict[int, dict[bytes, _Decision]] = {}
        self._nodes = 0
        self._exploration = float(self.config["exploration"])
        self._common = bool(self.config["common_draws"])
        # the determinization's likeliest outcome is no estimate of a chance node's mean, the rollout's value is one
        prior = self.rollout or self.config["prior_heuristic"] == "any"
        self._prior_visits = float(self.config["prior_visits"]) if prior else 0.0
        self._created, self._init_seconds = 0, 0.0          # per decision: nodes made, wall seconds making them
        self._uniforms: list[float] = []
        self._next_uniform = 0
        self._solves = 0                                    # decision nodes solved in backups (see _Chance.pruned)

    def _affordable_depth(self, depth: int) -> int:
        """The deepest rollout of at most ``depth`` steps whose work per new node (``rollout_work``: every flat
        action's ``depth - 1`` steps of the forward pass) is within the budget; 1 (the rewards alone) when even two
        steps exceed it."""
        per_step = self.mdp.n_actions * self.forward.step_work()
        return max(1, min(depth, 1 + int(self.config["rollout_work"]) // max(per_step, 1)))

    def _greedy_return(self, seed: int, rollout: bool, rollout_depth: int) -> float:
        """The return of one episode (simulator seed ``seed``) played greedily in a heuristic's Q: ARollout's value
        of ``rollout_depth`` steps (``rollout``) or the determinization's at ``self.depth`` (both at most the steps
        left; with one step left the rewards), ties to the lowest action."""
        mdp = self.mdp
        sim = Simulator(mdp, seed)
        state, total = sim.reset(), 0.0
        for t in range(mdp.horizon):
            steps = mdp.horizon - t
            roots = state[None].astype(self.det.dtype)
            if steps == 1 or (rollout and rollout_depth == 1):
                q = self.det.expand(roots, transitions=False).rewards[0]
            elif rollout:
                q = self._rollout_q(self.det.expand(roots), min(rollout_depth, steps))[0]
            else:
                q = self._determinized(roots, min(self.depth, steps))[1][0]
            if mdp.legality:
                legal = mdp.legal_mask(state[None])[0]
                q = np.where(legal, q, -np.inf) if legal.any() else q
            state, reward = sim.step(state, int(np.argmax(q)), t)
            total += reward
        return total

    def _baseline_return(self, seed: int, random: bool) -> float:
        """The return of one episode (simulator seed ``seed``) of noop (``FactoredMDP.default_action``) or of
        uniformly random legal actions (drawn by a generator seeded with ``seed``)."""
        mdp = self.mdp
        sim, rng = Simulator(mdp, seed), np.random.default_rng(seed)
        state, total = sim.reset(), 0.0
        for t in range(mdp.horizon):
            if not random:
                action = mdp.default_action(state)
            else:
                legal = mdp.legal_mask(state[None])[0] if mdp.legality else None
                action = int(rng.choice(np.flatnonzero(legal))) if legal is not None and legal.any() \
                    else int(rng.integers(mdp.n_actions))
            state, reward = sim.step(state, action, t)
            total += reward
        return total

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._uniforms, self._next_uniform = [], 0
        self._graph = {}
        gc.unfreeze()                                  # what the last episode's decisions froze (see _decide)
        self._nodes = 0
        self._locks = {}
        if self.locks is not None:
            self.locks.forget()
        if self.planner is not None:
            self.planner.reset(seed)

    # ------------------------------------------------------------------ node creation
    def _representatives(self, rewards: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``rep_of`` (B, N_a): for each state, each action's representative: among the actions with the same
        next-state distribution, the one with the largest immediate reward (lowest index on ties)."""
        ids = self.det.canonical[rows]                                                 # (B, D, N_a)
        h = (ids * self._mult[None, :ids.shape[1], None]).sum(axis=1)                  # (B, N_a), wraps around
        b, n_a = h.shape
        index = np.broadcast_to(np.arange(n_a), (b, n_a))
        order = np.lexsort((index, -rewards, h), axis=1)
        hs = np.take_along_axis(h, order, axis=1)
        start = np.ones((b, n_a), dtype=bool)
        start[:, 1:] = hs[:, 1:] != hs[:, :-1]
        first = np.maximum.accumulate(np.where(start, np.arange(n_a), 0), axis=1)
        rep_of = np.empty((b, n_a), dtype=np.int64)
        np.put_along_axis(rep_of, order, np.take_along_axis(order, first, axis=1), axis=1)
        same = (np.take_along_axis(ids, rep_of[:, None, :], axis=2) == ids).all(axis=1)
        for k in np.flatnonzero(~same.all(axis=1)):                                  # a hash collision: exact grouping
            _, inverse = np.unique(ids[k].T, axis=0, return_inverse=True)
            inverse = inverse.ravel()
            for group in np.unique(inverse):
                members = np.flatnonzero(inverse == group)
                rep_of[k, members] = members[np.lexsort((members, -rewards[k, members]))[0]]
        return rep_of

    def _make_nodes(self, states: np.ndarray, steps: int) -> list[_Decision]:
        """Decision nodes for ``states`` (B, n) with ``steps`` >= 1 steps left, initialized by the heuristic."""
        started = time.perf_counter()
        keys = [s.tobytes() for s in states]
        self._trim_caches()
        nodes = [_Decision(state, key, steps, self._infos[key], q, solved) for state, key, (q, solved)
                 in zip(states, keys, self._initial_values(states, keys, steps), strict=True)]
        self._nodes += len(nodes)
        self._created += len(nodes)
        self._init_seconds += time.perf_counter() - started
        return nodes

    def _trim_caches(self) -> None:
        """Empty the per-state caches once they are too large (before a batch reads them)."""
        if len(self._infos) > _CACHE_LIMIT or len(self._heuristic) > _CACHE_LIMIT:
            self._infos.clear()
            self._heuristic.clear()

    def _add_infos(self, states: np.ndarray, keys: list[bytes], expansion: Expansion) -> None:
        """Cache the ``_Info`` of ``states`` (B, n) (their ``keys``) from their ``expansion``."""
        rewards = expansion.rewards
        legal = self.mdp.legal_mask(states) if self.mdp.legality else None                      # (B, N_a)
        rep_of = self._representatives(rewards if legal is None else np.where(legal, rewards, -np.inf),
                                       expansion.rows)  # a legal representative wherever its group has one
        self._infos.update(zip(keys, batch_infos(rewards, rep_of, legal), strict=True))

    def _initial_values(self, states: np.ndarray, keys: list[bytes], steps: int) -> list[tuple[list[float], bool]]:
        """The initial q (over the representatives) and solved flag of every state of ``states`` (B, n) (their
        ``keys``) with ``steps`` >= 1 steps left: a lock's exact ``steps * R``, with one step left the rewards, else
        the heuristic's scaled value. The heuristic's cache is keyed by the depth, with a rollout plan (cleared
        every decision) by the steps left, which set the node's offset into the plan."""
        depth = min(self.depth, steps) if steps > 1 else 1
        slot = steps if self._plan is not None else depth
        missing = [j for j, key in enumerate(keys) if key not in self._infos or (key, slot) not in self._heuristic]
        if missing:
            if self.rollout and depth > 1:
                expansion = self.det.expand(states[missing])
                q, rewards = self._rollout_q(expansion, depth, self._policy(steps, depth)), expansion.rewards
                one, searched = rewards.min(axis=1) == rewards.max(axis=1), np.full(len(missing), depth)
            else:
                expansion, q, one, searched = self._determinized(states[missing], depth)
            self._add_infos(states[missing], [keys[j] for j in missing], expansion)
            for j, k in enumerate(missing):
                self._heuristic[(keys[k], slot)] = (q[j][self._infos[keys[k]].reps].tolist(), bool(one[j]),
                                                     int(searched[j]))
        if self.locks is not None and steps > 1:
            # Filters before the fixpoint (they skip checks, never invent a lock): a lock earns one reward in its
            # determinized tree too, and in the IPPC domains every action of a lock state has the same effect.
            todo = [j for j, key in enumerate(keys) if key not in self._locks and len(self._infos[key].reps) == 1
                    and self._heuristic[(key, slot)][1]]
            for j, value in zip(todo, self.locks.lock_rewards(states[todo]) if todo else (), strict=True):
                self._locks[keys[j]] = None if np.isnan(value) else float(value)
        values = []
        for key in keys:
            info = self._infos[key]
            lock = self._locks.get(key)
            if lock is not None:
                values.append(([steps * lock] * len(info.reps), True))
            elif steps == 1:
                values.append((list(info.rep_rewards), True))
            else:
                q_d, _, reached = self._heuristic[(key, slot)]
                scale = steps / reached
                values.append(([x * scale for x in q_d], False))
        return values

    def _determinized(self, states: np.ndarray, depth: int) -> tuple[Expansion, np.ndarray, np.ndarray, np.ndarray]:
        """The determinization's ``depth``-step values from the B roots of ``states`` (B, n): their expansion, ``q``
        (B, N_a), whether each root's determinized tree earns one reward (B,) and the depth searched (B,): from the
        table where it holds the root's closure, else searched breadth first at most at the ``heuristic_work`` depth
        (where ``SEARCH_WORK_CAP`` stops it, less; the table has no such cap, so there alone ``det_depth=work``
        differs from the search without a table)."""
        if self.table is not None:
            found = self.table.search(states, depth)
            if found is not None:
                return found.expansion, found.q, found.one_reward, np.full(len(states), depth)
            if len(states) > 1:                        # some closure does not fit: each root alone, as it can
                parts = [self._determinized(states[j:j + 1], depth) for j in range(len(states))]
                expansions = [part[0] for part in parts]
                expansion = Expansion(rewards=np.vstack([e.rewards for e in expansions]),
                                      rows=np.vstack([e.rows for e in expansions]),
                                      fixed=np.vstack([e.fixed for e in expansions]))
                return (expansion, *(np.concatenate([part[i] for part in parts]) for i in (1, 2, 3)))  # type: ignore
        result = self.graph.search(states, min(depth, self.searched_depth))
        return result.expansion, result.q, result.reward_min == result.reward_max, np.full(len(states), result.depth)

    def _policy(self, steps: int, depth: int) -> list[np.ndarray]:
        """The rollout's policy after the first step of a ``depth``-step rollout from a node with ``steps`` left:
        ``depth - 1`` distributions (1, N_a), uniform, or with a plan its steps after the node's own (the node is
        ``offset`` steps below the root, the plan's step 0 is the root's), uniform past its end."""
        uniform = self.forward.uniform_policy()
        if self._plan is None:
            return [uniform] * (depth - 1)
        offset = self._root_steps - steps
        return [self._plan[t][None] if t < len(self._plan) else uniform
                for t in range(offset + 1, offset + depth)]

    def _rollout_q(self, expansion: Expansion, depth: int, policy: list[np.ndarray] | None = None) -> np.ndarray:
        """ARollout's value (B, N_a) of every first action for ``depth`` >= 2 steps from the B states of
        ``expansion``, the later steps under ``policy`` (``depth - 1`` distributions (1, N_a); default uniform).
        The first step is exact from a known state (reward R(s, a), next marginals the transition rows of (s, a)),
        so it is read from the tables instead of propagated: one pass of ``depth - 1`` steps over the B * N_a
        next-state marginals."""
        rows, fixed = expansion.rows, expansion.fixed                                  # (B, D, N_a), (B, n - D)
        b, _, n_a = rows.shape
        values = self.mdp.stacked_transitions.values                                   # (rows, C)
        # the intermediates' rows (n .. n + m - 1) stay 0: the forward model completes them at every step
        mu = np.zeros((b, n_a, self.forward.n_rows, self.forward.n_values))
        mu[:, :, self.det.dependent, :values.shape[1]] = values[rows].transpose(0, 2, 1, 3)
        mu[:, :, self.det.independent, :values.shape[1]] = values[fixed][:, None]
        if policy is None:
            policy = [self.forward.uniform_policy()] * (depth - 1)
        future = self.forward.rollout(mu.reshape(b * n_a, *mu.shape[2:]), policy)
        return expansion.rewards + future.reshape(b, n_a)

    def _node(self, state: np.ndarray, steps: int) -> _Decision:
        level = self._graph.setdefault(steps, {})
        key = state.tobytes()
        node = level.get(key)
        if node is None:
            node = level[key] = self._make_nodes(state[None], steps)[0]
        return node

    # ------------------------------------------------------------------ chance nodes
    def _chance(self, node: _Decision, r: int) -> _Chance:
        # q[r] is still the heuristic's value here: it changes only in backups through this chance node
        return _Chance(self._transition(node, node.info.rep_actions[r]), node.q[r] - node.info.rep_rewards[r],
                       self._prior_visits)

    def _transition(self, node: _Decision, action: int) -> _Transition:
        """The (cached) ``_Transition`` of the node's state and ``action``: its distribution, and its enumeration
        when the successor support has at most ``enumerate_outcomes`` states."""
        key = (node.key, action)
        trans = self._transitions.get(key)
        if trans is not None:
            return trans
        if len(self._transitions) >= _TRANSITION_CACHE_LIMIT:
            self._transitions.clear()
        trans = self._transitions[key] = _Transition(self.mdp.next_distributions(node.state, action))   # (n, C)
        positive = trans.dist > 0                                                      # (n, C)
        count = positive.sum(axis=1)
        random = np.flatnonzero(count > 1)
        if float(np.prod(count[random], dtype=np.float64)) <= self.config["enumerate_outcomes"]:
            grid = np.array(list(itertools.product(*[np.flatnonzero(positive[i]) for i in random])),
                            dtype=self.dtype)
            outcomes = np.repeat(trans.dist.argmax(axis=1).astype(self.dtype)[None], max(len(grid), 1), axis=0)
            outcomes[:, random] = grid.reshape(len(outcomes), len(random))
            trans.outcomes, trans.keys = outcomes, [row.tobytes() for row in outcomes]
            trans.probs = self._probabilities(trans.dist, outcomes)
            trans.index = {key: j for j, key in enumerate(trans.keys)}
            for p in trans.probs:
                trans.mass += p
        return trans

    def _probabilities(self, dist: np.ndarray, outcomes: np.ndarray) -> list[float]:
        """The probabilities under ``dist`` (n, C) of the states ``outcomes`` (X, n)."""
        return dist[np.arange(self.mdp.n_states)[None, :], outcomes].prod(axis=1).tolist()

    def _expand(self, node: _Decision, chance: _Chance) -> bool:
        """First outcomes of a new chance node: all of them when its transition is enumerated (the chance node is
        then covered and its backup exact), else ``samples`` draws. True if new decision nodes were created."""
        trans = chance.trans
        if trans.outcomes is None:
            return self._draw(node, chance)
        keys = trans.keys
        level, created, complete = self._make_missing(node.steps - 1, trans.outcomes, keys)
        if not complete:                                                               # node limit reached
            return self._add_outcomes(node, chance, trans.outcomes, keys, trans.probs)
        # every successor exists: the chance node's lists at once (what _add_outcomes would make, one by one)
        chance.children = children = [level[key] for key in keys]
        chance.index = dict(trans.index)
        chance.probs = list(trans.probs)
        chance.counts = [0] * len(keys)
        chance.unsolved = [j for j, child in enumerate(children) if not child.solved]
        chance.mass = trans.mass
        return created

    def _draw(self, node: _Decision, chance: _Chance) -> bool:
        """Draw ``samples`` successors into the chance node's pool (each draw counted in the Monte-Carlo average);
        True if new decision nodes were created."""
        if self._common:
            while len(node.blocks) <= chance.blocks:
                node.blocks.append(self.rng.random((int(self.config["samples"]), self.mdp.n_states)))
            u = node.blocks[chance.blocks]
        else:
            u = self.rng.random((int(self.config["samples"]), self.mdp.n_states))
        chance.blocks += 1
        trans = chance.trans
        if trans.cdf is None:
            trans.cdf = np.cumsum(trans.dist, axis=1)
        nxt = np.minimum((u[:, :, None] >= trans.cdf[None]).sum(axis=2), self.cards - 1).astype(self.dtype)
        keys = [row.tobytes() for row in nxt]
        created = self._add_outcomes(node, chance, nxt, keys)
        drawn = [chance.index[key] for key in keys if key in chance.index]
        for j in drawn:
            chance.counts[j] += 1
        chance.draws += len(drawn)
        chance.pool.extend(drawn)
        return created

    def _make_missing(self, steps: int, outcomes: np.ndarray, keys: list[bytes]) -> tuple[dict[bytes, _Decision],
                                                                                          bool, bool]:
        """The graph's level of ``steps`` steps left, with decision nodes made in one batch for those of the states
        ``outcomes`` (X, n) (their ``keys``, distinct) it lacks, if ``max_nodes`` allows them all: (the level,
        whether nodes were made, whether every key now has a node)."""
        level = self._graph.get(steps)
        if level is None:
            level = self._graph[steps] = {}
        todo = [j for j, key in enumerate(keys) if key not in level]
        created = bool(todo) and self._nodes + len(todo) <= self.config["max_nodes"]
        if created:
            for j, made in zip(todo, self._make_nodes(outcomes[todo], steps), strict=True):
                level[keys[j]] = made
        return level, created, created or not todo

    def _add_outcomes(self, node: _Decision, chance: _Chance, outcomes: np.ndarray, keys: list[bytes],
                      probs: list[float] | None = None) -> bool:
        """Make the distinct states of ``outcomes`` (X, n) (their ``keys``; ``probs`` their probabilities when
        known, then the keys are distinct and new to the chance node) that the chance node does not have yet its
        children, creating the decision nodes that do not exist (up to ``max_nodes``) in one batch. True if new
        decision nodes were created."""
        index = chance.index
        if probs is None:
            fresh: dict[bytes, int] = {}
            for j, key in enumerate(keys):
                if key not in index and key not in fresh:
                    fresh[key] = j
            if not fresh:
                return False
            keys = list(fresh)
            positions = list(fresh.values())
            outcomes = outcomes[positions]
            probs = self._probabilities(chance.trans.dist, outcomes)
        level, created, _ = self._make_missing(node.steps - 1, outcomes, keys)
        children, unsolved = chance.children, chance.unsolved
        mass = chance.mass
        for key, p in zip(keys, probs, strict=True):
            child = level.get(key)
            if child is None:                                                          # node limit reached
                continue
            index[key] = len(children)
            if not child.solved:
                unsolved.append(len(children))
            children.append(child)
            chance.probs.append(p)
            chance.counts.append(0)
            mass += p
        chance.mass = mass
        return created

    def _outcome(self, node: _Decision, chance: _Chance) -> tuple[_Decision | None, bool]:
        """The next successor to visit (None if there is none) and whether new decision nodes were created."""
        if chance.covered:
            open_ = chance.open_children(self._solves)
            if len(open_) <= 1:
                return (chance.children[open_[0]] if open_ else None), False
            probs = chance.probs
            u = self._uniform() * sum([probs[j] for j in open_])
            for j in open_:
                u -= probs[j]
                if u < 0:
                    break
            return chance.children[j], False
        created = False
        if chance.drawn >= len(chance.pool):
            created = self._draw(node, chance)
            if chance.drawn >= len(chance.pool):
                return None, created
        j = chance.pool[chance.drawn]
        chance.drawn += 1
        return chance.children[j], created

    # ------------------------------------------------------------------ the search
    def _uniform(self) -> float:
        """The next uniform of a block drawn from the agent's generator (one numpy call per 4096 draws)."""
        if self._next_uniform == len(self._uniforms):
            self._uniforms = self.rng.random(4096).tolist()
            self._next_uniform = 0
        self._next_uniform += 1
        return self._uniforms[self._next_uniform - 1]

    def _select(self, node: _Decision) -> int:
        """UCB1 over the unsolved actions of ``node`` (PROST's rule), ties broken by the agent's generator."""
        open_, visits, q = node.open, node.visits, node.q
        if len(open_) == 1:
            return open_[0]
        every = len(open_) == len(q)                   # no action solved: open_ is range(R), index by position
        if every:
            low, high = min(visits), max(visits)
        else:
            low = min([visits[r] for r in open_])
            high = max([visits[r] for r in open_])
        if low * _BALANCE < high:
            best = [r for r in open_ if visits[r] == low]
        else:
            scale = self._exploration * (abs(node.value) if node.value != 0 else 1.0)
            log_total = math.log(node.total)
            sqrt = math.sqrt
            if every:
                scores = [v + scale * sqrt(log_total / n) for v, n in zip(q, visits, strict=True)]
            else:
                scores = [q[r] + scale * sqrt(log_total / visits[r]) for r in open_]
            top = max(scores)
            cut = top - 1e-12 * max(1.0, abs(top))
            best = [r for r, v in zip(open_, scores, strict=True) if v >= cut]
        return best[0] if len(best) == 1 else best[int(self._uniform() * len(best))]

    def _trial(self, root: _Decision) -> None:
        path: list[tuple[_Decision, int, _Chance]] = []
        node = root
        while True:
            if node.solved:
                break
            r = self._select(node)
            chance = node.chances[r]
            created = False
            if chance is None:
                chance = node.chances[r] = self._chance(node, r)
                created = self._expand(node, chance)
            child, fresh = self._outcome(node, chance)
            path.append((node, r, chance))
            if child is None or created or fresh:
                break
            node = child
        for node, r, chance in reversed(path):
            if chance.children:
                chance.backup(self._solves)
                node.q[r] = node.info.rep_rewards[r] + chance.future
            if chance.solved and not node.csolved[r]:
                node.csolved[r] = True
                node.open.remove(r)
                if not node.open:
                    node.solved = True
                    self._solves += 1
            node.visits[r] += 1
            node.total += 1
            node.value = max(node.q)

    def _search(self, root: _Decision, start: float, deadline: float | None, trials_limit: int,
                seconds: float) -> int:
        """Trials from ``root`` until it is solved or a limit is reached; the number of trials."""
        trials, next_check, wall_check = 0, 0, 0.0
        while not root.solved:
            if trials_limit and trials >= trials_limit:
                break
            wall = time.monotonic()
            if deadline is not None and wall >= deadline:
                break
            if seconds and (trials >= next_check or wall >= wall_check):
                # The process clock is a slow system call: read it again after about a quarter of the CPU time left,
                # as estimated from the trials so far, or once that much wall time passed (CPU time <= wall time,
                # so the budget is never overrun by more than a quarter of what was left when trials slow down).
                used = time.process_time() - start
                if used >= seconds:
                    break
                left = seconds - used
                next_check = trials + max(1, int(0.25 * left * trials / used)) if trials and used else trials + 1
                wall_check = wall + 0.25 * left
            self._trial(root)
            trials += 1
        return trials

    def schedule_weights(self) -> np.ndarray | None:
        """The weights (H,) of ``schedule`` (``planner.agents.schedule``), capped at ``max_seconds / seconds``;
        None for the flat schedule."""
        if self.config["schedule"] == "flat":
            return None
        weights = linear_weights(self.mdp.horizon)
        seconds, cap = float(self.config["seconds"]), float(self.config["max_seconds"])
        return capped_weights(weights, cap / seconds) if seconds and cap else weights

    def _budget(self, steps_left: int) -> float:
        """The CPU seconds of a decision with ``steps_left`` steps left (``schedule``, at most ``max_seconds``; 0 =
        no limit)."""
        seconds, cap = float(self.config["seconds"]), float(self.config["max_seconds"])
        weights = self.schedule_weights()
        if weights is not None:
            seconds *= float(weights[min(steps_left, len(weights)) - 1])
        return min(seconds, cap) if seconds and cap else seconds or cap

    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        # The graph has no reference cycles (nodes point to children only; a test checks that a decision leaves no
        # cyclic garbage), so reference counting frees it. The cyclic collector's passes over it would cost up to a
        # third of a second each during the search (traffic_inst_mdp__1), so it is paused while the agent decides;
        # and its objects are then frozen (moved to the collector's permanent generation, which no pass scans), or
        # the first full pass after the decision scans the whole graph: on elevators_inst_mdp__5 about one decision
        # in twelve cost 2 CPU s instead of 1, 0.7 s of it such a pass. Freezing is O(1) and process-wide; reset()
        # thaws, so cyclic garbage of other code frozen with the graph waits at most an episode for a pass.
        collecting = gc.isenabled()
        gc.disable()
        try:
            return self._decide_now(state, steps_left, deadline)
        finally:
            gc.freeze()
            if collecting:
                gc.enable()

    def _decide_now(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        start = time.process_time()
        for steps in [s for s in self._graph if s > steps_left]:
            self._nodes -= len(self._graph.pop(steps))
        self._created, self._init_seconds = 0, 0.0
        if self.planner is not None:
            self._heuristic.clear()                    # its rollout values were under the previous decision's plan
            rounded = self.config["rollout_policy"] == "rounded"
            self._plan = self.planner.marginals(state, min(self.depth, steps_left), rounded) if steps_left > 1 \
                else None
            self._root_steps = steps_left
        root = self._node(state.astype(self.dtype), steps_left)
        trials_limit, seconds = int(self.config["trials"]), self._budget(steps_left)
        if not trials_limit and not seconds and deadline is None:
            raise AgentError("agent thts: trials and seconds are both 0 and the decision has no deadline")
        trials = self._search(root, start, deadline, trials_limit, seconds)
        info = root.info
        q_all = np.asarray(root.q)[info.rep_index] - info.rewards[info.rep_of] + info.rewards
        action = self.break_tie(q_all)
        return Diagnostics(action=action, value=float(q_all[action]), iterations=trials, converged=root.solved,
                           extra={"nodes": self._nodes, "new_nodes": self._created, "init_seconds": self._init_seconds,
                                  "heuristic_depth": self.depth, "actions": len(info.reps)})
