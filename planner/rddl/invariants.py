"""Exactly-one / at-most-one groups of boolean state variables, proved on a compiled ``FactoredMDP``.

Candidates come from the structure of the state names only (``fluent(obj1,...,objk)``), never from domain names:

* all groundings of one boolean state fluent (``robot-at(?,?)``), and
* for a fluent of arity k >= 2, the groundings that share all arguments but the one at position p
  (``elevator-at-floor(e0,?)``: one group per elevator).

A candidate group G is proved *inductive* by enumeration over the compiled CPTs. Next-state variables are
independent given (s, a), so, writing ``p_i(s, a) = P(x'_i = true | s, a)``:

* **at most one** is preserved from every state with at most one member of G true iff, for every pair i != j of G,
  ``p_i(s, a) * p_j(s, a) = 0`` on every assignment of ``parents(i) | parents(j)`` that has at most one member of G
  true, under every legal flat action. (The enumeration is exact: an assignment of that union with at most one
  member true extends to a full state satisfying the invariant by setting the other members false, and every
  such state restricts to one. The pair test is therefore sound *and* complete for one-step preservation.)
* **exactly one** is preserved iff at most one is, and additionally some member is true with probability 1:
  ``prod_i (1 - p_i(s, a)) = 0``, i.e. ``max_i p_i(s, a) = 1``, on every assignment of the union of the parents of
  all members that has exactly one member true (or none, if some member lies outside that union and could be the
  true one), under every legal flat action. Again sound and complete for one-step preservation.

A group whose preservation holds is an invariant when it also holds in ``init_state``: exactly one member true
initially and the covering test passes gives ``exactly_one``; at most one true gives ``at_most_one``. The method
proves inductive invariants of one group at a time: a group that is invariant only because of another one is
missed (reported as rejected, never wrongly accepted). An ``at_most_one`` group contained in another proved group
is implied by it and dropped. Probabilities below ``_ZERO`` (above ``1 - _ZERO``) count as 0 (1).

``declared`` is the text of the domain's ``state-invariants`` blocks. Parsing it is the compiler's job; this module
never trusts it. Each declared text is returned in ``InvariantReport.declared_unproved`` unless a group of every
state fluent it names was proved, and ``find_invariants`` logs a warning for those.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass

import numpy as np

from planner.mdp import FactoredMDP, Invariant

_LOG = logging.getLogger(__name__)
_NAME = re.compile(r"^(?P<fluent>[^(),\s]+)(?:\((?P<args>[^()]*)\))?$")
_ZERO = 1e-12
DEFAULT_MAX_ASSIGNMENTS = 1 << 22


@dataclass(frozen=True)
class Candidate:
    """A candidate group: ``label`` such as ``elevator-at-floor(e0,?)``; ``members``: sorted state indices."""

    label: str
    fluent: str
    members: tuple[int, ...]


@dataclass(frozen=True)
class InvariantReport:
    """What ``analyse_invariants`` found.

    ``proved``: the invariants (maximal groups); ``rejected``: ``(label, reason)`` for every other candidate;
    ``declared_unproved``: the declared invariant texts that are not backed by a proved group.
    """

    proved: tuple[Invariant, ...]
    labels: tuple[str, ...]
    rejected: tuple[tuple[str, str], ...]
    declared_unproved: tuple[str, ...]


class _TooLarge(Exception):
    """An enumeration would exceed the assignment budget."""


def parse_state_name(name: str) -> tuple[str, tuple[str, ...]] | None:
    """``'at(e0,f1)' -> ('at', ('e0', 'f1'))``, ``'on' -> ('on', ())``; ``None`` if the name has another shape."""
    match = _NAME.match(name)
    if match is None:
        return None
    args = match.group("args")
    if args is None:
        return match.group("fluent"), ()
    parts = tuple(a.strip() for a in args.split(","))
    if any(not a for a in parts):
        return None
    return match.group("fluent"), parts


def candidate_groups(mdp: FactoredMDP) -> tuple[Candidate, ...]:
    """The candidate groups of boolean state variables (at least 2 members each, distinct member sets)."""
    by_fluent: dict[str, list[tuple[int, tuple[str, ...]]]] = {}
    for i, name in enumerate(mdp.state_names):
        parsed = parse_state_name(name)
        if parsed is not None and int(mdp.cardinality[i]) == 2:
            by_fluent.setdefault(parsed[0], []).append((i, parsed[1]))
    found: dict[tuple[int, ...], Candidate] = {}

    def add(label: str, fluent: str, members: list[int]) -> None:
        key = tuple(sorted(members))
        if len(key) >= 2 and key not in found:
            found[key] = Candidate(label, fluent, key)

    for fluent, grounded in sorted(by_fluent.items()):
        arities = {len(args) for _, args in grounded}
        if len(arities) != 1:
            continue
        arity = arities.pop()
        add(f"{fluent}({','.join('?' * arity)})" if arity else fluent, fluent, [i for i, _ in grounded])
        if arity < 2:
            continue
        for pos in range(arity):
            groups: dict[tuple[str, ...], list[int]] = {}
            for i, args in grounded:
                groups.setdefault(args[:pos] + args[pos + 1:], []).append(i)
            for rest, members in sorted(groups.items()):
                shown = list(rest[:pos]) + ["?"] + list(rest[pos:])
                add(f"{fluent}({','.join(shown)})", fluent, members)
    return tuple(found[key] for key in sorted(found, key=lambda k: (found[k].label, k)))


# ------------------------------------------------------------------------------------------- enumeration
def _assignments(mdp: FactoredMDP, variables: list[int], group: set[int], at_least_one: bool,
                 budget: int) -> np.ndarray:
    """Assignments ``(M, len(variables))`` of ``variables`` with at most one group member true.

    With ``at_least_one`` the rows with no member true are kept only when some group member is outside
    ``variables`` (that member may be the true one). Raises ``_TooLarge`` beyond ``budget`` rows.
    """
    members = [k for k, v in enumerate(variables) if v in group]
    others = [k for k, v in enumerate(variables) if v not in group]
    cards = [int(mdp.cardinality[variables[k]]) for k in others]
    n_other = int(np.prod(cards, dtype=np.int64)) if cards else 1
    member_rows = np.eye(len(members), dtype=np.int64)
    if not at_least_one or len(members) < len(group):
        member_rows = np.vstack([np.zeros((1, len(members)), dtype=np.int64), member_rows])
    total = n_other * member_rows.shape[0]
    if total > budget:
        raise _TooLarge(f"{total} parent assignments exceed the budget of {budget}")
    out = np.empty((total, len(variables)), dtype=np.int64)
    if others:
        other_rows = np.stack(np.unravel_index(np.arange(n_other), cards), axis=1)
        out[:, others] = np.repeat(other_rows, member_rows.shape[0], axis=0)
    if members:
        out[:, members] = np.tile(member_rows, (n_other, 1))
    return out


def _p_true(mdp: FactoredMDP, var: int, columns: dict[int, int], rows: np.ndarray) -> np.ndarray:
    """``P(x'_var = true | assignment, class)`` for every row of ``rows``: shape ``(M, n_classes)``."""
    tr = mdp.transitions[var]
    index = tuple(rows[:, columns[p]] for p in tr.parents)
    return tr.table[index][..., 1]


def _joint_classes(mdp: FactoredMDP, variables: list[int]) -> np.ndarray:
    """Distinct rows of the per-variable action classes over all flat actions: ``(Q, len(variables))``."""
    stacked = np.stack([mdp.transitions[v].action_class for v in variables], axis=1)
    return np.unique(stacked, axis=0)


def _pair_exclusive(mdp: FactoredMDP, i: int, j: int, group: set[int], budget: int) -> bool:
    """True iff ``p_i * p_j = 0`` on every assignment of their parents with at most one group member true."""
    variables = sorted(set(mdp.transitions[i].parents) | set(mdp.transitions[j].parents))
    classes = _joint_classes(mdp, [i, j])
    rows = _assignments(mdp, variables, group, at_least_one=False, budget=max(1, budget // len(classes)))
    columns = {v: k for k, v in enumerate(variables)}
    both = _p_true(mdp, i, columns, rows)[:, classes[:, 0]] * _p_true(mdp, j, columns, rows)[:, classes[:, 1]]
    return bool(np.all(both <= _ZERO))


def _covering(mdp: FactoredMDP, members: tuple[int, ...], budget: int) -> bool:
    """True iff some member is true with probability 1 from every state with exactly one member true."""
    group = set(members)
    variables = sorted(set().union(*(mdp.transitions[m].parents for m in members)))
    classes = _joint_classes(mdp, list(members))
    rows = _assignments(mdp, variables, group, at_least_one=True, budget=max(1, budget // len(classes)))
    columns = {v: k for k, v in enumerate(variables)}
    best = np.zeros((rows.shape[0], classes.shape[0]))
    for col, m in enumerate(members):
        np.maximum(best, _p_true(mdp, m, columns, rows)[:, classes[:, col]], out=best)
    return bool(np.all(best >= 1.0 - _ZERO))


def _verdict(mdp: FactoredMDP, cand: Candidate, budget: int) -> tuple[str | None, str]:
    """``(kind or None, reason)`` for one candidate."""
    members = cand.members
    n_init = int(np.sum(mdp.init_state[list(members)]))
    if n_init > 1:
        return None, f"{n_init} members are true in the initial state"
    can_be_true = [m for m in members if float(mdp.transitions[m].table[..., 1].max()) > _ZERO]
    group = set(members)
    try:
        for a, i in enumerate(can_be_true):
            for j in can_be_true[a + 1:]:
                if not _pair_exclusive(mdp, i, j, group, budget):
                    return None, (f"{mdp.state_names[i]} and {mdp.state_names[j]} can become true together "
                                  f"from a state with at most one member true")
        if n_init == 1 and _covering(mdp, members, budget):
            return "exactly_one", "proved"
    except _TooLarge as exc:
        return None, f"not proved: {exc}"
    return "at_most_one", "proved"


def _declared_unproved(declared: tuple[str, ...], proved_fluents: set[str], all_fluents: set[str]) -> list[str]:
    unproved = []
    for text in declared:
        named = {f for f in all_fluents if re.search(rf"(?<![\w-]){re.escape(f)}(?![\w-])", text)}
        if not named or not named <= proved_fluents:
            unproved.append(text)
    return unproved


def analyse_invariants(mdp: FactoredMDP, declared: tuple[str, ...] = (),
                       max_assignments: int = DEFAULT_MAX_ASSIGNMENTS) -> InvariantReport:
    """Prove the candidate groups of ``mdp`` (see the module docstring); ``max_assignments`` bounds each
    enumeration (rows x joint action classes); a candidate beyond it is rejected as "not proved"."""
    if max_assignments < 1:
        raise ValueError(f"max_assignments must be positive, got {max_assignments}")
    if isinstance(declared, str):
        raise ValueError("declared must be a tuple of invariant texts, not one string")
    candidates = candidate_groups(mdp)
    accepted: list[tuple[Candidate, str]] = []
    rejected: list[tuple[str, str]] = []
    for cand in candidates:
        kind, reason = _verdict(mdp, cand, max_assignments)
        if kind is None:
            rejected.append((cand.label, reason))
        else:
            accepted.append((cand, kind))
    kept: list[tuple[Candidate, str]] = []
    for cand, kind in accepted:
        covered = kind == "at_most_one" and any(
            other is not cand and set(cand.members) < set(other.members) for other, _ in accepted)
        if covered:
            rejected.append((cand.label, "implied by a larger proved group"))
        else:
            kept.append((cand, kind))
    all_fluents = {c.fluent for c in candidates}
    unproved = _declared_unproved(tuple(declared), {c.fluent for c, _ in kept}, all_fluents)
    return InvariantReport(
        proved=tuple(Invariant(kind, cand.members) for cand, kind in kept),  # type: ignore[arg-type]
        labels=tuple(cand.label for cand, _ in kept),
        rejected=tuple(rejected),
        declared_unproved=tuple(unproved),
    )


def find_invariants(mdp: FactoredMDP, declared: tuple[str, ...] = ()) -> tuple[Invariant, ...]:
    """The exactly-one / at-most-one groups proved on ``mdp`` (see the module docstring).

    Declared invariant texts that no proved group backs are logged as warnings, never trusted.
    """
    report = analyse_invariants(mdp, declared)
    for text in report.declared_unproved:
        _LOG.warning("declared state invariant not proved on %s (not used): %s", mdp.name, text.strip())
    return report.proved
