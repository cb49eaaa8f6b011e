"""The leaderboard as text, Markdown and CSV, and the files ``ippc leaderboard --out`` writes.

Every output names an entry by the same label (``client/results/entries.py``). Tables: the competitors ranked, the
references apart with what they are, then per domain one table with the floor and ceiling rows, the competitors
and the references, one column per instance.
"""

from __future__ import annotations

import csv
import io
import math
from collections import Counter
from pathlib import Path

from client.results.leaderboard import Cell, Leaderboard, describe
from planner.errors import UsageError

REFERENCES_ROW = "(references)"  # the separator row of a domain table: no entry label has parentheses first
OUTPUT_NAMES = ("leaderboard.md", "instances.csv", "domains.csv", "returns.png", "scores.png")


def _num(value: float | None, digits: int = 2) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.0f}%"


def cell_text(board: Leaderboard, entry: str, instance: str, convergence: bool = False,
              usual_episodes: int | None = None) -> str:
    """``-12.30 ± 1.05 (0.73) @9``: mean ± SE, the score, the lookahead taken (best-lookahead protocol), the
    episodes when they differ from the usual count, how many were cut (``cut=2``), and with ``convergence`` the
    fraction of converged decisions.
    A missing cell: ``-`` for a competitor (it scores 0), ``n/a`` for a reference, with its failed episodes."""
    cell: Cell | None = board.cells.get((entry, instance))
    if cell is None:
        failed = board.failed.get((entry, instance))
        text = "n/a" if board.info[entry].is_reference else "-"
        return text + (f" ({failed} failed)" if failed else "")
    text = f"{cell.mean:.2f} ± {_num(cell.se)}"
    if cell.ceiling is not None and cell.floor is not None:
        text += f" ({_num(cell.score)})"
    if board.protocol == "best-lookahead" and board.info[entry].lookahead is None and cell.lookahead:
        text += f" @{cell.lookahead}"
    if usual_episodes is not None and cell.episodes != usual_episodes:
        text += f" n={cell.episodes}"
    if cell.cut:
        text += f" cut={cell.cut}"
    if convergence and cell.converged is not None:
        text += f" c={_percent(cell.converged)}"
    return text


def _domain_text(board: Leaderboard, entry: str, domain: str) -> str:
    s = board.domains.get((entry, domain))
    if s is None:
        return "-"
    if board.info[entry].is_reference:
        return _num(s.score) + (f" ({s.available}/{s.scored})" if s.score is not None and s.missing else "")
    return _num(s.score) + (f" ({s.missing} missing)" if s.missing else "")


def _overall_text(board: Leaderboard, entry: str) -> str:
    o = board.overall[entry]
    text = f"{_num(o.score, 3)} ± {_num(o.se, 3)}" if o.score is not None else "n/a"
    if board.info[entry].is_reference and o.score is not None and o.domains < o.of_domains:
        text += f" ({o.domains} of {o.of_domains} domains)"
    cut, counted = board.cut_episodes(entry)
    if cut:
        text += f" ({cut} of {counted} episodes cut)"
    return text


def _scored_domains(board: Leaderboard) -> list[str]:
    return [d for d in board.domain_names if any((e, d) in board.domains for e in board.entries)]


def competitor_rows(board: Leaderboard, convergence: bool = False) -> tuple[list[str], list[list[str]]]:
    """Rank, entry, one score per domain, overall ± SE (and the converged fraction), best first."""
    domains = _scored_domains(board)
    header = ["rank", "entry", *domains, "overall ± SE"] + (["converged"] if convergence else [])
    rows = []
    for entry in board.competitors:
        rank = board.overall[entry].rank
        row = ["-" if rank is None else str(rank), entry, *(_domain_text(board, entry, d) for d in domains),
               _overall_text(board, entry)]
        rows.append(row + ([_percent(board.converged(entry))] if convergence else []))
    return header, rows


def reference_rows(board: Leaderboard, convergence: bool = False) -> tuple[list[str], list[list[str]]]:
    """Entry, what it is, one score per domain, overall ± SE: never ranked."""
    domains = _scored_domains(board)
    header = ["entry", "what it is", *domains, "overall ± SE"] + (["converged"] if convergence else [])
    rows = []
    for entry in board.references:
        row = [entry, board.info[entry].reference or "", *(_domain_text(board, entry, d) for d in domains),
               _overall_text(board, entry)]
        rows.append(row + ([_percent(board.converged(entry))] if convergence else []))
    return header, rows


def instance_rows(board: Leaderboard, domain: str, convergence: bool = False) -> tuple[list[str], list[list[str]], int]:
    """One domain: header (entry, one column per instance), the floor and ceiling rows, the competitors, then a
    ``references`` separator row and the references; also the usual episode count of an entry on an instance."""
    instances = [(inst, number) for inst, d, number in board.instances if d == domain]
    counts = Counter(c.episodes for c in board.cells.values() if c.domain == domain)
    usual = counts.most_common(1)[0][0]
    header = ["entry", *(str(number) if number is not None else inst for inst, number in instances)]
    floor_row, ceiling_row = ["IPPC floor"], ["ceiling"]
    for inst, _ in instances:
        y = board.yardsticks[inst]
        floor_row.append(_num(y.floor))
        ceiling_row.append(_num(y.ceiling) + (f" {y.source}" if y.ceiling is not None else ""))
    rows = [floor_row, ceiling_row]
    rows += [[e, *(cell_text(board, e, inst, convergence, usual) for inst, _ in instances)] for e in board.competitors]
    if board.references:
        rows.append([REFERENCES_ROW, *("" for _ in instances)])
        rows += [[e, *(cell_text(board, e, inst, convergence, usual) for inst, _ in instances)]
                 for e in board.references]
    return header, rows, usual


