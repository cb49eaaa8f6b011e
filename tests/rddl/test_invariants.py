"""Tests of planner.rddl.invariants on hand-built FactoredMDPs with known answers, and against brute force."""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable

import numpy as np
import pytest

from planner.mdp import FactoredMDP, Invariant, RewardTerm, Transition
from planner.rddl.invariants import analyse_invariants, candidate_groups, find_invariants, parse_state_name

PTrue = Callable[[int, dict[int, int], int], float]


def make_mdp(names: list[str], parents: list[tuple[int, ...]], p_true: PTrue, n_actions: int,
             init: list[int]) -> FactoredMDP:
    """A boolean MDP whose CPT of variable i is ``p_true(i, {parent: value}, flat action)``.

    Flat action 0 is noop, flat action k sets action fluent k-1; every flat action is its own class.
    """
    transitions = []
    for i, par in enumerate(parents):
        table = np.zeros((2,) * len(par) + (n_actions, 2))
        for values in itertools.product((0, 1), repeat=len(par)):
            for a in range(n_actions):
                p = p_true(i, dict(zip(par, values, strict=True)), a)
                table[values + (a,)] = (1.0 - p, p)
        transitions.append(Transition(par, np.arange(n_actions), table))
    actions = np.zeros((n_actions, n_actions - 1), dtype=bool)
    actions[np.arange(1, n_actions), np.arange(n_actions - 1)] = True
    reward = RewardTerm((), np.zeros(n_actions, dtype=np.int32), np.zeros(1))
    return FactoredMDP(
        name="hand", domain="hand", state_names=tuple(names), cardinality=np.full(len(names), 2),
        action_fluents=tuple(f"act{k}" for k in range(1, n_actions)), actions=actions,
        transitions=tuple(transitions), rewards=(reward,), init_state=np.array(init), horizon=5,
    ).validate()


def line_robot(init: list[int], vanish: float = 0.0) -> FactoredMDP:
    """A robot on cells c0..c3: actions noop / left / right; moving it vanishes with probability ``vanish``."""
    n = 4
    names = [f"at(c{k})" for k in range(n)]
    parents = [tuple(j for j in (k - 1, k, k + 1) if 0 <= j < n) for k in range(n)]

    def p_true(i: int, pa: dict[int, int], a: int) -> float:
        here = pa[i] == 1
        if a == 0:
            return float(here)
        step = -1 if a == 1 else 1
        target_of_here = min(max(i + step, 0), n - 1)
        if here and target_of_here == i:
            return 1.0
        arriving = pa.get(i - step, 0) == 1
        return (1.0 - vanish) if arriving else 0.0

    return make_mdp(names, parents, p_true, 3, init)


def two_elevators(init: list[int]) -> FactoredMDP:
    """Elevators e0, e1 on floors f0..f2; action 2e+1 moves elevator e up, 2e+2 moves it down (deterministic)."""
    floors = 3
    names = [f"at(e{e},f{f})" for e in range(2) for f in range(floors)]
    parents = []
    for e in range(2):
        for f in range(floors):
            parents.append(tuple(e * floors + g for g in (f - 1, f, f + 1) if 0 <= g < floors))

    def p_true(i: int, pa: dict[int, int], a: int) -> float:
        e, f = divmod(i, floors)
        moving = a in (2 * e + 1, 2 * e + 2)
        if not moving:
            return float(pa[i])
        step = 1 if a == 2 * e + 1 else -1
        if pa[i] and not 0 <= f + step < floors:
            return 1.0
        return float(pa.get(e * floors + f - step, 0))

    return make_mdp(names, parents, p_true, 5, init)


def kinds(mdp: FactoredMDP, invariants: tuple[Invariant, ...]) -> set[tuple[str, tuple[str, ...]]]:
    return {(inv.kind, tuple(mdp.state_names[m] for m in inv.members)) for inv in invariants}


# ---------------------------------------------------------------------------------------------- known answers
def test_parse_state_name() -> None:
    assert parse_state_name("elevator-at-floor(e0,f1)") == ("elevator-at-floor", ("e0", "f1"))
    assert parse_state_name("running(c1)") == ("running", ("c1",))
    assert parse_state_name("hold") == ("hold", ())
    assert parse_state_name("bad(") is None
    assert parse_state_name("bad(a,,b)") is None


