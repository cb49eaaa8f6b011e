"""The leaderboard: per-instance mean ± standard error, IPPC 2011 scores, domain and overall averages with bootstrap
standard errors, ranks where they are resolved, competitors apart from references.

Score of an entry on an instance (IPPC 2011): ``(max(mean, floor) - floor) / (ceiling - floor)``. Floors: the IPPC
2011 min rewards shipped in ``client/results/data/`` (see ``client/results/tables.py``). Ceilings (``--ceiling``):

* ``best``: the best mean of the competitors on the instance (IPPC 2011's rule; references never set it, so adding a
  reference changes no competitor's score, and a reference can score above 1);
* ``exact``: the shipped exact optimum V*_40 where known, else the best competitor mean (the table says where);
* a CSV file ``domain,instance,ceiling``: its value where listed, else the best competitor mean (the table says where).

Protocols: ``per-lookahead`` makes every stored run an entry; ``best-lookahead`` (the paper's protocol) merges a
competitor's lookaheads into one entry taking, on each instance, the better mean. Entries and their labels:
``client/results/entries.py``; the score pipeline: ``client/results/scoring.py``; standard errors of the domain and
overall scores and the rank rule: ``client/results/bootstrap.py``.
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from dataclasses import dataclass, field, replace

import numpy as np

from client.results import bootstrap, scoring
from client.results.entries import EntryInfo, entry_info, run_label, run_lookahead
from client.results.store import Store, StoreError
from client.results.tables import (
    FLOORS_FILE,
    OPTIMA_FILE,
    InstanceKey,
    ippc2011_exact_optima,
    ippc2011_floors,
    read_ceilings,
)
from client.stats import mean_se
from planner.errors import UsageError

PROTOCOLS = ("best-lookahead", "per-lookahead")
DEFAULT_RESAMPLES = 1000
_INDEX = re.compile(r"_inst_mdp__(\d+)$")


def ippc_score(mean: float, floor: float, ceiling: float) -> float | None:
    """``(max(mean, floor) - floor) / (ceiling - floor)``; 0 at or below the floor; None if ceiling <= floor < mean."""
    if mean <= floor:
        return 0.0
    if ceiling <= floor:
        return None
    return (mean - floor) / (ceiling - floor)


# ------------------------------------------------------------------------------------------------ records
@dataclass(frozen=True)
class Yardstick:
    """An instance's floor and ceiling (None: unknown, so the instance is not scored) and where the ceiling comes
    from: ``optimum`` (shipped V*_40), ``file`` (the --ceiling file), ``best`` (the best competitor mean, by choice)
    or ``best*`` (the best competitor mean because no optimum or file value is known)."""

    instance: str
    domain: str
    number: int | None
    floor: float | None
    ceiling: float | None
    source: str


@dataclass(frozen=True)
class Cell:
    """One entry on one instance: its (chosen) run, mean ± SE (NaN with one episode), score (None: not scored or
    undefined), the fraction of its decisions that converged (None when the agent does not report it), and how many
    of its episodes are ``cut`` rounds (counted at the reward they had, as IPPC counted them)."""

    entry: str
    instance: str
    domain: str
    number: int | None
    run_id: int
    lookahead: int
    episodes: int
    mean: float
    se: float
    floor: float | None = None
    ceiling: float | None = None
    score: float | None = None
    decisions: int = 0
    converged: float | None = None
    cut: int = 0


@dataclass(frozen=True)
class DomainScore:
    """An entry's score over a domain's ``scored`` instances, ``available`` of them with episodes, and its bootstrap SE
    (None when the entry is a reference with nothing available there)."""

    entry: str
    domain: str
    score: float | None
    se: float
    scored: int
    available: int

    @property
    def missing(self) -> int:
        return self.scored - self.available


@dataclass(frozen=True)
class Overall:
    """An entry's overall score, its bootstrap SE, its rank (None for references and unresolvable entries) and the
    number of domains it is averaged over out of the scored ones."""

    score: float | None
    se: float
    rank: int | None
    domains: int
    of_domains: int


@dataclass
class Leaderboard:
    """Entries ordered competitors first (best overall first), then references; cells per (entry, instance)."""

    protocol: str
    ceiling: str
    resamples: int
    seed: int
    entries: list[str]
    info: dict[str, EntryInfo]
    instances: list[tuple[str, str, int | None]]  # (instance, domain, number) ordered by domain and number
    yardsticks: dict[str, Yardstick]
    cells: dict[tuple[str, str], Cell]
    domains: dict[tuple[str, str], DomainScore]
    overall: dict[str, Overall]
    failed: dict[tuple[str, str], int] = field(default_factory=dict)  # (entry, instance) -> failed episodes
    optima: dict[str, float] = field(default_factory=dict)  # instance -> the exact optimum V*_40, where known
    warnings: list[str] = field(default_factory=list)

    @property
    def domain_names(self) -> list[str]:
        return list(dict.fromkeys(domain for _, domain, _ in self.instances))

    @property
    def competitors(self) -> list[str]:
        return [e for e in self.entries if not self.info[e].is_reference]

    @property
    def references(self) -> list[str]:
        return [e for e in self.entries if self.info[e].is_reference]

    def cut_episodes(self, entry: str) -> tuple[int, int]:
        """``(cut episodes, counted episodes)`` over the entry's cells."""
        cells = [c for c in self.cells.values() if c.entry == entry]
        return sum(c.cut for c in cells), sum(c.episodes for c in cells)

    def converged(self, entry: str) -> float | None:
        """The fraction of the entry's decisions (over its cells) that converged; None if it never reports it."""
        cells = [c for c in self.cells.values() if c.entry == entry and c.converged is not None]
        decisions = sum(c.decisions for c in cells)
        return sum(c.converged * c.decisions for c in cells if c.converged) / decisions if decisions else None


