"""Cached access to the shipped instances for the oracle and invariant tests: compiled MDPs and oracles."""

from __future__ import annotations

from functools import cache

from planner.mdp import FactoredMDP
from planner.rddl import catalog, compile_files
from tests.rddl.oracle_pyrddlgym import PyRDDLGymOracle

DOMAINS = ("crossing_traffic", "elevators", "game_of_life", "navigation", "recon", "skill_teaching", "sysadmin",
           "traffic")


def instance_names(indices: tuple[int, ...]) -> list[str]:
    """Competition names of instances ``indices`` of every shipped IPPC 2011 domain."""
    return [f"{domain}_inst_mdp__{k}" for domain in DOMAINS for k in indices]


@cache
def compiled(name: str) -> FactoredMDP:
    files = catalog.find(name)
    return compile_files(files.domain_path, files.instance_path)


@cache
def oracle(name: str) -> PyRDDLGymOracle:
    files = catalog.find(name)
    return PyRDDLGymOracle(files.domain_path, files.instance_path)
