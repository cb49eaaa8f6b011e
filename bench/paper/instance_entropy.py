"""The normalized entropy H_MDP (``planner.stochasticity``) of every shipped instance, and its per-domain means.

Prints one line per instance and the domains by increasing mean H_MDP (the order of the paper's Figure 3, which
reports game_of_life 0.18, sysadmin 0.23 and the other four domains below 0.05). ``--write`` stores the table that
orders the leaderboard's plot panels, ``client/results/data/ippc2011_entropy.csv`` (``domain,instance,h_mdp,name``);
``tests/client/results/test_entropy_table.py`` recomputes it.

    python bench/paper/instance_entropy.py            # print
    python bench/paper/instance_entropy.py --write    # and rewrite the shipped table
"""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

from client.results.tables import ENTROPY_FILE, domain_entropies
from planner.rddl import catalog
from planner.stochasticity import normalized_entropy

TABLE = Path(__file__).resolve().parents[2] / "client" / "results" / "data" / ENTROPY_FILE


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help=f"rewrite {TABLE}")
    args = parser.parse_args()
    rows: list[tuple[str, int, float, str]] = []
    for name in catalog.names():
        files = catalog.find(name)
        value = normalized_entropy(catalog.load(name))
        rows.append((files.domain, files.index, value, name))
        print(f"{name:34s} H_MDP {value:.4f}", flush=True)
    means = domain_entropies({(d, k): v for d, k, v, _ in rows})
    print("\ndomains by increasing mean H_MDP:")
    for domain in sorted(means, key=lambda d: (means[d], d)):
        print(f"  {domain:18s} {means[domain]:.4f}")
    if args.write:
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(["domain", "instance", "h_mdp", "name"])
        writer.writerows((d, k, f"{v:.6f}", n) for d, k, v, n in rows)
        TABLE.write_text(out.getvalue())
        print(f"wrote {TABLE}")


if __name__ == "__main__":
    main()
