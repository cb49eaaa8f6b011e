"""The paper's Figure 2: inference types and planners on synthetic factored MDPs against their stochasticity.

For ``--n`` MDPs of ``planner.paper.synthetic`` (entropy targets uniform in [0, 1], MDP k seeded by (``--seed``, k)),
``planner.paper.study.evaluate`` computes every exact type of inference by enumeration and runs every planner; the
rows go to ``OUT/synthetic.csv`` as they finish (resumable: a rerun computes only the missing MDPs; a rerun with
another configuration is refused, so no stored row is mixed with others). Then both panels as PNGs, binned by
H_MDP with standard errors: ``synthetic_error.png`` (|estimate - F^planning| of the best utility, nats) and
``synthetic_advantage.png`` (Q*(x_1, a) - V*(x_1) of each method's next action), a Markdown table of the bins
(``synthetic_summary.md``), and the reactivity-avoidance MDP's mean returns (``reactivity.json``).

VI CVX needs the optional ``paper`` extra (cvxpy, Clarabel); without it the study skips it and says so.

    python bench/paper/synthetic.py --n 5000 --workers 2          # the paper's study (resumable)
    python bench/paper/synthetic.py --n 50 --out /tmp/synthetic   # a quick look
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: BLAS threads only contend on a shared machine

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from planner.agents import build_agent  # noqa: E402
from planner.paper import vi_cvx  # noqa: E402
from planner.paper.reactivity import LCStarAgent, MAPAgent, reactivity_mdp  # noqa: E402
from planner.paper.study import METHODS, binned, draw, evaluate  # noqa: E402
from planner.simulator import run_episode  # noqa: E402

LABELS = {"map": "MAP", "mmap": "MMAP", "planning": "planning", "marginal": "marginal", "marginal_u": "marginal$^U$",
          "arollout": "ARollout", "sogbofa": "SOGBOFA", "vbp": "VBP", "vilp": "VI LP", "mfvi": "MFVI-Bwd",
          "csvi": "CSVI-Bwd", "lc_star": "SOGBOFA-LC*", "vi_cvx": "VI CVX"}
EXACT_TYPES = ("map", "mmap", "marginal", "marginal_u")
COLOURS = {"map": "black", "mmap": "dimgrey", "marginal": "sienna", "marginal_u": "darkkhaki", "arollout": "tab:purple",
           "sogbofa": "tab:pink", "lc_star": "tab:red", "vbp": "tab:blue", "vilp": "tab:green", "vi_cvx": "tab:olive",
           "mfvi": "tab:orange", "csvi": "tab:cyan"}
COLUMNS = ["index", "entropy", "exponent", "utility"] + [f"{m}_{k}" for m in METHODS
                                                         for k in ("estimate", "error", "advantage")]
_STATE: dict[str, object] = {}


def _init(entities: int, horizon: int, seed: int, vbp_lam: float, with_cvx: bool) -> None:
    warnings.simplefilter("ignore")            # Clarabel's "solution may be inaccurate" on near-deterministic MDPs
    _STATE.update(entities=entities, horizon=horizon, seed=seed, vbp_lam=vbp_lam,
                  cvx=vi_cvx.ConcaveBound(entities, horizon, 2) if with_cvx else None)


def _work(index: int) -> dict[str, float]:
    mdp = draw(index, int(_STATE["seed"]), int(_STATE["entities"]), int(_STATE["horizon"]))
    return evaluate(mdp, index, float(_STATE["vbp_lam"]), _STATE["cvx"])  # type: ignore[arg-type]


def _read(path: Path) -> list[dict[str, float]]:
    if not path.exists():
        return []
    with path.open() as fh:
        return [{k: float(v) if v != "" else np.nan for k, v in row.items()} for row in csv.DictReader(fh)]


def run_study(args: argparse.Namespace, out: Path) -> list[dict[str, float]]:
    config = {"seed": args.seed, "entities": args.entities, "horizon": args.horizon, "vbp_lam": args.vbp_lam}
    config_path, csv_path = out / "synthetic_config.json", out / "synthetic.csv"
    if config_path.exists() and json.loads(config_path.read_text()) != config:
        sys.exit(f"synthetic: {out} holds a study with {config_path.read_text().strip()}, not {config}; "
                 f"choose another --out")
    config_path.write_text(json.dumps(config) + "\n")
    done = {int(r["index"]) for r in _read(csv_path)}
    todo = [k for k in range(args.n) if k not in done]
    with_cvx = vi_cvx.available() and not args.no_cvx
    if not with_cvx:
        print(f"VI CVX skipped: {'--no-cvx' if args.no_cvx else vi_cvx.INSTALL_HINT}")
    print(f"{args.n} MDPs ({args.entities} entities, T = {args.horizon}, seed {args.seed}): {len(done)} stored, "
          f"{len(todo)} to compute with {args.workers} worker(s)")
    start, cpu_start = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    if todo:
        new_file = not csv_path.exists()
        with csv_path.open("a", newline="") as fh, multiprocessing.get_context("fork").Pool(
                args.workers, _init, (args.entities, args.horizon, args.seed, args.vbp_lam, with_cvx)) as pool:
            writer = csv.DictWriter(fh, fieldnames=COLUMNS, restval="")
            if new_file:
                writer.writeheader()
            for row in tqdm(pool.imap_unordered(_work, todo, chunksize=8), total=len(todo), unit="mdp"):
                writer.writerow(row)
                fh.flush()
    cpu = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f"computed {len(todo)} MDPs in {time.perf_counter() - start:.0f} s wall, "
          f"{cpu.ru_utime + cpu.ru_stime - cpu_start.ru_utime - cpu_start.ru_stime:.0f} s worker CPU")
    return sorted((r for r in _read(csv_path) if r["index"] < args.n), key=lambda r: r["index"])


def plot(rows: list[dict[str, float]], out: Path, bins: int) -> str:
    """Both panels as PNGs; returns the Markdown table of the bins."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entropy = np.array([r["entropy"] for r in rows])
    methods = [m for m in METHODS if m != "planning" and np.isfinite([r.get(f"{m}_error", np.nan)
                                                                      for r in rows]).any()]
    table = ["| method | quantity | " + " | ".join(f"H {c:.2f}" for c in binned(entropy, entropy, bins)[0]) + " |",
             "|---|---|" + "---|" * bins]
    for panel, key, ylabel in (("error", "error", "|estimate - F$^{planning}$| (nats)"),
                               ("advantage", "advantage", "advantage of the next action, Q* - V*")):
        fig, ax = plt.subplots(figsize=(7.5, 5))
        for i, m in enumerate(methods):
            values = np.array([r.get(f"{m}_{key}", np.nan) for r in rows])
            if key == "error":
                values = np.abs(values)
            centres, means, errors, _ = binned(entropy, values, bins)
            style = "--" if m in EXACT_TYPES else "-"
            ax.errorbar(centres + (i - len(methods) / 2) * 0.003, means, yerr=errors, label=LABELS[m], ls=style,
                        color=COLOURS[m], marker="o", ms=3, capsize=2, lw=1.2)
            table.append(f"| {LABELS[m].replace('$^U$', '^U')} | {panel} | "
                         + " | ".join("" if not np.isfinite(v) else f"{v:.3g} ± {e:.1g}"
                                      for v, e in zip(means, errors, strict=True)) + " |")
        if key == "error":
            ax.set_yscale("log")
        ax.set_xlabel("normalized entropy H$_{MDP}$")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{len(rows)} synthetic MDPs: " + ("estimation error of the best utility (lower is better)"
                                                         if key == "error" else "next action (higher is better)"),
                     fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        fig.savefig(out / f"synthetic_{panel}.png", dpi=120)
        plt.close(fig)
    return "\n".join(table) + "\n"


