"""The leaderboard: per-instance mean ± standard error, IPPC 2011 normalized scores, domain and overall averages.

Score of an entry on an instance (IPPC 2011): ``(max(mean, floor) - floor) / (ceiling - floor)``. The floor is the
shipped ``client/results/data/ippc2011_min_rewards.csv`` (the better of noop and random in the competition); the
ceiling is the best mean of the compared entries on that instance (``best``, as in the competition) or a user CSV
``domain,instance,ceiling`` (e.g. exact optima; a mean above such a ceiling scores above 1). When the ceiling is not
above the floor, an entry at or below the floor scores 0 and any other gets no score (a warning says so).

Protocols: ``per-lookahead`` makes every stored run an entry; ``best-lookahead`` (the paper's protocol) makes one entry
per agent and options, taking on each instance the better mean of its lookaheads.

Averages: a domain's score is the mean over the instances of that domain that have a floor and a ceiling, an entry
without episodes on one of them counting 0 there (as a missing competitor did in IPPC); the overall score is the mean
of the domain scores, so each domain weighs the same (with ten instances per domain, the mean over instances).
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections import defaultdict
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from client.results.store import Run, Store, StoreError
from client.stats import mean_se
from planner.errors import UsageError

PROTOCOLS = ("best-lookahead", "per-lookahead")
_INDEX = re.compile(r"_inst_mdp__(\d+)$")


# ------------------------------------------------------------------------------------------------ statistics
def ippc_score(mean: float, floor: float, ceiling: float) -> float | None:
    """``(max(mean, floor) - floor) / (ceiling - floor)``; 0 at or below the floor; None if ceiling <= floor < mean."""
    if mean <= floor:
        return 0.0
    if ceiling <= floor:
        return None
    return (mean - floor) / (ceiling - floor)


# ------------------------------------------------------------------------------------------------ reference CSVs
InstanceKey = tuple[str, int]  # (domain, instance number)


def _read_table(text: str, value_column: str, source: str) -> dict[InstanceKey, float]:
    """``domain,instance,<value_column>`` rows -> {(domain, instance): value}; errors name the file and line."""
    reader = csv.DictReader(io.StringIO(text))
    expected = ["domain", "instance", value_column]
    if reader.fieldnames is None or [f.strip() for f in reader.fieldnames] != expected:
        raise UsageError(f"{source}: the header must be {','.join(expected)}, got {','.join(reader.fieldnames or [])}")
    table: dict[InstanceKey, float] = {}
    for line, row in enumerate(reader, start=2):
        try:
            key = (row["domain"].strip(), int(row["instance"]))
            value = float(row[value_column])
        except (TypeError, ValueError, AttributeError):
            raise UsageError(f"{source} line {line}: expected domain,integer instance,number, got "
                             f"{','.join(str(v) for v in row.values())}") from None
        if not math.isfinite(value):
            raise UsageError(f"{source} line {line}: {value_column} must be finite")
        if key in table:
            raise UsageError(f"{source} line {line}: {key[0]} instance {key[1]} appears twice")
        table[key] = value
    return table


def ippc2011_floors() -> dict[InstanceKey, float]:
    """The shipped IPPC 2011 floors (``client/results/data/ippc2011_min_rewards.csv``)."""
    text = (resources.files("client.results") / "data" / "ippc2011_min_rewards.csv").read_text()
    return _read_table(text, "min_reward", "ippc2011_min_rewards.csv")


def read_ceilings(path: str | Path) -> dict[InstanceKey, float]:
    """A user ceiling file ``domain,instance,ceiling``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--ceiling: no such file {path} (give 'best' or a CSV domain,instance,ceiling)")
    return _read_table(path.read_text(), "ceiling", str(path))


# ------------------------------------------------------------------------------------------------ the board
@dataclass(frozen=True)
class Cell:
    """One entry on one instance. ``se`` is NaN with a single episode; ``score`` None when it cannot be computed."""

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


@dataclass(frozen=True)
class DomainScore:
    """An entry's average score over a domain's ``scored`` instances (``missing`` of them without episodes)."""

    entry: str
    domain: str
    score: float
    scored: int
    missing: int


@dataclass
class Leaderboard:
    """Cells per (entry, instance), domain scores, overall scores (entries ordered best first) and warnings."""

    protocol: str
    ceiling: str
    entries: list[str]
    instances: list[tuple[str, str, int | None]]  # (instance, domain, number) ordered by domain and number
    cells: dict[tuple[str, str], Cell]
    domains: dict[tuple[str, str], DomainScore]
    overall: dict[str, float]
    warnings: list[str] = field(default_factory=list)

    @property
    def domain_names(self) -> list[str]:
        return list(dict.fromkeys(domain for _, domain, _ in self.instances))


def instance_domain_number(store: Store, instance: str) -> tuple[str, int | None]:
    """Domain and number read off a competition name (``sysadmin_inst_mdp__3``); else the stored domain, no number."""
    match = _INDEX.search(instance)
    if match:
        return instance[:match.start()], int(match.group(1))
    record = store.instance(instance)
    return (record.domain if record else "other"), None


