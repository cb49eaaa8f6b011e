"""The Agent interface, declared options and the diagnostics every decision reports.

A planner subclasses ``Agent``, declares its ``options`` and implements ``_decide``. ``Agent.act`` validates the
state, truncates nothing itself (planners call ``self.lookahead_for(steps_left)``), times the decision and keeps
the ``Diagnostics`` of the last decision in ``self.last``.

Legality: ``act`` computes the actions legal in the decision's state (``FactoredMDP.legal_mask``) into
``self.legal_now`` (None when the MDP has no state-dependent constraints: every action is legal) before ``_decide``;
``break_tie``, which every planner uses for its root choice, picks only among them, and ``act`` refuses an illegal
choice (``MDPError`` naming the action and the constraint: a bug in the planner, never replaced by another action).

Deadlines are absolute ``time.monotonic()`` values; an anytime planner returns its best action so far when the
deadline passes.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from planner.errors import IPPCError
from planner.mdp import FactoredMDP


class AgentError(IPPCError, ValueError):
    """Bad agent name, option or input; the message names the problem."""


@dataclass(frozen=True)
class Option:
    """A declared agent option: ``type`` is one of int, float, bool, str."""

    name: str
    type: type
    default: Any
    help: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[Any, ...] | None = None

    def parse(self, value: Any) -> Any:
        """Convert ``value`` (typed, or a string from the command line) or raise ``AgentError`` naming the option."""
        try:
            if self.type is bool:
                if isinstance(value, str):
                    lowered = value.strip().lower()
                    if lowered not in ("true", "false", "1", "0", "yes", "no"):
                        raise ValueError(value)
                    parsed: Any = lowered in ("true", "1", "yes")
                elif isinstance(value, (bool, np.bool_)):
                    parsed = bool(value)
                else:
                    raise ValueError(value)
            elif self.type is int:
                if isinstance(value, (bool, np.bool_)) or isinstance(value, float) and not float(value).is_integer():
                    raise ValueError(value)
                parsed = int(value)
            elif self.type is float:
                if isinstance(value, (bool, np.bool_)):
                    raise ValueError(value)
                parsed = float(value)
                if not np.isfinite(parsed):
                    raise ValueError(value)
            else:
                parsed = str(value)
        except (TypeError, ValueError):
            raise AgentError(f"option {self.name}: {value!r} is not a valid {self.type.__name__}") from None
        if self.minimum is not None and parsed < self.minimum:
            raise AgentError(f"option {self.name}: {parsed!r} is below the minimum {self.minimum}")
        if self.maximum is not None and parsed > self.maximum:
            raise AgentError(f"option {self.name}: {parsed!r} is above the maximum {self.maximum}")
        if self.choices is not None and parsed not in self.choices:
            raise AgentError(f"option {self.name}: {parsed!r} is not one of {', '.join(map(str, self.choices))}")
        return parsed


SEED_OPTION = Option("seed", int, 0, "seed of the agent's own random generator (tie breaking, noise)", minimum=0)
LOOKAHEAD_OPTION = Option("lookahead", int, 9, "planning horizon in decisions, truncated to the steps left",
                          minimum=1)


@dataclass
class Diagnostics:
    """What one decision reports: value estimate, iterations, convergence, seconds and planner-specific extras."""

    action: int = 0
    value: float | None = None
    iterations: int = 0
    converged: bool | None = None
    seconds: float = 0.0
    extra: dict[str, float | int | str | bool] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"action": self.action, "value": self.value, "iterations": self.iterations,
                "converged": self.converged, "seconds": self.seconds, **self.extra}


PRESET = "preset"  # the option naming one of an agent's presets


class Agent(ABC):
    """Base class of every planner. Subclasses set ``name``, ``options`` and implement ``_decide``; ``presets``
    names option sets (``preset=NAME`` applies one, explicit options override it)."""

    name: ClassVar[str]
    options: ClassVar[tuple[Option, ...]] = (SEED_OPTION,)
    presets: ClassVar[Mapping[str, Mapping[str, Any]]] = {}
    # Whether the planner handles FactoredMDP.intermediates; building one that does not on such an MDP is an error.
    supports_intermediates: ClassVar[bool] = False

    def __init__(self, mdp: FactoredMDP, **options: Any) -> None:
        if mdp.intermediates and not self.supports_intermediates:
            raise AgentError(f"agent {self.name} does not support intermediate variables, and {mdp.name} has "
                             f"{mdp.n_intermediates} (a decomposed CPF or RDDL interm-fluents)")
        self.mdp = mdp
        self.config: dict[str, Any] = resolve_options(type(self), options)
        self.rng = np.random.default_rng(self.config.get("seed", 0))
        self.last = Diagnostics()
        self.legal_now: np.ndarray | None = None

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode; ``seed`` (e.g. the episode's simulator seed) re-seeds the agent's generator."""
        if seed is not None:
            self.rng = np.random.default_rng([int(self.config.get("seed", 0)), int(seed)])

    def lookahead_for(self, steps_left: int) -> int:
        """The configured lookahead truncated to the steps left in the episode."""
        return max(1, min(int(self.config.get("lookahead", steps_left)), int(steps_left)))

    def act(self, state: np.ndarray | list[int], steps_left: int, deadline: float | None = None) -> int:
        """Choose a flat action index for ``state`` with ``steps_left`` decisions remaining (>= 1)."""
        state_arr = self.mdp.check_state(state)
        if isinstance(steps_left, bool) or not isinstance(steps_left, (int, np.integer)) or steps_left < 1:
            raise AgentError(f"steps_left must be a positive integer, got {steps_left!r}")
        start = time.perf_counter()
        self.legal_now = self.mdp.legal_mask(state_arr) if self.mdp.legality else None
        if self.legal_now is not None and not self.legal_now.any():
            raise AgentError(f"no action is legal in this state of {self.mdp.name}")
        diag = self._decide(state_arr, int(steps_left), deadline)
        diag.seconds = time.perf_counter() - start
        diag.action = self.mdp.check_action(diag.action, state_arr)
        self.last = diag
        return diag.action

    def schedule_weights(self) -> np.ndarray | None:
        """How the agent spreads an episode's time over its decisions (``planner.agents.schedule``): weights (H,)
        of mean 1, ``w[k - 1]`` for the decision with ``k`` steps left; None (the default) for evenly."""
        return None

    @abstractmethod
    def _decide(self, state: np.ndarray, steps_left: int, deadline: float | None) -> Diagnostics:
        """Plan for ``state`` (int array ``(n,)``, validated) and return the decision's diagnostics."""

    def break_tie(self, scores: np.ndarray, tol: float = 1e-9) -> int:
        """Index of the maximum of ``scores`` (N_a,) over the actions legal in the decision's state
        (``legal_now``), ties within ``tol`` broken by the agent's generator."""
        scores = np.asarray(scores, dtype=np.float64)
        if self.legal_now is not None:
            scores = np.where(self.legal_now, scores, -np.inf)
            if scores.max() == -np.inf:  # no legal action has a score: any legal one
                scores = np.where(self.legal_now, 0.0, -np.inf)
        best = np.flatnonzero(scores >= scores.max() - tol * max(1.0, abs(float(scores.max()))))
        return int(best[0]) if best.size == 1 else int(self.rng.choice(best))