def instance_domain_number(store: Store, instance: str) -> tuple[str, int | None]:
    """Domain and number read off a competition name (``sysadmin_inst_mdp__3``); else the stored domain, no number."""
    match = _INDEX.search(instance)
    if match:
        return instance[:match.start()], int(match.group(1))
    record = store.instance(instance)
    return (record.domain if record else "other"), None


# ------------------------------------------------------------------------------------------------ the board
def _fixed_ceilings(ceiling: str) -> tuple[dict[InstanceKey, float], str]:
    """The fixed ceilings of ``--ceiling best`` (none) or ``--ceiling FILE`` and the source name of its values."""
    return ({}, "best") if ceiling == "best" else (read_ceilings(ceiling), "file")


def build(store: Store, protocol: str = "best-lookahead", ceiling: str = "best",
          floors: dict[InstanceKey, float] | None = None, resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
          optima: dict[InstanceKey, float] | None = None) -> Leaderboard:
    """Compute the leaderboard of every counted (``ok`` or ``cut``) episode in ``store``; ``resamples`` bootstrap
    resamples from
    ``seed``. ``floors`` and ``optima`` (the ceilings of ``ceiling="exact"``, and drawn in the plots) default to the
    shipped tables."""
    if protocol not in PROTOCOLS:
        raise UsageError(f"unknown protocol {protocol!r}; protocols are {', '.join(PROTOCOLS)}")
    if resamples < 2:
        raise UsageError(f"--bootstrap needs at least 2 resamples, got {resamples}")
    floors = ippc2011_floors() if floors is None else floors
    optima = ippc2011_exact_optima() if optima is None else optima
    fixed, source = (optima, "optimum") if ceiling == "exact" else _fixed_ceilings(ceiling)
    if ceiling == "exact" and not fixed:
        warnings = [f"--ceiling exact: no exact optima are shipped (client/results/data/{OPTIMA_FILE}), so every "
                    "ceiling is the best competitor mean"]
    else:
        warnings = []
    runs = {run.id: run for run in store.runs()}
    returns: dict[tuple[int, str], list[float]] = defaultdict(list)
    for run_id, instance, _, total in store.iter_returns():
        returns[run_id, instance].append(float(total))
    if not returns:
        raise StoreError(f"{store.path} holds no finished episodes yet; run 'ippc evaluate' first")

    meta = {inst: instance_domain_number(store, inst) for inst in dict.fromkeys(i for _, i in returns)}
    instances = sorted(((i, d, k) for i, (d, k) in meta.items()), key=lambda x: (x[1], x[2] is None, x[2] or 0, x[0]))
    domain_names = list(dict.fromkeys(d for _, d, _ in instances))
    run_ids = sorted({r for r, _ in returns})
    merge = protocol == "best-lookahead"
    info_of_run = {r: entry_info(runs[r].key, merge) for r in run_ids}
    info = {i.label: i for i in info_of_run.values()}
    labels = list(info)
    groups = tuple(np.array([k for k, r in enumerate(run_ids) if info_of_run[r].label == e]) for e in labels)

    yardsticks: dict[str, Yardstick] = {}
    floor_arr, fixed_arr = np.full(len(instances), np.nan), np.full(len(instances), np.nan)
    for i, (instance, domain, number) in enumerate(instances):
        key = (domain, number) if number is not None else None
        floor = floors.get(key) if key else None
        value = fixed.get(key) if key else None
        floor_arr[i] = np.nan if floor is None else floor
        fixed_arr[i] = np.nan if value is None else value
        where = source if value is not None else ("best" if source == "best" else "best*")
        yardsticks[instance] = Yardstick(instance, domain, number, floor, value, where)
        if floor is None:
            warnings.append(f"{instance}: no IPPC 2011 floor, so no score")
    frame = scoring.Frame(groups, np.array([not info[e].is_reference for e in labels]), floor_arr, fixed_arr,
                          np.array([domain_names.index(d) for _, d, _ in instances]), len(domain_names))

    index = {inst: i for i, (inst, _, _) in enumerate(instances)}
    arrays = {(run_ids.index(r), index[inst]): np.asarray(v) for (r, inst), v in returns.items()}
    stats = {key: mean_se(v) for key, v in returns.items()}
    point_means = np.full((1, len(run_ids), len(instances)), np.nan)
    for (r, inst), (mean, _) in stats.items():
        point_means[0, run_ids.index(r), index[inst]] = mean
    point = scoring.score(frame, point_means)
    resampled = scoring.score(frame, bootstrap.resample_means(arrays, len(run_ids), [i for i, _, _ in instances],
                                                             resamples, seed))

    convergence = {(r, inst): (n, reporting, ok) for r, inst, n, reporting, ok in store.convergence_counts()}
    cut: dict[tuple[int, str], int] = defaultdict(int)
    for run_id, instance, reason, n in store.cut_counts():
        cut[run_id, instance] += n
        warnings.append(f"{instance}: {n} episode(s) of {run_label(runs[run_id].key)} are rounds cut short by "
                        f"{reason.replace('-', ' ')} and count at the reward they had (as IPPC counted them)")
    cells: dict[tuple[str, str], Cell] = {}
    for e, label in enumerate(labels):
        for i, (instance, domain, number) in enumerate(instances):
            here = [run_ids[k] for k in groups[e] if (run_ids[k], instance) in returns]
            if not here:
                continue
            # the run whose mean the pipeline took (the better mean; on a tie the smaller lookahead)
            r = min(here, key=lambda r: (-stats[r, instance][0], run_lookahead(runs[r].key) or 0))
            mean, se = stats[r, instance]
            ceiling_value = point.ceilings[0, i]
            decisions, reporting, ok = convergence.get((r, instance), (0, 0, 0))
            cells[label, instance] = Cell(
                label, instance, domain, number, r, run_lookahead(runs[r].key) or 0, len(returns[r, instance]), mean,
                se, yardsticks[instance].floor, None if math.isnan(ceiling_value) else float(ceiling_value),
                None if math.isnan(point.scores[0, e, i]) or not point.scored[i] else float(point.scores[0, e, i]),
                reporting, ok / reporting if reporting else None, cut.get((r, instance), 0))
    for instance, _, _ in instances:
        if not math.isnan(point.ceilings[0, index[instance]]):
            yardsticks[instance] = replace(yardsticks[instance], ceiling=float(point.ceilings[0, index[instance]]))
        here = [c for c in cells.values() if c.instance == instance]
        counts = sorted({c.episodes for c in here})
        if len(counts) > 1:
            warnings.append(f"{instance}: the entries have unequal episode counts ({counts[0]}-{counts[-1]})")
        for c in here:
            if c.floor is not None and c.ceiling is not None and c.score is None:
                warnings.append(f"{instance}: the ceiling {c.ceiling:g} is not above the floor {c.floor:g}; "
                                f"{c.entry} ({c.mean:g}) gets no score")
        if yardsticks[instance].floor is not None and yardsticks[instance].ceiling is None:
            warnings.append(f"{instance}: no competitor has episodes and no ceiling is known, so no score")

    failed: dict[tuple[str, str], int] = {}
    for run_id, instance, n in store.failed_counts():
        warnings.append(f"{instance}: {n} failed episode(s) of {run_label(runs[run_id].key)} are not counted")
        label = info_of_run[run_id].label if run_id in info_of_run else entry_info(runs[run_id].key, merge).label
        failed[label, instance] = failed.get((label, instance), 0) + n
        info.setdefault(label, entry_info(runs[run_id].key, merge))

    domains, overall = _averages(labels, domain_names, instances, point, resampled, cells)
    for label in info:
        if label not in overall:  # only failed episodes
            overall[label] = Overall(None, math.nan, None, 0, len({d for _, d in domains}))
    ranks = bootstrap.resolved_ranks(
        point.overall[0], resampled.overall,
        np.array([not info[e].is_reference and math.isfinite(overall[e].se) for e in labels]))
    for e, label in enumerate(labels):
        overall[label] = replace(overall[label], rank=ranks[e])
    few = sorted({c.entry for c in cells.values() if c.episodes < 2 and c.score is not None})
    if few:
        warnings.append(f"{', '.join(few)}: a scored cell with a single episode, so no standard error and no rank")
    order = sorted(info, key=lambda e: (info[e].is_reference, -_or_lowest(overall[e].score), e))
    known = {inst: optima[d, n] for inst, d, n in instances if n is not None and (d, n) in optima}
    return Leaderboard(protocol, ceiling, resamples, seed, order, info, instances, yardsticks, cells, domains, overall,
                       failed, known, warnings)


