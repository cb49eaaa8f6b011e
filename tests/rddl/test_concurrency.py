"""Legal actions generated from the constraints (issue 13): concurrency bounded by action preconditions such as
``sum <= K`` instead of ``max-nondef-actions``, as in the IPPC 2018 domains. Data: ``tests/data/concurrency`` (see its
README)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from planner.rddl import (
    RDDLError,
    actions,
    catalog,
    compile_files,
    compile_text,
    read_rddl,
    repository,
)
from planner.rddl import expr as E
from planner.rddl.actions import MAX_CANDIDATES, legal_actions, possible_actions
from planner.rddl.ground import GroundTask, ground
from planner.rddl.intervals import bounds
from planner.rddl.parse import parse
from tests.rddl.oracle_pyrddlgym import PyRDDLGymOracle

DATA = Path(__file__).parent.parent / "data" / "concurrency"
CREW = DATA / "crew_domain.rddl", DATA / "crew_instance.rddl"
PICK = DATA / "pick_domain.rddl", DATA / "pick_instance40.rddl"
PICK_BOUND = "( sum_{?i : item} [ pick(?i) ] ) <= MAX_PICKS;"


def _task(domain: str, instance: str, source: str = "<text>") -> GroundTask:
    return ground(parse(domain, instance, f"{source}:domain", f"{source}:instance"))


def _file_task(domain: Path, instance: Path) -> GroundTask:
    return ground(parse(read_rddl(domain), read_rddl(instance), str(domain), str(instance)))


def _brute_force(task: GroundTask) -> np.ndarray:
    """All 2^n joint actions sorted by (number of true fluents, their indices), filtered by every constraint."""
    n = len(task.action_names)
    ordered = sorted(itertools.product((0, 1), repeat=n),
                     key=lambda row: (sum(row), [f for f in range(n) if row[f]]))
    rows = np.array(ordered, dtype=bool)
    legal = np.ones(rows.shape[0], dtype=bool)
    for constraint in task.constraints:
        legal &= np.broadcast_to(E.evaluate(constraint.expr, lambda f: rows[:, f.index]) != 0, legal.shape)
    return rows[legal]


def test_crew_legal_actions_are_the_brute_force_filter_of_all_joint_actions() -> None:
    task = _file_task(*CREW)
    assert not task.max_nondef_declared and len(task.action_names) == 9
    legal = legal_actions(task)
    expected = _brute_force(task)
    assert legal.shape == expected.shape and np.array_equal(legal, expected)
    # the bounds prune: fewer candidates than the 2^9 joint actions (work(w3) is never listed: SKILLED(w3) = false)
    candidates = possible_actions(task)
    assert candidates.shape[0] < 2 ** 9
    assert not candidates[:, task.action_names.index("work(w3)")].any()


def test_crew_legality_agrees_with_pyrddlgym() -> None:
    mdp = compile_files(*CREW)
    oracle = PyRDDLGymOracle(*CREW)
    columns = oracle.action_columns(mdp.action_fluents)
    n = len(mdp.action_fluents)
    ours = {tuple(row) for row in mdp.actions.astype(int)}
    for row in itertools.product((0, 1), repeat=n):
        vector = np.zeros(n, dtype=bool)
        vector[columns] = np.array(row, dtype=bool)
        assert oracle.legal(vector) == (row in ours), row


def test_forty_fluents_with_at_most_two_true_give_exactly_the_small_combinations() -> None:
    task = _file_task(*PICK)
    assert len(task.action_names) == 40 and not task.max_nondef_declared
    candidates = possible_actions(task)
    legal = compile_files(*PICK).actions
    assert candidates.shape[0] == legal.shape[0] == math.comb(40, 0) + math.comb(40, 1) + math.comb(40, 2)
    expected = np.zeros_like(legal)
    combos = [(), *((f,) for f in range(40)), *itertools.combinations(range(40), 2)]
    for r, combo in enumerate(combos):
        expected[r, list(combo)] = True
    assert np.array_equal(legal, expected)


def test_a_bound_mixed_with_state_fluents_bounds_the_candidates_and_becomes_a_legality_factor() -> None:
    """``sum pick <= MAX_PICKS + there(i01)`` allows 3 picks in some state: the candidates have at most 3; the
    legality reads ``there(i01)`` alone."""
    domain = read_rddl(PICK[0]).replace(PICK_BOUND, "( sum_{?i : item} [ pick(?i) ] ) <= MAX_PICKS + there(i01);")
    task = _task(domain, read_rddl(PICK[1]))
    candidates = possible_actions(task)
    assert candidates.shape[0] == sum(math.comb(40, k) for k in range(4))
    legal, factors = actions.legality(task)
    assert np.array_equal(legal, candidates)
    there = task.state_names.index("there(i01)")
    (factor,) = factors
    assert factor.parents == (there,)
    picks = candidates.sum(axis=1)
    assert np.array_equal(factor.table[0][factor.action_class], picks <= 2)
    assert factor.table[1].all()


def _line_of(text: str, needle: str) -> int:
    return text[:text.index(needle)].count("\n") + 1


def test_no_bound_is_an_error_at_the_instance_block(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(actions, "MAX_CANDIDATES", 20_000)
    domain = read_rddl(PICK[0]).replace(PICK_BOUND, "")
    instance = read_rddl(PICK[1])
    with pytest.raises(RDDLError, match=rf"^<text>:instance:{_line_of(instance, 'instance pick_40')}: more than "
                                        "20000 candidate joint actions") as info:
        compile_text(domain, instance)
    message = str(info.value)
    assert "does not bound concurrency with max-nondef-actions" in message and "pick(i01)" in message
    assert "lower max-nondef-actions" not in message and "instance pick_40 {" in message


def test_a_state_dependent_bound_is_named_where_it_is_written(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(actions, "MAX_CANDIDATES", 20_000)
    domain = read_rddl(PICK[0]).replace(PICK_BOUND, "forall_{?i : item} [ pick(?i) => there(?i) ];")
    with pytest.raises(RDDLError, match=rf"^<text>:domain:{_line_of(domain, 'forall_{?i : item} [ pick')}: "
                                        "more than") as info:
        compile_text(domain, read_rddl(PICK[1]))
    assert "the one shown reads the state" in str(info.value)
    assert "pick(?i) => there(?i)" in str(info.value)


def test_max_nondef_actions_still_bounds_the_candidates() -> None:
    """With a ``max-nondef-actions = 1`` line and no precondition: noop and the 40 single picks."""
    domain = read_rddl(PICK[0]).replace(PICK_BOUND, "")
    instance = read_rddl(PICK[1]).replace("  horizon = 10;", "  max-nondef-actions = 1;\n  horizon = 10;")
    legal = compile_text(domain, instance).actions
    assert legal.shape == (41, 40) and np.array_equal(legal[1:], np.eye(40, dtype=bool))


# ------------------------------------------------------------------------------- interval evaluation
def _random_expr(rng: np.random.Generator, depth: int) -> E.Expr:
    """A random ground expression over action fluents 0-2 and a 3-valued state fluent 0."""
    leaves = [E.Fluent("action", 0), E.Fluent("action", 1), E.Fluent("action", 2), E.Fluent("state", 0),
              E.Const(float(rng.integers(-2, 3))), E.Const(bool(rng.integers(2)))]
    if depth == 0 or rng.random() < 0.25:
        return leaves[int(rng.integers(len(leaves)))]
    op = str(rng.choice(["and", "or", "not", "+", "*", "neg", "<=", "<", ">=", "==", "~=", "min", "max", "<=>",
                         "if", "/", "abs"]))
    if op == "if":
        return E.if_then_else(*(_random_expr(rng, depth - 1) for _ in range(3)))
    arity = 1 if op in ("not", "neg", "abs") else 2 if op in ("<=", "<", ">=", "==", "~=", "<=>", "/") else 3
    return E.apply(op, [_random_expr(rng, depth - 1) for _ in range(arity)])


def test_interval_bounds_hold_every_value_of_random_expressions() -> None:
    rng = np.random.default_rng(0)
    values = np.array(list(itertools.product((0, 1), (0, 1), (0, 1), (0, 1, 2))), dtype=np.float64)  # (24, 4)
    for _ in range(400):
        expr = _random_expr(rng, 4)
        known = rng.integers(0, 3, size=3)  # per action fluent: 0 or 1 fixed, 2 unknown
        rows = values[np.all((known == 2) | (values[:, :3] == known), axis=1)]

        def column(f: E.Fluent, rows: np.ndarray = rows) -> np.ndarray:
            return rows[:, f.index if f.kind == "action" else 3]

        def interval(f: E.Fluent, known: np.ndarray = known) -> tuple[np.ndarray, np.ndarray]:
            if f.kind == "state":
                return np.asarray(0.0), np.asarray(2.0)
            fixed = known[f.index] != 2
            return np.asarray(known[f.index] if fixed else 0.0), np.asarray(known[f.index] if fixed else 1.0)

        with np.errstate(all="ignore"):
            exact = np.asarray(E.evaluate(expr, column), dtype=np.float64)
            lo, hi = bounds(expr, interval)
        exact = exact[~np.isnan(exact)]
        assert np.all((lo <= exact) & (exact <= hi)), E.to_text(expr, ("s",), ("a0", "a1", "a2"))


# ------------------------------------------------------------------------------------------- IPPC 2018
needs_repository = pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is "
                                      "not installed (pip install -e '.[domains]'; make test installs it)")
IPPC2018 = ["ippc2018/academic_advising:3", "ippc2018/chromatic_dice:1", "ippc2018/cooperative_recon:1",
            "ippc2018/manufacturer:1"]


def _exact_env(state: np.ndarray, action: np.ndarray) -> E.Env:
    return lambda f: np.asarray(state[f.index] if f.kind == "state" else action[f.index])


@needs_repository
@pytest.mark.parametrize("name", IPPC2018)
def test_ippc2018_candidates_hold_every_action_legal_in_random_states(name: str) -> None:
    """These instances bound concurrency by preconditions only (no max-nondef-actions): the candidates are few, and
    every joint action that the ground preconditions accept in a random state, grown one random fluent at a time
    while it stays legal, is among them."""
    files = catalog.find(name)
    task = _file_task(files.domain_path, files.instance_path)
    assert not task.max_nondef_declared
    candidates = possible_actions(task)
    assert candidates.shape[0] < MAX_CANDIDATES and not candidates[0].any()
    listed = {row.tobytes() for row in candidates}
    rng = np.random.default_rng(1)
    n, cards = len(task.action_names), task.cardinalities
    checked = 0
    for _ in range(20):
        state = rng.integers(0, cards)
        action = np.zeros(n, dtype=bool)
        for f in rng.permutation(n):
            action[f] = True
            if all(E.evaluate(c.expr, _exact_env(state, action)) for c in task.constraints):
                assert action.tobytes() in listed, [task.action_names[g] for g in np.flatnonzero(action)]
                checked += 1
            else:
                action[f] = False
    assert checked > 0
