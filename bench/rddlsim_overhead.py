"""Client-side cost of one turn in the rddlsim bridge: parse the turn XML, build the state, write the actions.

Turns are made like rddlsim's (one ``observed-fluent`` per ground state fluent) for the largest shipped instance of
each domain, from the compiled state names. Prints the median microseconds per turn over ``--repeat`` runs.

    .venv/bin/python bench/rddlsim_overhead.py [--repeat 200] [domain ...]
"""

from __future__ import annotations

import argparse
import statistics
import time

from client.rddlsim.bridge import Player, _state_dict, _true_actions
from client.rddlsim.protocol import actions_message, parse_server_message, split_ground_name
from planner.rddl import catalog


def turn_xml(state_names: tuple[str, ...]) -> bytes:
    parts = []
    for k, name in enumerate(state_names):
        base, args = split_ground_name(name)
        arg_xml = "".join(f"<fluent-arg>{a}</fluent-arg>" for a in args)
        parts.append(f"<observed-fluent><fluent-name>{base}</fluent-name>{arg_xml}"
                     f"<fluent-value>{'true' if k % 3 == 0 else 'false'}</fluent-value></observed-fluent>")
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<turn><turn-num>7</turn-num><time-left>1079000.0</time-left>'
            f"<immediate-reward>3.0</immediate-reward>{''.join(parts)}</turn>").encode("ascii")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=200)
    parser.add_argument("domains", nargs="*")
    args = parser.parse_args()
    print(f"{'instance':30} {'fluents':>7} {'turn bytes':>10} {'median us/turn':>15}")
    for domain in args.domains or catalog.domains():
        name = f"{domain}_inst_mdp__10"
        mdp = catalog.load(name)
        data = turn_xml(mdp.state_names)
        player = Player(decide=lambda s, k, t: {}, state_fluents=frozenset(mdp.state_names),
                        action_fluents=frozenset(mdp.action_fluents), max_nondef_actions=mdp.max_nondef_actions)
        row = mdp.actions[min(1, mdp.n_actions - 1)]
        answer = {name: bool(v) for name, v in zip(mdp.action_fluents, row, strict=True)}
        times = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            turn = parse_server_message(data, "bench")
            _state_dict(turn, player, "bench")  # type: ignore[arg-type]
            actions_message(_true_actions(answer, player, "bench"))
            times.append(time.perf_counter() - start)
        print(f"{name:30} {mdp.n_states:>7} {len(data):>10} {1e6 * statistics.median(times):>15.0f}")


if __name__ == "__main__":
    main()