def _or_lowest(value: float | None) -> float:
    return -math.inf if value is None else value


def _averages(labels: list[str], domain_names: list[str], instances: list[tuple[str, str, int | None]],
              point: scoring.Scores, resampled: scoring.Scores, cells: dict[tuple[str, str], Cell],
              ) -> tuple[dict[tuple[str, str], DomainScore], dict[str, Overall]]:
    """Domain and overall scores with their bootstrap SE (NaN for an entry with a single-episode scored cell)."""
    domain_se = bootstrap.standard_errors(resampled.domains)  # (E, D)
    overall_se = bootstrap.standard_errors(resampled.overall)  # (E,)
    domains: dict[tuple[str, str], DomainScore] = {}
    overall: dict[str, Overall] = {}
    scored_domains = [d for d in domain_names
                      if any(point.scored[i] for i, (_, dom, _) in enumerate(instances) if dom == d)]
    for e, label in enumerate(labels):
        single = any(c.episodes < 2 for c in cells.values() if c.entry == label and c.score is not None)
        for k, domain in enumerate(domain_names):
            if domain not in scored_domains:
                continue
            scored = [inst for i, (inst, dom, _) in enumerate(instances) if dom == domain and point.scored[i]]
            value = point.domains[0, e, k]
            domains[label, domain] = DomainScore(
                label, domain, None if math.isnan(value) else float(value),
                math.nan if single else float(domain_se[e, k]), len(scored),
                sum(1 for inst in scored if (label, inst) in cells))
        value = point.overall[0, e]
        available = sum(1 for d in scored_domains if domains[label, d].score is not None)
        overall[label] = Overall(None if math.isnan(value) else float(value),
                                 math.nan if single else float(overall_se[e]), None, available, len(scored_domains))
    return domains, overall


