"""``ippc list``, ``ippc compile`` and ``ippc simulate``: the RDDL front end and the simulator from the shell."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

from client.commands.arguments import (
    add_agent_arguments,
    add_instance_argument,
    check_lookahead,
    load_instance,
    local_agent,
)
from client.files import atomic_open, check_target
from planner.errors import UsageError

if TYPE_CHECKING:
    from planner.mdp import FactoredMDP


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("list", help="list the shipped instances (or rddlrepository's) with their sizes")
    p.add_argument("--source", choices=("shipped", "rddlrepository"), default="shipped",
                   help="shipped: the IPPC 2011 instances of the project (default); rddlrepository: the IPPC 2014 and "
                        "2018 MDP instances of the optional rddlrepository package (pip install -e '.[domains]')")
    p.add_argument("--domain", help="only this domain (rddlrepository: e.g. ippc2018/academic_advising)")
    p.add_argument("--sizes", action="store_true", help="compile each instance and show its sizes")
    p.set_defaults(func=run_list)

    p = sub.add_parser("compile", help="compile an instance and print its structure")
    add_instance_argument(p)
    p.add_argument("-o", "--output", type=Path,
                   help="write the FactoredMDP to this .npz file (an existing file is replaced only if it is a "
                        "compiled instance too, or with --force)")
    p.add_argument("--force", action="store_true", help="let -o replace a file that is not a compiled instance")
    p.set_defaults(func=run_compile)

    p = sub.add_parser("simulate", help="simulate episodes of an agent in-process and print mean ± SE")
    add_instance_argument(p)
    add_agent_arguments(p, default_agent="noop")
    p.add_argument("--episodes", type=int, default=30, help="number of episodes (default 30)")
    p.add_argument("--seed", type=int, default=0, help="base seed; episode e uses seed + e (default 0)")
    p.add_argument("--verbose", action="store_true", help="print every episode's return")
    p.set_defaults(func=run_simulate)


def run_list(args: argparse.Namespace) -> int:
    from planner.rddl import RDDLError, catalog

    if args.source == "rddlrepository":
        every = catalog.repository_names()
        known = sorted({catalog.find(n).domain for n in every})
    else:
        every, known = catalog.names(), catalog.domains()
    names = [n for n in every if args.domain is None or catalog.find(n).domain == args.domain]
    if args.domain is not None and not names:
        raise UsageError(f"unknown domain {args.domain!r}; domains are {', '.join(known)}")
    if not args.sizes:
        for name in names:
            print(name)
        print(f"{len(names)} instances")
        return 0
    width = max(34, *(len(n) + 1 for n in names))
    print(f"{'instance':{width}} {'states':>6} {'actions':>7} {'parents':>7} {'rewards':>7}")
    failed = 0
    for name in names:
        try:
            mdp = catalog.load(name)
        except RDDLError as exc:  # the repository holds domains this compiler cannot compile yet: say why, go on
            failed += 1
            print(f"{name:{width}} does not compile: {str(exc).splitlines()[0]}")
            continue
        print(f"{name:{width}} {mdp.n_states:6d} {mdp.n_actions:7d} {mdp.max_parents:7d} {len(mdp.rewards):7d}")
    print(f"{len(names)} instances" + (f", {failed} do not compile" if failed else ""))
    return 0


def run_compile(args: argparse.Namespace) -> int:
    if args.output is not None:  # before compiling: a refused output costs nothing
        check_target(args.output, is_mdp_file, "a compiled instance (.npz)", force=args.force)
        if args.output.suffix != ".npz":
            raise UsageError(f"-o {args.output}: the file name must end in .npz (commands recognise compiled "
                             "instances by that suffix)")
    start = time.perf_counter()
    mdp = load_instance(args.instance)
    seconds = time.perf_counter() - start
    print(describe(mdp, seconds))
    if args.output:
        with atomic_open(args.output, "wb") as stream:
            mdp.save(stream)
        print(f"wrote {args.output}")
    return 0


def is_mdp_file(path: Path) -> bool:
    """Whether ``path`` looks like a file ``FactoredMDP.save`` wrote (a zip holding ``header.json``)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            return "header.json" in zf.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def _valued(mdp: FactoredMDP) -> str:
    """`` (3 enum/object-valued: facing 4, weather 3, ...)`` for an instance with such fluents, else ``''``."""
    named = [i for i, values in enumerate(mdp.value_names) if values]
    if not named:
        return ""
    shown = ", ".join(f"{mdp.state_names[i]} {int(mdp.cardinality[i])}" for i in named[:4])
    return f" ({len(named)} enum/object-valued: {shown}{', ...' if len(named) > 4 else ''})"


def describe(mdp: FactoredMDP, seconds: float) -> str:
    """A readable summary of a compiled instance."""
    from planner.stochasticity import normalized_entropy

    folded = mdp.metadata.get("max_parents_folded")
    parents = f"{mdp.max_parents}" + (f" (before pruning: {folded})" if folded not in (None, str(mdp.max_parents))
                                      else "")
    classes = max((t.n_classes for t in mdp.transitions), default=0)
    action_costs = sum(1 for t in mdp.rewards if t.action_dependent)
    lines = [
        f"instance          {mdp.name} (domain {mdp.domain}, horizon {mdp.horizon}, discount {mdp.discount:g})",
        f"state fluents     {mdp.n_states}" + _valued(mdp),
        f"action fluents    {len(mdp.action_fluents)} (max-nondef-actions {mdp.max_nondef_actions})",
        f"legal flat actions {mdp.n_actions}" + (
            f" (candidates; {len(mdp.legality)} legality factors from state-dependent preconditions, "
            f"{int(mdp.legal_mask(mdp.init_state).sum())} legal in the initial state)" if mdp.legality else ""),
        f"max parents       {parents}",
        f"CPT entries       {mdp.cpt_entries} (max action classes per CPT {classes})",
        f"reward terms      {len(mdp.rewards)} ({action_costs} with an action cost)",
        f"H_MDP             {normalized_entropy(mdp):.4f} (normalized entropy of the dynamics; 0: deterministic, "
        "1: every next value uniform)",
        f"invariants        {len(mdp.invariants)}"
        + "".join(f"\n  {inv.kind}: {', '.join(mdp.state_names[m] for m in inv.members)}" for inv in mdp.invariants),
        f"compile seconds   {seconds:.3f}",
    ]
    return "\n".join(lines)


def run_simulate(args: argparse.Namespace) -> int:
    from client.stats import mean_se
    from planner.agents import build_agent
    from planner.simulator import run_episode

    if args.episodes < 1:
        raise UsageError("--episodes must be at least 1")
    mdp = load_instance(args.instance)
    name, options = local_agent(args)
    check_lookahead(options, mdp)
    agent = build_agent(name, mdp, **options)
    returns, seconds = [], []
    for e in range(args.episodes):
        episode = run_episode(mdp, agent, args.seed + e)
        returns.append(episode.total)
        seconds.extend(episode.decision_seconds.tolist())
        if args.verbose:
            print(f"episode {e:3d} seed {args.seed + e}: return {episode.total:.3f}")
    mean, se = mean_se(returns)
    se = 0.0 if math.isnan(se) else se  # one episode: no spread to report
    seconds.sort()
    median = seconds[len(seconds) // 2]
    print(f"{mdp.name} {args.preset or name}: {mean:.3f} ± {se:.3f} over {args.episodes} episodes "
          f"(median decision {median * 1000:.2f} ms)")
    return 0