def entry_name(run: Run, protocol: str) -> str:
    """``vbp``, ``vbp[damping=0.5]``; with per-lookahead, ``vbp@4``."""
    if protocol == "per-lookahead" and run.key.lookahead:
        return f"{run.key.label}@{run.key.lookahead}"
    return run.key.label


def build(store: Store, protocol: str = "best-lookahead", ceiling: str = "best",
          floors: dict[InstanceKey, float] | None = None) -> Leaderboard:
    """Compute the leaderboard of every ``ok`` episode in ``store``."""
    if protocol not in PROTOCOLS:
        raise UsageError(f"unknown protocol {protocol!r}; protocols are {', '.join(PROTOCOLS)}")
    floors = ippc2011_floors() if floors is None else floors
    user_ceilings = None if ceiling == "best" else read_ceilings(ceiling)
    runs = {run.id: run for run in store.runs()}
    returns: dict[tuple[int, str], list[float]] = defaultdict(list)
    for run_id, instance, _, total in store.iter_returns():
        returns[run_id, instance].append(float(total))
    if not returns:
        raise StoreError(f"{store.path} holds no finished episodes yet; run 'ippc evaluate' first")

    meta = {inst: instance_domain_number(store, inst) for inst in dict.fromkeys(i for _, i in returns)}
    instances = sorted(((i, d, k) for i, (d, k) in meta.items()), key=lambda x: (x[1], x[2] is None, x[2] or 0, x[0]))

    cells: dict[tuple[str, str], Cell] = {}
    for (run_id, instance), values in returns.items():
        run, (domain, number) = runs[run_id], meta[instance]
        mean, se = mean_se(values)
        cell = Cell(entry_name(run, protocol), instance, domain, number, run_id, run.key.lookahead, len(values),
                    mean, se)
        best = cells.get((cell.entry, instance))
        if best is None or cell.mean > best.mean or (cell.mean == best.mean and cell.lookahead < best.lookahead):
            cells[cell.entry, instance] = cell

    warnings = [f"{instance}: {n} failed episode(s) of {entry_name(runs[run_id], 'per-lookahead')} are not counted"
                for run_id, instance, n in store.failed_counts()]
    for instance, _, _ in instances:
        counts = sorted({c.episodes for c in cells.values() if c.instance == instance})
        if len(counts) > 1:
            warnings.append(f"{instance}: the entries have unequal episode counts ({counts[0]}-{counts[-1]})")
    for instance, domain, number in instances:
        here = [c for c in cells.values() if c.instance == instance]
        floor = floors.get((domain, number)) if number is not None else None
        if floor is None or number is None:
            warnings.append(f"{instance}: no IPPC 2011 floor, so no score")
            continue
        if user_ceilings is None:
            top = max(c.mean for c in here)
        elif (domain, number) in user_ceilings:
            top = user_ceilings[domain, number]
        else:
            warnings.append(f"{instance}: not in the ceiling file {ceiling}, so no score")
            continue
        for c in here:
            score = ippc_score(c.mean, floor, top)
            if score is None:
                warnings.append(f"{instance}: the ceiling {top:g} is not above the floor {floor:g}; "
                                f"{c.entry} ({c.mean:g}) gets no score")
            cells[c.entry, instance] = Cell(**{**c.__dict__, "floor": floor, "ceiling": top, "score": score})

    entries = list(dict.fromkeys(c.entry for c in cells.values()))
    domains: dict[tuple[str, str], DomainScore] = {}
    for domain in dict.fromkeys(d for _, d, _ in instances):
        scored = [i for i, d, _ in instances if d == domain
                  and any(c.ceiling is not None for c in cells.values() if c.instance == i)]
        if not scored:
            continue
        for entry in entries:
            scores = [cells[entry, i].score if (entry, i) in cells else 0.0 for i in scored]
            missing = sum(1 for i in scored if (entry, i) not in cells)
            domains[entry, domain] = DomainScore(entry, domain, math.fsum(v or 0.0 for v in scores) / len(scored),
                                                 len(scored), missing)
    overall = {}
    for entry in entries:
        per_domain = [s.score for (e, _), s in domains.items() if e == entry]
        if per_domain:
            overall[entry] = math.fsum(per_domain) / len(per_domain)
    entries.sort(key=lambda e: (-overall.get(e, -math.inf), e))
    return Leaderboard(protocol, ceiling, entries, instances, cells, domains, overall, warnings)


# ------------------------------------------------------------------------------------------------ rendering
def _num(value: float | None, digits: int = 2) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def cell_text(cell: Cell | None) -> str:
    """``-12.30 ± 1.05 (0.73)``: mean ± SE and the score."""
    if cell is None:
        return "-"
    score = f" ({_num(cell.score)})" if cell.ceiling is not None else ""
    return f"{cell.mean:.2f} ± {_num(cell.se)}{score}"