def test_candidates_from_name_structure() -> None:
    mdp = two_elevators([1, 0, 0, 0, 0, 1])
    labels = {c.label for c in candidate_groups(mdp)}
    assert labels == {"at(?,?)", "at(e0,?)", "at(e1,?)", "at(?,f0)", "at(?,f1)", "at(?,f2)"}


def test_deterministic_robot_is_exactly_one() -> None:
    mdp = line_robot([0, 1, 0, 0])
    assert kinds(mdp, find_invariants(mdp)) == {("exactly_one", tuple(f"at(c{k})" for k in range(4)))}


def test_vanishing_robot_is_at_most_one() -> None:
    mdp = line_robot([0, 1, 0, 0], vanish=0.1)
    assert kinds(mdp, find_invariants(mdp)) == {("at_most_one", tuple(f"at(c{k})" for k in range(4)))}


def test_preserved_but_false_initially_is_rejected() -> None:
    mdp = line_robot([1, 0, 1, 0])
    report = analyse_invariants(mdp)
    assert report.proved == ()
    assert report.rejected == (("at(?)", "2 members are true in the initial state"),)


def test_exactly_one_preserved_but_none_initially_gives_at_most_one() -> None:
    mdp = line_robot([0, 0, 0, 0])
    assert kinds(mdp, find_invariants(mdp)) == {("at_most_one", tuple(f"at(c{k})" for k in range(4)))}


def test_true_initially_but_not_preserved_is_rejected() -> None:
    # Two lights, action k switches light k-1 on; both off initially (at most one holds), but not preserved.
    mdp = make_mdp(["on(l0)", "on(l1)"], [(0,), (1,)],
                   lambda i, pa, a: 1.0 if a == i + 1 else float(pa[i]), 3, [0, 0])
    report = analyse_invariants(mdp)
    assert report.proved == ()
    assert report.rejected[0][0] == "on(?)"
    assert "can become true together" in report.rejected[0][1]