def _preset_values(cls: type[Agent], options: Mapping[str, Any]) -> dict[str, Any]:
    """The values of the preset that ``options`` names (empty when none); ``AgentError`` for an unknown one."""
    if PRESET not in options:
        return {}
    name = options[PRESET]
    if name not in cls.presets:
        known = ", ".join(sorted(cls.presets)) or "none"
        raise AgentError(f"agent {cls.name}: unknown preset {name!r}; presets are {known}")
    return dict(cls.presets[name])


def resolve_options(cls: type[Agent], options: Mapping[str, Any]) -> dict[str, Any]:
    """The full configuration of agent ``cls`` for ``options``: every declared option at its default, overridden by
    the named preset's values, overridden by the explicit options (parsed and checked); ``preset`` is kept when
    given. ``AgentError`` names an unknown option or preset, or a bad value."""
    declared = {opt.name: opt for opt in cls.options}
    unknown = sorted(set(options) - set(declared) - {PRESET})
    if unknown:
        raise AgentError(f"agent {cls.name}: unknown option(s) {', '.join(unknown)}; "
                         f"options are {', '.join(sorted(declared)) or 'none'}")
    given = {**_preset_values(cls, options), **{k: v for k, v in options.items() if k != PRESET}}
    config: dict[str, Any] = {name: opt.parse(given[name]) if name in given else opt.default
                              for name, opt in declared.items()}
    if PRESET in options:
        config[PRESET] = str(options[PRESET])
    return config


def canonical_options(cls: type[Agent], options: Mapping[str, Any]) -> dict[str, Any]:
    """The fewest options naming the same configuration as ``options``: the preset (if any) and the parsed options
    whose values differ from what the defaults and the preset give."""
    config = resolve_options(cls, options)
    base = resolve_options(cls, {PRESET: options[PRESET]} if PRESET in options else {})
    out = {k: v for k, v in config.items() if k != PRESET and v != base[k]}
    if PRESET in options:
        out[PRESET] = config[PRESET]
    return dict(sorted(out.items()))