def summary_rows(board: Leaderboard) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the score summary: entry, one column per domain, overall."""
    domains = [d for d in board.domain_names if any((e, d) in board.domains for e in board.entries)]
    header = ["entry", *domains, "overall"]
    rows = []
    for entry in board.entries:
        row = [entry]
        for d in domains:
            s = board.domains.get((entry, d))
            row.append("-" if s is None else _num(s.score) + (f" ({s.missing} missing)" if s.missing else ""))
        row.append(_num(board.overall.get(entry)))
        rows.append(row)
    return header, rows


def instance_rows(board: Leaderboard, domain: str) -> tuple[list[str], list[list[str]]]:
    """Header and rows of one domain's per-instance table: instance, episodes per entry (``n``; a range when the
    entries differ), then one column per entry (``@k``: the lookahead the best-lookahead protocol chose)."""
    header = ["instance", "n", *board.entries]
    rows = []
    for instance, d, number in board.instances:
        if d != domain:
            continue
        cells = [board.cells.get((entry, instance)) for entry in board.entries]
        counts = sorted({c.episodes for c in cells if c is not None})
        row = [f"{number}" if number is not None else instance,
               f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"]
        for cell in cells:
            text = cell_text(cell)
            if cell is not None and board.protocol == "best-lookahead" and cell.lookahead:
                text += f" @{cell.lookahead}"
            row.append(text)
        rows.append(row)
    return header, rows


def _plain_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join(lines)


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _describe(board: Leaderboard) -> str:
    ceiling = "the best compared mean per instance" if board.ceiling == "best" else f"the file {board.ceiling}"
    return (f"Protocol {board.protocol}; IPPC 2011 score (max(mean, floor) - floor) / (ceiling - floor), floors from "
            f"ippc2011_min_rewards.csv, ceiling {ceiling}. Cells: mean ± standard error (score), "
            "@k the lookahead chosen; n: episodes per entry.")


def render_text(board: Leaderboard) -> str:
    """The terminal form: the score summary, then one per-instance table per domain, then warnings."""
    parts = [_describe(board), "", _plain_table(*summary_rows(board))]
    for domain in board.domain_names:
        parts += ["", f"{domain}", _plain_table(*instance_rows(board, domain))]
    parts += [f"warning: {w}" for w in board.warnings]
    return "\n".join(parts)


def render_markdown(board: Leaderboard) -> str:
    parts = ["# Leaderboard", "", _describe(board), "", "## IPPC 2011 scores", "",
             _markdown_table(*summary_rows(board))]
    for domain in board.domain_names:
        parts += ["", f"## {domain}", "", _markdown_table(*instance_rows(board, domain))]
    if board.warnings:
        parts += ["", "## Warnings", ""] + [f"- {w}" for w in board.warnings]
    return "\n".join(parts) + "\n"


INSTANCE_COLUMNS = ("domain", "instance", "name", "entry", "run", "lookahead", "episodes", "mean", "se", "floor",
                    "ceiling", "score")
DOMAIN_COLUMNS = ("entry", "domain", "score", "instances", "missing")


def _csv_value(value: object) -> object:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return repr(value) if isinstance(value, float) else value


def render_instances_csv(board: Leaderboard) -> str:
    """One row per entry and instance (full float precision; empty for a missing SE or score)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(INSTANCE_COLUMNS)
    for instance, _, _ in board.instances:
        for entry in board.entries:
            c = board.cells.get((entry, instance))
            if c is not None:
                writer.writerow([_csv_value(v) for v in (c.domain, c.number, c.instance, c.entry, c.run_id,
                                                          c.lookahead, c.episodes, c.mean, c.se, c.floor, c.ceiling,
                                                          c.score)])
    return out.getvalue()


def render_domains_csv(board: Leaderboard) -> str:
    """One row per entry and domain, then one ``overall`` row per entry."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(DOMAIN_COLUMNS)
    for entry in board.entries:
        for domain in board.domain_names:
            s = board.domains.get((entry, domain))
            if s is not None:
                writer.writerow([entry, domain, repr(s.score), s.scored, s.missing])
        if entry in board.overall:
            writer.writerow([entry, "overall", repr(board.overall[entry]),
                             sum(s.scored for (e, _), s in board.domains.items() if e == entry),
                             sum(s.missing for (e, _), s in board.domains.items() if e == entry)])
    return out.getvalue()


def write_outputs(board: Leaderboard, out: Path) -> list[Path]:
    """Write leaderboard.md, instances.csv, domains.csv and returns.png into ``out``; returns the paths."""
    from client.results.plots import plot_returns

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in (("leaderboard.md", render_markdown(board)), ("instances.csv", render_instances_csv(board)),
                       ("domains.csv", render_domains_csv(board))):
        (out / name).write_text(text)
        written.append(out / name)
    written.append(plot_returns(board, out / "returns.png"))
    return written
