"""Long and deep RDDL expressions ground without recursion errors: associative chains are flattened, parentheses
collapse at parse time, and the nesting that remains is refused beyond ``MAX_DEPTH`` with file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.rddl import compile_files, compile_text
from planner.rddl import expr as E
from planner.rddl.errors import RDDLError
from planner.rddl.ground import MAX_DEPTH, ground
from planner.rddl.parse import parse
from tests.rddl.toy import DOMAIN, INSTANCE

REWARD = "reward = sum_{?b : box} on(?b);"
CPF = "on'(?b) = if (flip(?b)) then KronDelta(~on(?b)) else Bernoulli(P(?b));"


def with_reward(reward: str) -> str:
    return DOMAIN.replace(REWARD, f"reward = {reward};")


def reward_values(domain: str) -> np.ndarray:
    """R(s, noop) over the four states of the two boxes, in ``itertools.product`` order."""
    mdp = compile_text(domain, INSTANCE)
    states = np.array([[a, b] for a in (0, 1) for b in (0, 1)])
    return np.array([mdp.reward(s, 0) for s in states])


@pytest.mark.parametrize("terms", [600, 5000])
def test_a_long_sum_grounds_and_equals_its_closed_form(terms: int) -> None:
    long_sum = " + ".join(["on(?b)"] * terms)
    assert np.array_equal(reward_values(with_reward(f"sum_{{?b : box}} [{long_sum}]")),
                          reward_values(with_reward(f"sum_{{?b : box}} [{terms} * on(?b)]")))


def test_long_mixed_chains_keep_their_terms_in_written_order() -> None:
    """``a - b + c - ...`` and ``a * b * ...`` flatten to the terms as written (constants folded in that order)."""
    chain = " ".join(f"{'+' if k % 3 else '-'} {k}.5 {'-' if k % 2 else '+'} on(b{1 + k % 2})" for k in range(1, 700))
    task = ground(parse(with_reward(f"1.25 {chain}"), INSTANCE))
    b1, b2 = E.Fluent("state", 0), E.Fluent("state", 1)
    terms, constant = [], 1.25
    for k in range(1, 700):
        constant += (k + 0.5) if k % 3 else -(k + 0.5)
        fluent = b1 if k % 2 == 0 else b2
        terms.append(E.apply("neg", (fluent,)) if k % 2 else fluent)
    assert task.reward == E.Apply("+", (*terms, E.Const(constant)))
    product = ground(parse(with_reward(" * ".join(["P(b2)"] * 500 + ["on(b1)"])), INSTANCE)).reward
    factor = 1.0
    for _ in range(500):
        factor *= 0.9  # multiplied in written order
    assert product == E.Apply("*", (E.Const(factor), b1))


def test_three_thousand_parentheses_are_one_expression() -> None:
    deep = ground(parse(with_reward("sum_{?b : box} " + "(" * 3000 + "on(?b)" + ")" * 3000), INSTANCE))
    assert deep == ground(parse(DOMAIN, INSTANCE))


@pytest.mark.parametrize("shape", [
    lambda inner: f"on(?b) - ({inner})",                      # not associative: every level counts
    lambda inner: f"if (flip(?b)) then ({inner}) else on(?b)",  # stays nested in the ground expression too
    lambda inner: f"max[on(?b), {inner}]",
])
def test_nesting_up_to_the_limit_grounds_and_beyond_is_a_located_error(shape, tmp_path: Path) -> None:
    def cpf(levels: int) -> str:
        inner = "on(?b)"
        for _ in range(levels):
            inner = shape(inner)
        return f"on'(?b) = Bernoulli(min[1, max[0, {inner}]]);"

    def write(levels: int) -> tuple[Path, Path]:
        domain, instance = tmp_path / f"deep{levels}.rddl", tmp_path / "instance.rddl"
        domain.write_text(DOMAIN.replace(CPF, cpf(levels)))
        instance.write_text(INSTANCE)
        return domain, instance

    # Bernoulli, min and max take three levels; each application of ``shape`` one more; the leaves one
    assert compile_files(*write(MAX_DEPTH - 4)).n_states == 2
    domain, instance = write(MAX_DEPTH - 3)
    with pytest.raises(RDDLError) as caught:
        compile_files(domain, instance)
    line = DOMAIN.replace(CPF, "@").split("@")[0].count("\n") + 1
    assert (caught.value.file, caught.value.line) == (str(domain), line)
    assert caught.value.message == (f"the expression is nested more than {MAX_DEPTH} levels deep (long sums, "
                                    "products, conjunctions and disjunctions count as one level); split it into "
                                    "smaller parts (in on')")
