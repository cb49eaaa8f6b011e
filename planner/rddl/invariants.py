"""Exactly-one / at-most-one groups of boolean state variables, proved on a compiled ``FactoredMDP``.

Candidates come from the structure of the state names only (``fluent(obj1,...,objk)``), never from domain names:

* all groundings of one boolean state fluent (``robot-at(?,?)``), and
* for a fluent of arity k >= 2, the groundings that agree on the arguments outside a set of free positions:
  all arguments but one (``elevator-at-floor(e0,?)``: one group per elevator), or fewer
  (``agentAt(a1,?,?)``: one group per agent). Groups with the same members are tried once.

A candidate group G is proved *inductive* by enumeration over the compiled CPTs. Next-state variables are
independent given (s, a), so, writing ``p_i(s, a) = P(x'_i = true | s, a)``:

* **at most one** is preserved from every state with at most one member of G true iff, for every pair i != j of G,
  ``p_i(s, a) * p_j(s, a) = 0`` on every assignment of ``parents(i) | parents(j)`` that has at most one member of G
  true, under every legal flat action. (The enumeration is exact: an assignment of that union with at most one
  member true extends to a full state satisfying the invariant by setting the other members false, and every
  such state restricts to one. The pair test is therefore sound *and* complete for one-step preservation.)
* **exactly one** is preserved iff at most one is, and additionally some member is true with probability 1:
  ``prod_i (1 - p_i(s, a)) = 0``, i.e. ``max_i p_i(s, a) = 1``, from every state with exactly one member true,
  under every legal flat action. For each possible true member m (the others false) the members whose
  ``p_i`` is 0 on every assignment of their parents cannot help and are left out (the robot cannot jump across
  the grid); the union of the parents of the remaining members is enumerated jointly. Again sound and complete for
  one-step preservation, and small when the dynamics are local.

A group whose preservation holds is an invariant when it also holds in ``init_state``: exactly one member true
initially and the covering test passes gives ``exactly_one``; at most one true gives ``at_most_one``. A group of
which at most one member can ever be true (true initially or with positive probability in some CPT entry) is
trivially at-most-one and is dropped as useless. An ``at_most_one`` group contained in another proved group is
implied by it and dropped. The method proves inductive invariants one group at a time: a group that is invariant
only because another one is (or because some states are unreachable for other reasons) is missed, i.e. rejected,
never wrongly accepted. Probabilities below ``_ZERO`` (above ``1 - _ZERO``) count as 0 (1). An enumeration
beyond ``max_assignments`` rows rejects the group (or downgrades exactly-one to at-most-one) with the reason.

``declared`` holds the domain's ``state-invariants``, grounded to text by the compiler (``((at(e0,f0) +
at(e0,f1)) == 1.0) ^ (...)``). They are never trusted: a declared text is *backed* only when it is a conjunction
of ``(sum of state fluents) <= 1`` (implied by a proved group containing those fluents) or ``== 1`` (implied by a
proved exactly-one group with exactly those members). Every other declared text (other bounds, other shapes, or
not implied) is returned in ``InvariantReport.declared_unproved`` and logged as a warning by ``find_invariants``.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from planner.mdp import FactoredMDP, Invariant
from planner.rddl.naming import split_ground_name

_LOG = logging.getLogger(__name__)
_ZERO = 1e-12
DEFAULT_MAX_ASSIGNMENTS = 1 << 22
_CHUNK = 1 << 14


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
    try:
        return split_ground_name(name)
    except ValueError:
        return None


def candidate_groups(mdp: FactoredMDP) -> tuple[Candidate, ...]:
    """The candidate groups of boolean state variables (at least 2 members each, distinct member sets)."""
    by_fluent: dict[str, list[tuple[int, tuple[str, ...]]]] = {}
    for i, name in enumerate(mdp.state_names):
        parsed = parse_state_name(name)
        named = bool(mdp.value_names and mdp.value_names[i])  # a two-valued enum is not a boolean
        if parsed is not None and int(mdp.cardinality[i]) == 2 and not named:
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
        if arity == 0:
            continue
        for n_free in range(arity, 0, -1):
            for free in itertools.combinations(range(arity), n_free):
                groups: dict[tuple[str, ...], list[int]] = {}
                for i, args in grounded:
                    groups.setdefault(tuple("?" if k in free else a for k, a in enumerate(args)), []).append(i)
                for shown, members in sorted(groups.items()):
                    add(f"{fluent}({','.join(shown)})", fluent, members)
    return tuple(found[key] for key in sorted(found, key=lambda k: (found[k].label, k)))


# ------------------------------------------------------------------------------------------- enumeration
def _assignment_chunks(mdp: FactoredMDP, variables: list[int], group: set[int],
                       budget: int) -> Iterator[np.ndarray]:
    """Assignments of ``variables`` with at most one ``group`` member true, in chunks ``(<= _CHUNK, len(variables))``.

    Chunks let a refutation stop early; raises ``_TooLarge`` (on the first ``next``) beyond ``budget`` rows.
    """
    members = [k for k, v in enumerate(variables) if v in group]
    others = [k for k, v in enumerate(variables) if v not in group]
    cards = [int(mdp.cardinality[variables[k]]) for k in others]
    n_other = int(np.prod(cards, dtype=np.int64)) if cards else 1
    member_rows = np.vstack([np.zeros((1, len(members)), dtype=np.int64), np.eye(len(members), dtype=np.int64)])
    total = n_other * member_rows.shape[0]
    if total > budget:
        raise _TooLarge(f"{total} parent assignments exceed the budget of {budget}")
    for start in range(0, total, _CHUNK):
        flat = np.arange(start, min(total, start + _CHUNK))
        out = np.empty((len(flat), len(variables)), dtype=np.int64)
        if others:
            out[:, others] = np.stack(np.unravel_index(flat // member_rows.shape[0], cards), axis=1)
        if members:
            out[:, members] = member_rows[flat % member_rows.shape[0]]
        yield out


def _p_true(mdp: FactoredMDP, var: int, columns: dict[int, int], rows: np.ndarray) -> np.ndarray:
    """``P(x'_var = true | assignment, class)`` for every row of ``rows``: shape ``(M, n_classes)``."""
    tr = mdp.transitions[var]
    if not tr.parents:
        return np.broadcast_to(tr.table[..., 1], (rows.shape[0], tr.n_classes))
    index = tuple(rows[:, columns[p]] for p in tr.parents)
    return tr.table[index][..., 1]


def _joint_classes(mdp: FactoredMDP, variables: list[int]) -> np.ndarray:
    """Distinct rows of the per-variable action classes over all flat actions: ``(Q, len(variables))``."""
    stacked = np.stack([mdp.transitions[v].action_class for v in variables], axis=1)
    return np.unique(stacked, axis=0)


def _sources(mdp: FactoredMDP, var: int, group: set[int], budget: int) -> set[int | None]:
    """The group members whose truth can make ``x'_var`` possibly true: for every assignment of ``var``'s parents
    with at most one group member true and ``P(x'_var = true) > 0`` under some action, the member of the group
    that is true among the parents, or ``None`` when none of them is."""
    variables = list(mdp.transitions[var].parents)
    columns = {v: k for k, v in enumerate(variables)}
    member_cols = [k for k, v in enumerate(variables) if v in group]
    found: set[int | None] = set()
    for rows in _assignment_chunks(mdp, variables, group, max(1, budget // mdp.transitions[var].n_classes)):
        on = rows[(_p_true(mdp, var, columns, rows) > _ZERO).any(axis=1)][:, member_cols]
        some = on.any(axis=1)
        if member_cols:
            found |= {variables[member_cols[k]] for k in np.unique(on[some].argmax(axis=1))}
        if not some.all():
            found.add(None)
    return found


def _compatible(src_i: set[int | None], src_j: set[int | None], parents_i: set[int], parents_j: set[int]) -> bool:
    """Whether one state with at most one group member true can realise a source of i and a source of j."""
    for a in src_i:
        for b in src_j:
            if a is not None and b is not None:
                ok = a == b
            elif a is not None:
                ok = a not in parents_j
            elif b is not None:
                ok = b not in parents_i
            else:
                ok = True
            if ok:
                return True
    return False


def _pair_exclusive(mdp: FactoredMDP, i: int, j: int, group: set[int], budget: int) -> bool:
    """True iff ``p_i * p_j = 0`` on every assignment of their parents with at most one group member true."""
    variables = sorted(set(mdp.transitions[i].parents) | set(mdp.transitions[j].parents))
    classes = _joint_classes(mdp, [i, j])
    columns = {v: k for k, v in enumerate(variables)}
    for rows in _assignment_chunks(mdp, variables, group, max(1, budget // len(classes))):
        both = _p_true(mdp, i, columns, rows)[:, classes[:, 0]] * _p_true(mdp, j, columns, rows)[:, classes[:, 1]]
        if np.any(both > _ZERO):
            return False
    return True


def _fixed_assignments(mdp: FactoredMDP, variables: list[int], fixed: dict[int, int], budget: int) -> np.ndarray:
    """Assignments ``(M, len(variables))``: variables in ``fixed`` take their value, the others every value."""
    free = [k for k, v in enumerate(variables) if v not in fixed]
    cards = [int(mdp.cardinality[variables[k]]) for k in free]
    total = int(np.prod(cards, dtype=np.int64)) if cards else 1
    if total > budget:
        raise _TooLarge(f"{total} parent assignments exceed the budget of {budget}")
    out = np.empty((total, len(variables)), dtype=np.int64)
    for k, v in enumerate(variables):
        if v in fixed:
            out[:, k] = fixed[v]
    if free:
        out[:, free] = np.stack(np.unravel_index(np.arange(total), cards), axis=1)
    return out


def _max_p_true(mdp: FactoredMDP, variables: list[int], fixed: dict[int, int], budget: int) -> np.ndarray:
    """``max_i P(x'_i = true)`` over ``variables`` for every assignment of their parents that agrees with
    ``fixed`` and every flat action: shape ``(M, Q)`` (Q distinct joint action classes)."""
    union = sorted(set().union(*(mdp.transitions[v].parents for v in variables)))
    classes = _joint_classes(mdp, variables)
    rows = _fixed_assignments(mdp, union, fixed, max(1, budget // len(classes)))
    columns = {v: k for k, v in enumerate(union)}
    best = np.zeros((rows.shape[0], classes.shape[0]))
    for col, v in enumerate(variables):
        np.maximum(best, _p_true(mdp, v, columns, rows)[:, classes[:, col]], out=best)
    return best


def _covering(mdp: FactoredMDP, members: tuple[int, ...], budget: int) -> bool:
    """True iff some member is true with probability 1 from every state with exactly one member true.

    For each possible true member m (the others false), members whose probability of becoming true is always 0
    cannot cover and are left out; the union of the parents of the remaining ones is enumerated jointly.
    """
    for m in members:
        fixed = {v: int(v == m) for v in members}
        relevant = [i for i in members if float(_max_p_true(mdp, [i], fixed, budget).max()) > _ZERO]
        if not relevant or not np.all(_max_p_true(mdp, relevant, fixed, budget) >= 1.0 - _ZERO):
            return False
    return True


def _verdict(mdp: FactoredMDP, cand: Candidate, budget: int) -> tuple[str | None, str]:
    """``(kind or None, reason)`` for one candidate."""
    members = cand.members
    if any(p >= mdp.n_states for m in members for p in mdp.transitions[m].parents):
        return None, "not proved: a member's CPT reads intermediate variables"
    n_init = int(np.sum(mdp.init_state[list(members)]))
    if n_init > 1:
        return None, f"{n_init} members are true in the initial state"
    can_be_true = [m for m in members if float(mdp.transitions[m].table[..., 1].max()) > _ZERO]
    if len(set(can_be_true) | {m for m in members if mdp.init_state[m]}) < 2:
        return None, "trivial: at most one member can ever be true"
    group = set(members)
    try:
        sources = {i: _sources(mdp, i, group, budget) for i in can_be_true}
        parents = {i: set(mdp.transitions[i].parents) for i in can_be_true}
        for a, i in enumerate(can_be_true):
            for j in can_be_true[a + 1:]:
                if not _compatible(sources[i], sources[j], parents[i], parents[j]):
                    continue  # no state satisfying the group makes both possible: exclusive without enumeration
                if not _pair_exclusive(mdp, i, j, group, budget):
                    return None, (f"{mdp.state_names[i]} and {mdp.state_names[j]} can become true together "
                                  f"from a state with at most one member true")
    except _TooLarge as exc:
        return None, f"not proved: {exc}"
    try:
        if n_init == 1 and _covering(mdp, members, budget):
            return "exactly_one", "proved"
    except _TooLarge as exc:
        return "at_most_one", f"proved at most one; exactly one not proved: {exc}"
    return "at_most_one", "proved"


def _strip_outer(text: str) -> str:
    """``text`` without parentheses that enclose all of it."""
    text = text.strip()
    while text.startswith("(") and text.endswith(")"):
        depth = 0
        for k, ch in enumerate(text):
            depth += {"(": 1, ")": -1}.get(ch, 0)
            if depth == 0 and k < len(text) - 1:
                return text
        text = text[1:-1].strip()
    return text


def _split_top(text: str, sep: str) -> list[str]:
    """``text`` split at the occurrences of ``sep`` outside parentheses."""
    parts, depth, start, k = [], 0, 0, 0
    while k < len(text):
        ch = text[k]
        depth += {"(": 1, ")": -1}.get(ch, 0)
        if depth == 0 and text.startswith(sep, k):
            parts.append(text[start:k])
            start = k = k + len(sep)
            continue
        k += 1
    return parts + [text[start:]]


def _declared_backed(text: str, index: dict[str, int], proved: tuple[Invariant, ...]) -> bool:
    """Whether a proved group implies the ground declared invariant ``text``.

    Understood forms (as the compiler renders them): conjunctions (``^``) of ``(x1 + ... + xk) <= 1`` (implied by
    a proved group containing them all) and ``(x1 + ... + xk) == 1`` (implied by a proved exactly-one group with
    exactly these members). Anything else is not backed.
    """
    conjuncts = _split_top(_strip_outer(text), " ^ ")
    if len(conjuncts) > 1:
        return all(_declared_backed(c, index, proved) for c in conjuncts)
    for op in (" <= ", " == "):
        sides = _split_top(_strip_outer(text), op)
        if len(sides) != 2:
            continue
        try:
            if float(sides[1]) != 1.0:
                return False
        except ValueError:
            return False
        terms = [_strip_outer(t) for t in _split_top(_strip_outer(sides[0]), " + ")]
        if any(t not in index for t in terms):
            return False
        members = {index[t] for t in terms}
        if op == " <= ":
            return any(members <= set(inv.members) for inv in proved)
        return any(inv.kind == "exactly_one" and members == set(inv.members) for inv in proved)
    return False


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
    proved = tuple(Invariant(kind, cand.members) for cand, kind in kept)  # type: ignore[arg-type]
    index = {name: i for i, name in enumerate(mdp.state_names)}
    return InvariantReport(
        proved=proved,
        labels=tuple(cand.label for cand, _ in kept),
        rejected=tuple(rejected),
        declared_unproved=tuple(text for text in declared if not _declared_backed(text, index, proved)),
    )


def find_invariants(mdp: FactoredMDP, declared: tuple[str, ...] = ()) -> tuple[Invariant, ...]:
    """The exactly-one / at-most-one groups proved on ``mdp`` (see the module docstring).

    Declared invariant texts that no proved group backs are logged as warnings, never trusted.
    """
    report = analyse_invariants(mdp, declared)
    for text in report.declared_unproved:
        _LOG.warning("declared state invariant not proved on %s (not used): %s", mdp.name, text.strip())
    return report.proved
