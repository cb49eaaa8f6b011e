"""The decomposition of too-large tables into intermediates (``planner.rddl.decompose``): only where the limit would
refuse a table, the IPPC 2011 files byte-identical to the compiler before it, the decomposed tables equal to the
whole ones, and the error when nothing can be split."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from planner.rddl import expr as E
from planner.rddl import repository
from planner.rddl.decompose import BLOCK_ENTRIES, MAX_SPLITS, Intermediates, decompose
from planner.rddl.limits import CompileLimitError
from planner.rddl.tables import tabulate
from tests.rddl.decomposed import LOW_LIMIT, SMALL_TIREWORLD, compiled_with_limit
from tests.rddl.oracle_instances import compiled, instance_names

FIXTURE = Path(__file__).parents[1] / "data" / "npz" / "ippc2011_sha256.json"
needs_repository = pytest.mark.skipif(not repository.available(), reason="needs the optional rddlrepository package")


def relative_sha256(name: str) -> str:
    """sha256 of the saved file of ``name`` with its metadata's file paths made relative (tests/data/npz/README)."""
    mdp = compiled(name)
    meta = {**mdp.metadata, **{k: Path(mdp.metadata[k]).parent.name + "/" + Path(mdp.metadata[k]).name
                               for k in ("domain_file", "instance_file")}}
    buf = io.BytesIO()
    dataclasses.replace(mdp, metadata=meta).save(buf)
    return hashlib.sha256(buf.getvalue()).hexdigest()


@pytest.mark.parametrize("name", instance_names((1, 10)))
def test_ippc2011_files_are_byte_identical_to_the_compiler_before_intermediates(name: str) -> None:
    assert compiled(name).n_intermediates == 0
    assert relative_sha256(name) == json.loads(FIXTURE.read_text())[name]


@needs_repository
def test_the_low_limit_decomposes_only_the_tables_above_it() -> None:
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    assert whole.n_intermediates == 0 and parts.n_intermediates > 0
    assert parts.state_names == whole.state_names and np.array_equal(parts.actions, whole.actions)
    n = parts.n_states
    decomposed = {i for i, tr in enumerate(parts.transitions) if any(p >= n for p in tr.parents)}
    assert decomposed and all(whole.transitions[i].table.size > LOW_LIMIT for i in decomposed)
    assert {parts.state_names[i] for i in decomposed} == {"hasspare"}
    for i, (a, b) in enumerate(zip(parts.transitions, whole.transitions, strict=True)):
        if i not in decomposed:  # the same table, byte for byte
            assert a.parents == b.parents and a.table.tobytes() == b.table.tobytes()
            assert a.action_class.tobytes() == b.action_class.tobytes()
    for tr in parts.intermediates:
        assert np.prod([parts.extended_cardinality[p] for p in tr.parents]) <= BLOCK_ENTRIES
    assert parts.invariants == whole.invariants


@needs_repository
def test_decomposed_tables_compose_to_the_whole_ones() -> None:
    """On random invariant-respecting states and every action, the chain gives the whole CPT's P(x' | s, a) and R."""
    whole, parts = compiled_with_limit(SMALL_TIREWORLD, 1 << 24), compiled_with_limit(SMALL_TIREWORLD, LOW_LIMIT)
    rng = np.random.default_rng(0)
    members = list(whole.invariants[0].members)
    for _ in range(40):
        state = rng.integers(0, 2, whole.n_states)
        state[members] = 0
        state[rng.choice(members)] = 1
        for a in range(whole.n_actions):
            assert np.array_equal(parts.next_distributions(state, a), whole.next_distributions(state, a))
            assert parts.reward(state, a) == whole.reward(state, a)


@needs_repository
def test_triangle_tireworld_3_to_10_compile_with_small_tables() -> None:
    for k in (3, 10):
        mdp = compiled(f"ippc2014/triangle_tireworld:{k}")
        assert mdp.n_intermediates > 0
        assert max(t.table.size for t in (*mdp.transitions, *mdp.intermediates)) < 1 << 24


def test_identical_blocks_share_one_intermediate_and_sums_chain_integer_partial_sums() -> None:
    n = 24
    cards = np.full(n, 2)
    actions = np.zeros((1, 0), dtype=bool)
    store = Intermediates(n, cards)
    ors = E.apply("or", [E.apply("and", [E.Fluent("state", i), E.Fluent("state", i + 1)]) for i in range(0, n, 2)])
    first = decompose(ors, actions, "x", "x", store, tabulate, 1 << 10)
    size = len(store.transitions)
    again = decompose(E.apply("not", [ors]), actions, "y", "y", store, tabulate, 1 << 10)
    assert len(store.transitions) == size and again == E.apply("not", [first])
    env_state = np.random.default_rng(1).integers(0, 2, n)
    ext = list(env_state)
    for tr in store.transitions:
        ext.append(int(tr.table[tuple(ext[p] for p in tr.parents) + (0,)].argmax()))
    assert ext[first.index] == int(any(env_state[i] and env_state[i + 1] for i in range(0, n, 2)))
    total = E.apply("+", [E.Fluent("state", i) for i in range(n)])
    sums = Intermediates(n, cards)
    chained = decompose(E.apply(">=", [total, E.Const(7.0)]), actions, "the sum", "s", sums, tabulate, 1 << 17)
    assert sums.names == ["s~sum0", "s~sum1", "s~sum2"]  # blocks of 8 fluents: 0..8, then 0..16, then 0..24
    assert sums.extended_cardinality[n:].tolist() == [9, 17, 25] and sums.kinds == ["decomposition"] * 3
    assert chained == E.apply(">=", [E.Fluent("state", n + 2), E.Const(7.0)])
    for seed in range(5):
        ext = list(np.random.default_rng(seed).integers(0, 2, n))
        for tr in sums.transitions:
            row = tr.table[tuple(ext[p] for p in tr.parents) + (0,)]
            assert row.max() == 1.0
            ext.append(int(row.argmax()))
        assert ext[-1] == sum(ext[:n])
    halves = E.apply("+", [E.apply("*", [E.Const(0.5), E.Fluent("state", i)]) for i in range(n)])
    with pytest.raises(CompileLimitError, match="no or/and over operands .*, and no integer-valued sum, splits it"):
        decompose(halves, actions, "the sum", "s", Intermediates(n, cards), tabulate, 1 << 10)
    # a sum of 20 two-fluent ors: each split only halves the grid, and MAX_SPLITS of them do not suffice
    wide = 2 * (MAX_SPLITS + 4)
    pairs = E.apply("+", [E.apply("or", [E.Fluent("state", i), E.Fluent("state", i + 1)]) for i in range(0, wide, 2)])
    with pytest.raises(CompileLimitError, match=f"still too large after {MAX_SPLITS} splits"):
        decompose(pairs, actions, "the pairs", "p", Intermediates(wide, np.full(wide, 2)), tabulate, 1 << 10)