def test_candidates_with_several_free_arguments() -> None:
    names = [f"agentAt(a{a},x{x},y{y})" for a in range(2) for x in range(2) for y in range(2)]
    # action a+1 moves agent a one cell along the cycle x0y0 -> x0y1 -> x1y0 -> x1y1 -> x0y0

    def p_true(i: int, pa: dict[int, int], a: int) -> float:
        agent, cell = divmod(i, 4)
        if a != agent + 1:
            return float(pa[i])
        return float(pa[4 * agent + (cell - 1) % 4])

    mdp = make_mdp(names, [tuple(range(4 * (i // 4), 4 * (i // 4) + 4)) for i in range(8)], p_true, 3,
                   [1, 0, 0, 0, 0, 0, 0, 1])
    labels = {c.label for c in candidate_groups(mdp)}
    assert {"agentAt(?,?,?)", "agentAt(a0,?,?)", "agentAt(a1,?,?)", "agentAt(a0,x1,?)", "agentAt(?,x0,y1)"} <= labels
    assert len(labels) == 1 + 2 * 3 + 4 * 3
    assert kinds(mdp, find_invariants(mdp)) == {("exactly_one", tuple(names[:4])), ("exactly_one", tuple(names[4:]))}


def test_one_group_per_elevator() -> None:
    mdp = two_elevators([1, 0, 0, 0, 0, 1])
    report = analyse_invariants(mdp)
    assert kinds(mdp, report.proved) == {
        ("exactly_one", ("at(e0,f0)", "at(e0,f1)", "at(e0,f2)")),
        ("exactly_one", ("at(e1,f0)", "at(e1,f1)", "at(e1,f2)")),
    }
    assert set(report.labels) == {"at(e0,?)", "at(e1,?)"}
    reasons = dict(report.rejected)
    assert reasons["at(?,?)"] == "2 members are true in the initial state"
    assert "can become true together" in reasons["at(?,f0)"]


def test_budget_rejects_instead_of_guessing() -> None:
    mdp = line_robot([0, 1, 0, 0])
    report = analyse_invariants(mdp, max_assignments=1)
    assert report.proved == ()
    assert "exceed the budget" in report.rejected[0][1]


def test_bad_arguments() -> None:
    mdp = line_robot([0, 1, 0, 0])
    with pytest.raises(ValueError, match="max_assignments must be positive"):
        analyse_invariants(mdp, max_assignments=0)
    with pytest.raises(ValueError, match="tuple of invariant texts"):
        analyse_invariants(mdp, declared="forall_{?e: elevator} [sum_{?f: floor} at(?e,?f) == 1]")  # type: ignore


def test_declared_invariants_are_reported_not_trusted(caplog: pytest.LogCaptureFixture) -> None:
    mdp = make_mdp(["on(l0)", "on(l1)", "at(c0)", "at(c1)"], [(0,), (1,), (2, 3), (2, 3)],
                   lambda i, pa, a: (1.0 if a == i + 1 else float(pa[i])) if i < 2 else float(pa[i]),
                   3, [0, 0, 1, 0])
    # ground texts as the compiler renders state-invariants
    backed = ("((at(c0) + at(c1)) == 1.0)", "(((at(c0) + at(c1)) <= 1.0) ^ ((at(c1) + at(c0)) == 1))",
              "((at(c1)) <= 1.0)")
    unbacked = ("((on(l0) + on(l1)) <= 1.0)",  # false: both lights can be on
                "((at(c0) + at(c1)) <= 2.0)",  # true, but not a form that is checked
                "(on(l0) | at(c0))",  # another shape
                "((at(c0) + at(c1) + on(l0)) == 1.0)",  # no such proved group
                "(((at(c0) + at(c1)) == 1.0) ^ ((on(l0) + on(l1)) <= 1.0))")  # one conjunct not implied
    report = analyse_invariants(mdp, declared=backed + unbacked)
    assert kinds(mdp, report.proved) == {("exactly_one", ("at(c0)", "at(c1)"))}
    assert report.declared_unproved == unbacked
    with caplog.at_level(logging.WARNING, logger="planner.rddl.invariants"):
        find_invariants(mdp, declared=backed + unbacked)
    assert caplog.text.count("declared state invariant not proved") == len(unbacked)
    assert "((on(l0) + on(l1)) <= 1.0)" in caplog.text


# ------------------------------------------------------------------------------------- against brute force
def _brute_verdict(mdp: FactoredMDP, members: tuple[int, ...]) -> str | None:
    """Flat enumeration: the kind of invariant ``members`` is (inductive from every state satisfying it)."""
    n = mdp.n_states
    states = np.array(list(itertools.product((0, 1), repeat=n)))
    count = states[:, list(members)].sum(axis=1)

    def preserved(ok_now: np.ndarray, ok_next: Callable[[np.ndarray], bool]) -> bool:
        for s in states[ok_now]:
            for a in range(mdp.n_actions):
                p = np.array([d[1] for d in mdp.next_distributions(s, a)])
                positive = np.prod(np.where(states == 1, p, 1.0 - p), axis=1) > 0
                if not all(ok_next(c) for c in count[positive]):
                    return False
        return True

    n_init = int(mdp.init_state[list(members)].sum())
    ever_true = {m for m in members if mdp.init_state[m] or any(
        mdp.next_distributions(s, a)[m][1] > 0 for s in states for a in range(mdp.n_actions))}
    if len(ever_true) < 2:
        return None  # trivial groups are dropped by design
    if n_init > 1 or not preserved(count <= 1, lambda c: c <= 1):
        return None
    if n_init == 1 and preserved(count == 1, lambda c: c == 1):
        return "exactly_one"
    return "at_most_one"


def _random_mdp(rng: np.random.Generator) -> FactoredMDP:
    names = ["f(a0,b0)", "f(a0,b1)", "f(a1,b0)", "f(a1,b1)", "g"]
    n = len(names)
    parents = [tuple(sorted(rng.choice(n, size=int(rng.integers(0, 4)), replace=False))) for _ in range(n)]
    values = np.array([0.0, 1.0, 0.5])
    tables = {(i, k): values[rng.choice(3, p=[0.55, 0.35, 0.1])]
              for i in range(n) for k in range(2 ** len(parents[i]) * 3)}

    def p_true(i: int, pa: dict[int, int], a: int) -> float:
        flat = int("".join(str(pa[p]) for p in parents[i]) or "0", 2) * 3 + a
        return float(tables[(i, flat)])

    init = [0] * n
    init[int(rng.integers(0, n))] = 1
    return make_mdp(names, parents, p_true, 3, init)


def _token_mdp(rng: np.random.Generator) -> FactoredMDP:
    """A token moving among the four ``f`` cells by a random map per action, with random perturbations."""
    names = ["f(a0,b0)", "f(a0,b1)", "f(a1,b0)", "f(a1,b1)", "g"]
    successor = rng.integers(0, 4, size=(3, 4))
    noise = {}
    for _ in range(int(rng.integers(0, 3))):
        noise[(int(rng.integers(0, 4)), int(rng.integers(0, 4)), int(rng.integers(0, 3)))] = float(
            rng.choice([0.0, 0.5, 1.0]))

    def p_true(i: int, pa: dict[int, int], a: int) -> float:
        if i == 4:
            return 0.5
        on = [j for j in range(4) if pa[j]]
        if len(on) != 1:
            return float(len(on) > 1 and i == on[0])
        return noise.get((i, on[0], a), float(successor[a, on[0]] == i))

    init = [0] * 5
    if rng.random() < 0.8:
        init[int(rng.integers(0, 4))] = 1
    return make_mdp(names, [(0, 1, 2, 3)] * 4 + [(4,)], p_true, 3, init)


@pytest.mark.parametrize("family", [_random_mdp, _token_mdp])
def test_random_mdps_match_brute_force(family: Callable[[np.random.Generator], FactoredMDP]) -> None:
    rng = np.random.default_rng(20261213)
    n_proved = {"exactly_one": 0, "at_most_one": 0}
    for _ in range(150):
        mdp = family(rng)
        report = analyse_invariants(mdp)
        expected = {}
        for cand in candidate_groups(mdp):
            kind = _brute_verdict(mdp, cand.members)
            if kind is not None:
                expected[cand.members] = kind
        maximal = {m: k for m, k in expected.items()
                   if k == "exactly_one" or not any(set(m) < set(o) for o in expected)}
        assert {inv.members: inv.kind for inv in report.proved} == maximal
        for kind in maximal.values():
            n_proved[kind] += 1
    # each family does exercise proofs, not only rejections
    assert n_proved["at_most_one"] >= 10 and (family is _random_mdp or n_proved["exactly_one"] >= 10)


def test_proved_invariants_hold_on_reachable_states() -> None:
    rng = np.random.default_rng(7)
    for k in range(80):
        mdp = (_random_mdp if k % 2 else _token_mdp)(rng)
        frontier = {tuple(int(v) for v in mdp.init_state)}
        seen = set(frontier)
        while frontier:
            new = set()
            for s in frontier:
                for a in range(mdp.n_actions):
                    p = np.array([d[1] for d in mdp.next_distributions(np.array(s), a)])
                    choices = [(0, 1) if 0 < q < 1 else ((1,) if q >= 1 else (0,)) for q in p]
                    new |= set(itertools.product(*choices)) - seen
            seen |= new
            frontier = new
        for inv in find_invariants(mdp):
            for s in seen:
                total = sum(s[m] for m in inv.members)
                assert total == 1 if inv.kind == "exactly_one" else total <= 1


def test_long_line_with_local_blockers_is_exactly_one() -> None:
    # 30 cells, each with a constant 'blocked' flag that stops the robot entering it: the union of all parents has
    # 30 non-member flags (2^30 assignments), but only neighbours of the robot's cell can become true.
    n = 30
    names = [f"at(c{k:02d})" for k in range(n)] + [f"blocked(c{k:02d})" for k in range(n)]
    parents = [tuple(sorted({j for j in (k - 1, k, k + 1) if 0 <= j < n} | {n + k, n + min(k + 1, n - 1)}))
               for k in range(n)] + [(n + k,) for k in range(n)]

    def p_true(i: int, pa: dict[int, int], a: int) -> float:
        if i >= n:
            return float(pa[i])
        if a == 0:
            return float(pa[i])
        target_blocked = pa[n + min(i + 1, n - 1)] == 1
        if pa[i]:  # moving right out of i unless blocked or at the end
            return 1.0 if (i == n - 1 or target_blocked) else 0.0
        return float(pa.get(i - 1, 0) == 1 and pa[n + i] == 0)

    init = [0] * (2 * n)
    init[0] = 1
    init[n + 5] = 1
    mdp = make_mdp(names, parents, p_true, 2, init)
    report = analyse_invariants(mdp, max_assignments=1 << 16)
    # the blocked flags are constant with exactly one set: also an exactly-one group
    assert kinds(mdp, report.proved) == {("exactly_one", tuple(names[:n])), ("exactly_one", tuple(names[n:]))}


def test_group_that_can_never_be_true_is_dropped_as_trivial() -> None:
    mdp = make_mdp(["gone(c0)", "gone(c1)", "gone(c2)"], [(0,), (1,), (2,)], lambda i, pa, a: 0.0, 2, [0, 1, 0])
    report = analyse_invariants(mdp)
    assert report.proved == ()
    assert report.rejected == (("gone(?)", "trivial: at most one member can ever be true"),)


# --------------------------------------------------------------------------------------- shipped instances
# What the IPPC 2011 domain texts imply (max-nondef-actions = 1 where flags are per action):
# crossing_traffic / navigation: the robot is in at most one cell (it vanishes when hit / may be absent);
# elevators: each elevator is at exactly one floor; recon: each agent at exactly one cell, and pictureTaken is set
# only for the object the single action used the camera on; skill_teaching: updateTurn, answeredRight, hintedRight
# and hintDelayVar are set only for the skill acted upon; game_of_life, sysadmin, traffic: no such group.
EXPECTED_SHIPPED: dict[str, set[tuple[str, str, bool]]] = {  # (kind, fluent, one group per first argument?)
    "crossing_traffic": {("at_most_one", "robot-at", False)},
    "navigation": {("at_most_one", "robot-at", False)},
    "elevators": {("exactly_one", "elevator-at-floor", True)},
    "recon": {("exactly_one", "agentAt", True), ("at_most_one", "pictureTaken", False)},
    "skill_teaching": {("at_most_one", f, False)
                       for f in ("updateTurn", "answeredRight", "hintedRight", "hintDelayVar")},
    "game_of_life": set(),
    "sysadmin": set(),
    "traffic": set(),
}


def _expected_groups(mdp: FactoredMDP, domain: str) -> set[tuple[str, tuple[int, ...]]]:
    groups: set[tuple[str, tuple[int, ...]]] = set()
    for kind, fluent, per_first_argument in EXPECTED_SHIPPED[domain]:
        by_key: dict[tuple[str, ...], list[int]] = {}
        for i, name in enumerate(mdp.state_names):
            parsed = parse_state_name(name)
            if parsed is not None and parsed[0] == fluent:
                by_key.setdefault(parsed[1][:1] if per_first_argument else (), []).append(i)
        groups |= {(kind, tuple(sorted(m))) for m in by_key.values()}
    return groups


def _check_shipped(name: str) -> None:
    from tests.rddl.oracle_instances import compiled

    mdp = compiled(name)
    domain = name.split("_inst_mdp__")[0]
    proved = {(inv.kind, inv.members) for inv in find_invariants(mdp)}
    assert proved == _expected_groups(mdp, domain)
    # and the proved groups hold along random rollouts of the compiled model
    from planner.simulator import Simulator

    rng = np.random.default_rng(5)
    for seed in range(3):
        sim = Simulator(mdp, seed)
        state = sim.reset()
        for t in range(mdp.horizon):
            for kind, members in proved:
                total = int(state[list(members)].sum())
                assert total == 1 if kind == "exactly_one" else total <= 1
            state, _ = sim.step(state, int(rng.integers(mdp.n_actions)), t)


@pytest.mark.parametrize("name", [f"{d}_inst_mdp__{k}" for d in EXPECTED_SHIPPED for k in (1, 10)])
def test_shipped_instances(name: str) -> None:
    _check_shipped(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", [f"{d}_inst_mdp__{k}" for d in EXPECTED_SHIPPED for k in range(2, 10)])
def test_shipped_instances_all(name: str) -> None:
    _check_shipped(name)


def test_declared_invariants_through_the_compiler(caplog: pytest.LogCaptureFixture) -> None:
    """elevators instance 2 with its commented-out invariant restored, plus a declared one that is not proved."""
    from planner.rddl import catalog, compile_text

    files = catalog.find("elevators_inst_mdp__2")
    one_floor = "forall_{?e : elevator} ([sum_{?f: floor} elevator-at-floor(?e, ?f)] == 1);"
    closed = "exists_{?e : elevator} [elevator-closed(?e)];"
    domain = files.domain_path.read_text().replace(
        "state-action-constraints {", f"state-invariants {{ {one_floor} {closed} }};\n\tstate-action-constraints {{")
    with caplog.at_level(logging.WARNING, logger="planner.rddl.invariants"):
        mdp = compile_text(domain, files.instance_path.read_text())
    assert len(mdp.invariants) == 2
    warned = [r.getMessage() for r in caplog.records if r.name == "planner.rddl.invariants"]
    assert len(warned) == 1 and "elevator-closed(e0) | elevator-closed(e1)" in warned[0]
