"""Per-process reuse of VI LP's built layouts and LP models across agents of the same MDP (issue 11).

``ippc evaluate`` builds a fresh agent per episode, and every one rebuilt the same split layout and LP arrays
(0.8-1.9 CPU s at lookahead 9 on the instances 10). A layout and an ``LPModel`` are pure functions of the MDP and of
the options that shape them (invariants, host_rewards, split_tree, lookahead; the leaf's final terms are not cached),
so an agent that takes them from here loads the very same arrays into its own GLOP solver: its decisions are those
of an agent that built them (bit for bit; ``tests/agents/test_vilp_cache.py``). Every agent still owns its solver.

The GLOP solver state after a decision is not shared: the warm start of the next decision depends on more than the
final basis (GLOP keeps its LU updates and dual edge norms across bound-only re-solves), pywraplp exposes no way to
set a starting basis, and a basis set from outside would refactorize and reset the norms, so a later decision could
pivot differently (same LP values up to GLOP's tolerances, not bit for bit). The first decision's cold solve is
therefore still paid per episode.

Entries are keyed by the MDP object (its ``id`` and a weak reference, so two MDPs never share an entry even if one
is freed and its ``id`` reused) and the options; the cache keeps the ``CACHE_ENTRIES`` most recently used.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, TypeVar

from planner.mdp import FactoredMDP

T = TypeVar("T")

# An agent at lookahead K uses one layout and the models of lookaheads K .. 2 (the episode's last K - 1 decisions plan
# for the steps left only), with and without invariants when a state breaks one: 2 x 9 entries at K = 9, so the next
# episode still finds its lookahead-K model. Measured at K = 9 on the instances 10: a model holds 1.4-3.0 MB of arrays
# (sysadmin_10 1.4, crossing_traffic_10 2.3, navigation_10 2.7, game_of_life_10 3.0; at K = 2 at most 0.1 MB), a
# layout 0.3-0.4 MB pickled: a full cache stays below 40 MB.
CACHE_ENTRIES = 24


class SharedModels:
    """An LRU of built objects per (MDP object, key), safe across threads; ``hits`` and ``misses`` count the
    look-ups."""

    def __init__(self, entries: int = CACHE_ENTRIES) -> None:
        self.entries = entries
        self._items: OrderedDict[tuple[int, Hashable], tuple[weakref.ref[FactoredMDP], Any]] = OrderedDict()
        self.hits = 0
        self.misses = 0
        self._lock = threading.Lock()          # agents of one process may be built in several threads (server/)

    def __len__(self) -> int:
        return len(self._items)

    def get(self, mdp: FactoredMDP, key: Hashable, build: Callable[[], T]) -> T:
        """The object of ``(mdp, key)``, built by ``build()`` if this process has none (or the entry is stale)."""
        full = (id(mdp), key)
        with self._lock:
            item = self._items.get(full)
            if item is not None and item[0]() is mdp:
                self._items.move_to_end(full)
                self.hits += 1
                value: T = item[1]
                return value
            self.misses += 1
        built = build()            # outside the lock: two threads may both build, and either result is the same
        with self._lock:
            self._items[full] = (weakref.ref(mdp), built)
            self._items.move_to_end(full)
            while len(self._items) > self.entries:
                self._items.popitem(last=False)
        return built

    def clear(self) -> None:
        """Forget every entry and reset the counters."""
        with self._lock:
            self._items.clear()
            self.hits = self.misses = 0


SHARED = SharedModels()
