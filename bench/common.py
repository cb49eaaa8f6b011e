"""What the benchmarks share: instance selection and realistic mid-episode states.

The scripts run as ``python bench/NAME.py``, so they import this module as ``common`` (its folder is on sys.path).
"""

from __future__ import annotations

import numpy as np

from client.results.instances import COLLECTION, parse_instance_spec
from planner.mdp import FactoredMDP
from planner.simulator import Simulator


def instance_names(spec: str) -> list[str]:
    """``sysadmin:1,5;elevators:1`` or ``all:1,5,10`` -> competition names: ``ippc evaluate``'s instance specs, with
    ``all`` for every shipped domain and ``;`` between domains."""
    return [ref.source for ref in parse_instance_spec(spec.replace(";", ",").replace("all:", f"{COLLECTION}:"))]


def random_trajectory(mdp: FactoredMDP, length: int) -> list[np.ndarray]:
    """States s_0 .. s_{length-1}, each (n,), of a uniformly random episode (simulator and policy seed 0)."""
    rng = np.random.default_rng(0)
    sim = Simulator(mdp, 0)
    states = [sim.reset()]
    for t in range(min(length, mdp.horizon + 1) - 1):
        states.append(sim.step(states[-1], int(rng.integers(mdp.n_actions)), t)[0])
    return states
