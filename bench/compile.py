"""Compile every shipped RDDL instance and print sizes and stage timings.

Usage: ``python bench/compile.py [name-substring ...]``. Columns: state fluents, action fluents, legal flat actions,
max parents before folding / after folding non-fluents / after pruning, CPT entries, reward terms, invariants, and
seconds for parse+ground+compile (``front``) and for the invariant finder (``inv``). The one-off parser table build is
timed separately. Targets on the project machine: every instance front <= 1 s, all 80 <= 20 s.
"""

from __future__ import annotations

import statistics
import sys
import time

from planner.rddl import catalog
from planner.rddl.compile import compile_mdp
from planner.rddl.ground import ground
from planner.rddl.invariants import find_invariants
from planner.rddl.parse import parse, warm_up


def main(patterns: list[str]) -> None:
    start = time.perf_counter()
    warm_up()
    print(f"parser tables built in {time.perf_counter() - start:.2f} s")
    header = (f"{'instance':32s} {'states':>6s} {'afl':>4s} {'acts':>5s} {'par s/f/p':>10s} {'cpt':>8s} "
              f"{'rew':>4s} {'inv':>4s} {'front s':>8s} {'inv s':>6s}")
    print(header)
    print("-" * len(header))
    fronts, invs = [], []
    for name in catalog.names():
        if patterns and not any(p in name for p in patterns):
            continue
        files = catalog.find(name)
        t0 = time.perf_counter()
        parsed = parse(files.domain_path.read_text(), files.instance_path.read_text(), str(files.domain_path),
                       str(files.instance_path))
        mdp = compile_mdp(ground(parsed))
        t1 = time.perf_counter()
        invariants = find_invariants(mdp)
        t2 = time.perf_counter()
        fronts.append(t1 - t0)
        invs.append(t2 - t1)
        meta = mdp.metadata
        parents = f"{meta['max_parents_syntactic']}/{meta['max_parents_folded']}/{mdp.max_parents}"
        print(f"{name:32s} {mdp.n_states:6d} {len(mdp.action_fluents):4d} {mdp.n_actions:5d} {parents:>10s} "
              f"{mdp.cpt_entries:8d} {len(mdp.rewards):4d} {len(invariants):4d} {t1 - t0:8.3f} {t2 - t1:6.3f}")
    if fronts:
        print("-" * len(header))
        print(f"{len(fronts)} instances: front total {sum(fronts):.2f} s (max {max(fronts):.3f}, median "
              f"{statistics.median(fronts):.3f}); invariants total {sum(invs):.2f} s (max {max(invs):.3f}); "
              f"wall {time.perf_counter() - start:.2f} s")


if __name__ == "__main__":
    main(sys.argv[1:])
