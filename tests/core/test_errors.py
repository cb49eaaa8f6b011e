"""One error root: every public exception class of planner/, server/ and client/ derives from ``IPPCError``."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import numpy as np
import pytest

import client
import planner
import server
from planner.errors import IPPCError, UsageError


def project_exception_classes() -> list[type[BaseException]]:
    """Every public exception class defined in a module of planner/, server/ or client/ (importing them all)."""
    found: list[type[BaseException]] = []
    for package in (planner, server, client):
        for info in pkgutil.walk_packages(package.__path__, f"{package.__name__}."):
            if info.name.endswith("__main__"):
                continue
            module = importlib.import_module(info.name)
            found += [cls for name, cls in inspect.getmembers(module, inspect.isclass)
                      if issubclass(cls, BaseException) and cls.__module__ == info.name and not name.startswith("_")]
    return found


def test_every_project_error_class_is_an_ippc_error() -> None:
    classes = project_exception_classes()
    names = {f"{cls.__module__}.{cls.__qualname__}" for cls in classes}
    # the families the command line reports: a sample that must be found, so the walk cannot silently find nothing
    assert {"planner.rddl.errors.RDDLError", "planner.mdp.MDPError", "planner.agents.base.AgentError",
            "planner.rddl.catalog.UnknownInstanceError", "server.config.ConfigError", "server.protocol.ProtocolError",
            "client.daemon.session.PlannerUnavailable", "client.rddlsim.protocol.RDDLSimError",
            "client.results.store.StoreError", "client.results.episodes.RunnerUnavailable"} <= names
    outside = sorted(f"{cls.__module__}.{cls.__qualname__}" for cls in classes if not issubclass(cls, IPPCError))
    assert outside == []


def test_value_errors_stay_value_errors() -> None:
    """Classes that were ``ValueError``s before the root existed still are, so existing handlers keep working."""
    from client.results.store import StoreError
    from planner.agents.base import AgentError
    from planner.mdp import MDPError
    from planner.rddl.errors import RDDLError
    from server.config import ConfigError
    from server.protocol import ProtocolError

    for cls in (UsageError, RDDLError, MDPError, AgentError, ConfigError, ProtocolError, StoreError):
        assert issubclass(cls, IPPCError) and issubclass(cls, ValueError), cls


def test_simulator_input_errors_are_ippc_errors() -> None:
    from planner.mdp import MDPError
    from planner.simulator import Simulator
    from tests.agents.mdps import random_factored_mdp

    mdp = random_factored_mdp(np.random.default_rng(0), cardinality=(2, 2), n_actions=2, horizon=3)
    with pytest.raises(UsageError, match="seed must be a non-negative integer"):
        Simulator(mdp, -1)
    sim = Simulator(mdp, 0)
    with pytest.raises(MDPError, match="illegal action index 5"):
        sim.step(sim.reset(), 5, 0)
    with pytest.raises(UsageError, match="step 3 is outside the horizon"):
        sim.step(sim.reset(), 0, 3)
