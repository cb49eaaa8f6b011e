"""The shipped H_MDP table (client/results/data/ippc2011_entropy.csv) against a recomputation from the shipped RDDL,
and the plots' default panel order by increasing mean H_MDP (the paper's Figure 3)."""

from __future__ import annotations

from pathlib import Path

import pytest

from client.results.plots import default_domain_order, panel_order, returns_figure
from client.results.tables import domain_entropies, ippc2011_entropies
from planner.rddl import catalog
from planner.stochasticity import normalized_entropy
from tests.client.results.test_plots import make_board


def _recomputed(names: list[str]) -> None:
    table = ippc2011_entropies()
    for name in names:
        files = catalog.find(name)
        assert table[(files.domain, files.index)] == pytest.approx(normalized_entropy(catalog.load(name)), abs=1e-6)


def test_the_table_covers_every_shipped_instance_and_instance_1_recomputes() -> None:
    assert set(ippc2011_entropies()) == {(catalog.find(n).domain, catalog.find(n).index) for n in catalog.names()}
    _recomputed([f"{domain}_inst_mdp__1" for domain in catalog.domains()])


@pytest.mark.slow
def test_every_instance_recomputes() -> None:
    _recomputed(catalog.names())


def test_domain_means() -> None:
    means = domain_entropies({("a", 1): 0.1, ("a", 2): 0.3, ("b", 1): 0.05})
    assert means == pytest.approx({"a": 0.2, "b": 0.05})


def test_the_order_follows_the_values(tmp_path: Path) -> None:
    board = make_board(tmp_path, 1)                       # sysadmin, recon, elevators
    assert default_domain_order(board, {"sysadmin": 0.1, "elevators": 0.3}) == ["sysadmin", "elevators", "recon"]
    assert default_domain_order(board, {"sysadmin": 0.3, "elevators": 0.1}) == ["elevators", "sysadmin", "recon"]
    assert default_domain_order(board, {"sysadmin": 0.2, "elevators": 0.2, "recon": 0.2}) == [
        "elevators", "recon", "sysadmin"]                # ties by name
    assert default_domain_order(board, {}) == ["elevators", "recon", "sysadmin"]


def test_the_shipped_order_is_the_plots_default(tmp_path: Path) -> None:
    board = make_board(tmp_path, 1)
    means = domain_entropies(ippc2011_entropies())
    expected = sorted(board.domain_names, key=lambda d: means[d])
    assert default_domain_order(board) == expected == panel_order(board, None)
    assert [ax.get_title() for ax in returns_figure(board).axes][:3] == expected