def _plain_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)).rstrip(),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in rows]
    return "\n".join(lines)


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


_CEILING_KEY = ("Ceiling row: the value and its source (best: the best competitor mean; optimum: the exact optimum "
                "V*_40; file: the --ceiling file; best*: the best competitor mean because no other ceiling is known).")


def _sections(board: Leaderboard, convergence: bool) -> list[tuple[str, list[str], list[list[str]], str]]:
    """(title, header, rows, note) of every table in order."""
    cut_note = ("(k of n episodes cut), cut=k: k of the entry's counted episodes are rounds of ippc host that an "
                "illegal action or the session time limit cut short; they count at the reward they had, as IPPC "
                "counted them." if any(c.cut for c in board.cells.values()) else "")
    sections = [("Competitors", *competitor_rows(board, convergence), cut_note)]
    if board.references:
        sections.append(("References (yardsticks, never ranked)", *reference_rows(board, convergence),
                         "n/a: not available (no finished episode there: refused or not run); (k/n): the domain's "
                         "score averages the k of its n scored instances where the reference is available."))
    for domain in board.domain_names:
        header, rows, usual = instance_rows(board, domain, convergence)
        note = f"{usual} episodes per entry unless n= says otherwise. {_CEILING_KEY}"
        if convergence:
            note += " c=: the fraction of the entry's decisions that converged."
        sections.append((domain, header, rows, note))
    return sections


def render_text(board: Leaderboard, convergence: bool = False) -> str:
    """The terminal form: how the numbers are made, the tables, then the warnings."""
    parts = describe(board)
    for title, header, rows, note in _sections(board, convergence):
        parts += ["", title, _plain_table(header, rows)] + ([note] if note else [])
    parts += [f"warning: {w}" for w in board.warnings]
    return "\n".join(parts)


def render_markdown(board: Leaderboard, convergence: bool = False) -> str:
    parts = ["# Leaderboard", "", *describe(board)]
    for title, header, rows, note in _sections(board, convergence):
        parts += ["", f"## {title}", "", _markdown_table(header, rows)] + (["", note] if note else [])
    if board.warnings:
        parts += ["", "## Warnings", ""] + [f"- {w}" for w in board.warnings]
    return "\n".join(parts) + "\n"


INSTANCE_COLUMNS = ("domain", "instance", "name", "entry", "kind", "run", "lookahead", "episodes", "mean", "se",
                    "floor", "ceiling", "ceiling_source", "score", "decisions_reporting", "converged_fraction", "cut")
DOMAIN_COLUMNS = ("entry", "kind", "domain", "score", "se", "instances", "available", "missing", "rank")


def _csv_value(value: object) -> object:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return repr(value) if isinstance(value, float) else value


def _kind(board: Leaderboard, entry: str) -> str:
    return "reference" if board.info[entry].is_reference else "competitor"


def render_instances_csv(board: Leaderboard) -> str:
    """One row per entry and instance (full float precision; empty for a missing SE, score or convergence)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(INSTANCE_COLUMNS)
    for instance, _, _ in board.instances:
        source = board.yardsticks[instance].source
        for entry in board.entries:
            c = board.cells.get((entry, instance))
            if c is not None:
                writer.writerow([_csv_value(v) for v in (
                    c.domain, c.number, c.instance, c.entry, _kind(board, entry), c.run_id, c.lookahead, c.episodes,
                    c.mean, c.se, c.floor, c.ceiling, source if c.ceiling is not None else None, c.score,
                    c.decisions, c.converged, c.cut)])
    return out.getvalue()


def render_domains_csv(board: Leaderboard) -> str:
    """One row per entry and domain, then one ``overall`` row per entry (with its rank)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(DOMAIN_COLUMNS)
    for entry in board.entries:
        kind = _kind(board, entry)
        mine = [s for (e, _), s in board.domains.items() if e == entry]
        for s in mine:
            writer.writerow([_csv_value(v) for v in (entry, kind, s.domain, s.score, s.se, s.scored, s.available,
                                                     s.missing, None)])
        o = board.overall[entry]
        writer.writerow([_csv_value(v) for v in (entry, kind, "overall", o.score, o.se,
                                                 sum(s.scored for s in mine), sum(s.available for s in mine),
                                                 sum(s.missing for s in mine), o.rank)])
    return out.getvalue()


def output_paths(out: Path, protocol: str) -> dict[str, Path]:
    """The files of one protocol in ``out``: the plain names for best-lookahead, ``_per_lookahead`` names otherwise,
    so that both protocols can share a folder."""
    suffix = "" if protocol == "best-lookahead" else "_" + protocol.replace("-", "_")
    return {name: out / name.replace(".", f"{suffix}.", 1) for name in OUTPUT_NAMES}


def write_outputs(board: Leaderboard, out: Path, convergence: bool = False,
                  domain_order: list[str] | None = None) -> list[Path]:
    """Write the Markdown, the two CSVs and the two plots of ``board`` into ``out``, each atomically (files of these
    names are earlier outputs and are replaced); returns the paths."""
    from client.files import atomic_path, write_text
    from client.results.plots import plot_returns, plot_scores

    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file; give a directory for the leaderboard files")
    out.mkdir(parents=True, exist_ok=True)
    paths = output_paths(out, board.protocol)
    for name, text in (("leaderboard.md", render_markdown(board, convergence)),
                       ("instances.csv", render_instances_csv(board)), ("domains.csv", render_domains_csv(board))):
        write_text(paths[name], text)
    with atomic_path(paths["returns.png"]) as temp:
        plot_returns(board, temp, domain_order=domain_order)
    with atomic_path(paths["scores.png"]) as temp:
        plot_scores(board, temp)
    return list(paths.values())