def reactivity(episodes: int) -> dict[str, tuple[float, float]]:
    """Mean return ± standard error of each agent on the reactivity-avoidance MDP (simulator seeds 0..)."""
    mdp = reactivity_mdp()
    agents = {"VBP": build_agent("vbp", mdp), "SOGBOFA-LC*": LCStarAgent(mdp), "SOGBOFA": build_agent("sogbofa", mdp),
              "MAP (lambda = 1)": MAPAgent(mdp, 1.0), "MAP (lambda = 0)": MAPAgent(mdp, 0.0),
              "MFVI-Bwd": build_agent("mfvi", mdp), "CSVI-Bwd": build_agent("csvi", mdp),
              "exact": build_agent("exact", mdp)}
    out = {}
    for name, agent in agents.items():
        totals = np.array([run_episode(mdp, agent, seed).total for seed in tqdm(range(episodes), desc=name,
                                                                                leave=False)])
        out[name] = (float(totals.mean()), float(totals.std(ddof=1) / np.sqrt(episodes)) if episodes > 1 else 0.0)
        print(f"  reactivity: {name:18} {out[name][0]:.3f} ± {out[name][1]:.3f}", flush=True)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=5000, help="number of synthetic MDPs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--entities", type=int, default=4)
    parser.add_argument("--horizon", type=int, default=4, help="time steps T (T - 1 actions)")
    parser.add_argument("--vbp-lam", type=float, default=1.0, help="VBP's lambda on the unit-range reward")
    parser.add_argument("--bins", type=int, default=10)
    parser.add_argument("--no-cvx", action="store_true", help="skip VI CVX even when cvxpy is installed")
    parser.add_argument("--reactivity-episodes", type=int, default=10, help="0 skips the reactivity MDP")
    parser.add_argument("--out", type=Path, default=Path("bench/paper"))
    args = parser.parse_args()
    if args.n < 1 or args.workers < 1 or args.bins < 1:
        parser.error("--n, --workers and --bins must be positive")
    try:
        draw(0, args.seed, args.entities, args.horizon)
    except ValueError as exc:
        parser.error(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    rows = run_study(args, args.out)
    table = plot(rows, args.out, args.bins)
    (args.out / "synthetic_summary.md").write_text(table)
    print(table)
    if args.reactivity_episodes:
        result = reactivity(args.reactivity_episodes)
        (args.out / "reactivity.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