def describe(board: Leaderboard) -> list[str]:
    """Where the numbers come from: protocol, floors, ceilings, averages, the bootstrap and the rank rule."""
    protocol = ("per instance, each competitor's better lookahead (the paper's protocol; @k in a cell: the lookahead "
                "taken)" if board.protocol == "best-lookahead" else "every stored run is its own entry")
    counts: dict[str, int] = defaultdict(int)
    for y in board.yardsticks.values():
        if y.floor is not None:
            counts[y.source] += 1
    sources = {"best": "the best competitor mean on the instance (IPPC 2011; references never set it)",
               "optimum": f"the exact optimum V*_40 shipped in client/results/data/{OPTIMA_FILE}",
               "file": f"the file {board.ceiling}"}
    ceiling = {"best": sources["best"], "exact": sources["optimum"]}.get(board.ceiling, sources["file"])
    if counts.get("best*"):
        known = counts.get("optimum", 0) + counts.get("file", 0)
        ceiling += (f" on {known} instance(s); on the {counts['best*']} others, where none is known, the best "
                    "competitor mean (marked * in the ceiling row)")
    return [
        f"- Protocol {board.protocol}: {protocol}.",
        "- Score per instance (IPPC 2011): (max(mean, floor) - floor) / (ceiling - floor); cells: mean ± standard "
        "error of the mean (score).",
        f"- Floors: the IPPC 2011 min rewards (the better of noop and random in the competition), "
        f"client/results/data/{FLOORS_FILE}, from the PROST planner's testbed (see client/results/data/README.md).",
        f"- Ceilings: {ceiling}.",
        "- Domain score: the mean over the domain's scored instances (a competitor without episodes on one scores 0 "
        "there); overall: the mean over the domains. References average only what they have (n/a: not available, "
        "e.g. the exact agent refused the instance).",
        f"- ± on domain and overall scores: bootstrap standard error, {board.resamples} resamples (seed "
        f"{board.seed}); per instance the episodes are drawn with replacement, the same episode indices for every "
        "entry (common random numbers), and the whole score is recomputed per resample (lookahead choice and best "
        "ceiling included).",
        f"- Rank (competitors only): {bootstrap.RANK_RULE}.",
    ]
