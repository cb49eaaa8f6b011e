"""Leaderboard plots (matplotlib, Agg canvas, no display).

``returns.png``, Figure 3 of the paper as it draws it: one panel per domain (by increasing normalized entropy H_MDP,
as the paper orders them, unless an order is given), the instances (1-10) on the x axis, mean
return ± standard error per entry, the IPPC 2011 floor and the exact optimum (where known) drawn per instance in
black, which no entry uses. ``scores.png``: the overall IPPC score ± bootstrap SE of every entry, competitors with
their rank, references apart.

Styles: one colour per agent family (``vbp`` always the same blue), one marker per option variant within a family,
and the lookahead as line style and marker fill (no lookahead or the largest one solid and filled, smaller ones dashed
or dotted and hollow). Entries sit side by side around their instance; an entry without episodes on an instance is an
``x`` at the bottom of the panel. Under the best-lookahead protocol the small number beside a point is the lookahead
taken. Legends are fitted to the figure width (fewer columns until they fit) and the figure grows to hold them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from client.results.tables import domain_entropies, ippc2011_entropies
from planner.errors import UsageError

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.legend import Legend
    from matplotlib.text import Text

    from client.results.leaderboard import Cell, Leaderboard, Yardstick

# Fixed colours of the known families (tab10 without its grey), then distinct extras for other families; black and
# grey stay free for floors, optima and ceilings.
FAMILY_COLOURS = {"vbp": "#1f77b4", "vilp": "#ff7f0e", "sogbofa": "#2ca02c", "arollout": "#d62728",
                  "mfvi": "#9467bd", "csvi": "#8c564b", "thts": "#e377c2", "exact": "#17becf", "random": "#bcbd22",
                  "noop": "#e6ab02"}
EXTRA_COLOURS = ("#000080", "#8db600", "#882d17", "#f99379", "#604e97", "#008856", "#a1caf1", "#c2b280")
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "h")
LineStyle = Literal["-", "--", ":", "-."]
LINESTYLES: tuple[LineStyle, ...] = ("-", "--", ":", "-.")
YARDSTICK_COLOUR = "black"
DPI = 110


@dataclass(frozen=True)
class Style:
    """How one entry is drawn."""

    colour: str
    marker: str
    linestyle: LineStyle
    filled: bool


def entry_styles(board: Leaderboard) -> dict[str, Style]:
    """A style per entry, distinct for every entry: colour by family, marker by variant, line style by lookahead."""
    families = list(dict.fromkeys(board.info[e].agent for e in board.entries))
    extras = iter(EXTRA_COLOURS)
    colour_of: dict[str, tuple[str, int]] = {}  # family -> (colour, wrap): a reused colour shifts the markers
    reused = 0
    for family in families:
        if family in FAMILY_COLOURS:
            colour_of[family] = (FAMILY_COLOURS[family], 0)
            continue
        colour = next(extras, None)
        if colour is None:  # more families than colours: reuse one, with markers of its own
            reused += 1
            colour = EXTRA_COLOURS[(reused - 1) % len(EXTRA_COLOURS)]
        colour_of[family] = (colour, reused)
    styles = {}
    for family in families:
        mine = [e for e in board.entries if board.info[e].agent == family]
        variants = sorted({board.info[e].variant for e in mine})  # the default options ("") first
        # no lookahead (or the whole horizon) first, then the lookaheads from the largest down
        levels = sorted({board.info[e].lookahead for e in mine}, key=lambda k: -math.inf if k is None else -k)
        colour, wrap = colour_of[family]
        for e in mine:
            info = board.info[e]
            marker = MARKERS[(variants.index(info.variant) + 3 * wrap) % len(MARKERS)]
            level = levels.index(info.lookahead)
            styles[e] = Style(colour, marker, LINESTYLES[level % len(LINESTYLES)], level == 0)
    return styles


def default_domain_order(board: Leaderboard, entropies: Mapping[str, float] | None = None) -> list[str]:
    """Panels by increasing mean normalized entropy H_MDP of the domain, as the paper orders its Figure 3 (ties and
    the domains without a known H_MDP after them by name); ``entropies`` maps domains to their H_MDP (None: the
    means over the shipped IPPC 2011 instances, ``client/results/data/ippc2011_entropy.csv``)."""
    if entropies is None:
        entropies = domain_entropies(ippc2011_entropies())
    known = sorted((d for d in board.domain_names if d in entropies), key=lambda d: (entropies[d], d))
    return known + sorted(d for d in board.domain_names if d not in entropies)


def panel_order(board: Leaderboard, order: Sequence[str] | None) -> list[str]:
    """The domains of ``board`` in the given order, the unlisted ones after it by name (None: the default order);
    a listed domain without episodes is a ``UsageError``."""
    if order is None:
        return default_domain_order(board)
    unknown = [d for d in order if d not in board.domain_names]
    if unknown:
        raise UsageError(f"--domain-order: no episodes of {', '.join(unknown)} in the store; domains are "
                         f"{', '.join(board.domain_names)}")
    return list(dict.fromkeys(order)) + sorted(set(board.domain_names) - set(order))


def _figure(width: float, height: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def fit_legend(fig: Figure, handles: list[Any], labels: list[str], fontsize: float = 8.0) -> Legend:
    """A legend below the panels with as many columns as fit the figure's width; the figure grows by its height."""
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    for ncols in range(min(len(labels), 8), 0, -1):
        legend = fig.legend(handles, labels, loc="outside lower center", ncols=ncols, fontsize=fontsize,
                            frameon=False)
        box = legend.get_window_extent(renderer)
        if box.width <= 0.96 * fig.bbox.width or ncols == 1:
            break
        legend.remove()
    width, height = fig.get_size_inches()
    fig.set_size_inches(width, height + box.height / fig.dpi)
    return legend


def fit_title(fig: Figure, parts: list[str], fontsize: float) -> Text:
    """The figure's title: ``parts`` joined by "; " on one line if it fits the figure's width, else broken into as
    few lines as fit (a part never split); the figure grows by the lines added."""
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    limit = 0.96 * fig.bbox.width
    lines = [parts[0]]
    for part in parts[1:]:
        probe = fig.text(0, 0, f"{lines[-1]}; {part}", fontsize=fontsize)
        fits = probe.get_window_extent(renderer).width <= limit
        probe.remove()
        lines[-1:] = [f"{lines[-1]}; {part}"] if fits else [lines[-1] + ";", part]
    title = fig.suptitle("\n".join(lines), fontsize=fontsize)
    width, height = fig.get_size_inches()
    fig.set_size_inches(width, height + (len(lines) - 1) * 1.2 * fontsize / 72)
    return title


def _positions(instances: list[tuple[str, int | None]]) -> tuple[dict[str, float], list[float], list[str], str]:
    """x of each instance, the ticks, their labels and the axis label."""
    numbered = all(n is not None for _, n in instances)
    if numbered and len(instances) == 1:
        inst, n = instances[0]
        return {inst: float(n or 0)}, [float(n or 0)], [f"instance {n}"], "entries side by side, in leaderboard order"
    if numbered:
        xs = {inst: float(n or 0) for inst, n in instances}
        ticks = [float(k) for k in range(1, max(10, int(max(xs.values()))) + 1)]
        return xs, ticks, [str(int(t)) for t in ticks], "IPPC 2011 instance"
    xs = {inst: float(k + 1) for k, (inst, _) in enumerate(instances)}
    return xs, list(xs.values()), [inst for inst, _ in instances], "instance"


def plot_returns(board: Leaderboard, path: Path, columns: int = 4, domain_order: Sequence[str] | None = None) -> Path:
    """Write the per-domain panels of mean return ± SE to ``path`` (PNG); returns ``path``."""
    returns_figure(board, columns, domain_order).savefig(path, dpi=DPI)
    return path


def returns_figure(board: Leaderboard, columns: int = 4, domain_order: Sequence[str] | None = None) -> Figure:
    """One panel per domain (``columns`` per row, in ``domain_order``), mean return ± SE of every entry."""
    from matplotlib.lines import Line2D
    from matplotlib.transforms import blended_transform_factory

    domains = panel_order(board, domain_order)
    styles = entry_styles(board)
    cols = min(columns, len(domains))
    rows = math.ceil(len(domains) / cols)
    fig = _figure(3.8 * cols, 3.0 * rows + 0.6)
    axes = fig.subplots(rows, cols, squeeze=False)
    handles: dict[str, Any] = {}
    entries = board.entries
    for k, domain in enumerate(domains):
        ax: Axes = axes[k // cols][k % cols]
        instances = [(inst, num) for inst, d, num in board.instances if d == domain]
        xs, ticks, tick_labels, xlabel = _positions(instances)
        width = 0.7 if len(instances) == 1 else 0.5
        step = width / max(len(entries) - 1, 1)
        missing = blended_transform_factory(ax.transData, ax.transAxes)
        _draw_yardsticks(board, ax, instances, xs, width, handles)
        for e, entry in enumerate(entries):
            style, offset = styles[entry], (e - (len(entries) - 1) / 2) * step
            cells = [board.cells[entry, inst] for inst, _ in instances if (entry, inst) in board.cells]
            if cells:
                x = [xs[c.instance] + offset for c in cells]
                # every instance of the panel, NaN where the entry has none: the line breaks at a gap instead of
                # joining the instances on either side of it
                line_x, line_y, line_se = _with_gaps(cells, instances, xs, offset)
                bars = ax.errorbar(line_x, line_y, yerr=line_se,
                                   color=style.colour, marker=style.marker, linestyle=style.linestyle,
                                   markerfacecolor=style.colour if style.filled else "white", markersize=5,
                                   capsize=2.5, linewidth=1.2, elinewidth=1.0)
                for line in bars.lines[2]:
                    line.set_linestyle(style.linestyle)
                handles.setdefault(entry, bars)
                if board.protocol == "best-lookahead" and board.info[entry].lookahead is None:
                    for xi, c in zip(x, cells, strict=True):
                        if c.lookahead:
                            ax.annotate(str(c.lookahead), (xi, c.mean), xytext=(2, 3), textcoords="offset points",
                                        fontsize=6, color=style.colour)
            absent = [xs[inst] + offset for inst, _ in instances if (entry, inst) not in board.cells]
            if absent:
                ax.plot(absent, [0.03] * len(absent), linestyle="none", marker="x", markersize=6,
                        color=style.colour, transform=missing, clip_on=False)
                handles.setdefault("x: no episodes (refused, failed or not run)",
                                   Line2D([], [], color=YARDSTICK_COLOUR, marker="x", linestyle="none"))
        ax.set_title(domain, fontsize=10)
        ax.set_xticks(ticks, tick_labels)
        ax.set_xlim(min(ticks) - 0.5, max(ticks) + 0.5)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        ax.set_xlabel(xlabel, fontsize=8)
        if k % cols == 0:
            ax.set_ylabel("mean return", fontsize=9)
    for k in range(len(domains), rows * cols):
        axes[k // cols][k % cols].set_visible(False)
    title = [f"Mean return ± standard error per instance ({board.protocol}"]
    if board.protocol == "best-lookahead":
        title.append("small numbers: the lookahead taken")
    title[-1] += ")"
    order = [e for e in entries if e in handles] + [k for k in handles if k not in board.info]
    fit_legend(fig, [handles[k] for k in order], order)
    fit_title(fig, title, 11)
    return fig


def _with_gaps(cells: list[Cell], instances: list[tuple[str, int | None]], xs: dict[str, float],
               offset: float) -> tuple[list[float], list[float], list[float]]:
    """x, mean and SE of one entry at every instance of a panel, in panel order; NaN mean and SE where ``cells``
    has no cell of that instance (so a drawn line breaks there). SE NaN (one episode) is drawn as 0."""
    by_instance = {c.instance: c for c in cells}
    line_x: list[float] = []
    line_y: list[float] = []
    line_se: list[float] = []
    for inst, _ in instances:
        cell = by_instance.get(inst)
        line_x.append(xs[inst] + offset)
        line_y.append(cell.mean if cell else math.nan)
        line_se.append(math.nan if cell is None else 0.0 if math.isnan(cell.se) else cell.se)
    return line_x, line_y, line_se


def _draw_yardsticks(board: Leaderboard, ax: Axes, instances: list[tuple[str, int | None]], xs: dict[str, float],
                     width: float, handles: dict[str, Any]) -> None:
    """Per instance, a short black line across its entries: the floor (dashed), the exact optimum (solid) and a
    ceiling that is not the optimum (dotted)."""
    half = width / 2 + 0.1
    kinds: tuple[tuple[str, LineStyle, Callable[[Yardstick], float | None]], ...] = (
             ("IPPC 2011 floor", "--", lambda y: y.floor),
             ("exact optimum V*", "-", lambda y: y.ceiling if y.source == "optimum" else board.optima.get(y.instance)),
             ("ceiling: best competitor mean", ":",
              lambda y: y.ceiling if y.source in ("best", "best*") else None),
             ("ceiling: --ceiling file", "-.", lambda y: y.ceiling if y.source == "file" else None))
    for label, linestyle, value in kinds:
        points = [(xs[inst], y) for inst, _ in instances if (y := value(board.yardsticks[inst])) is not None]
        if points:
            lines = ax.hlines([y for _, y in points], [x - half for x, _ in points], [x + half for x, _ in points],
                              colors=YARDSTICK_COLOUR, linestyles=linestyle, linewidth=1.1, zorder=1)
            handles.setdefault(label, lines)


def plot_scores(board: Leaderboard, path: Path) -> Path:
    """Write ``scores_figure`` to ``path`` (PNG); returns ``path``."""
    scores_figure(board).savefig(path, dpi=DPI)
    return path


def scores_figure(board: Leaderboard) -> Figure:
    """The overall score ± bootstrap SE of every entry: competitors by rank, then the references (never ranked)
    below a line; the rank, or what the reference covers, right of the panel."""
    from matplotlib.transforms import blended_transform_factory

    styles = entry_styles(board)
    competitors = [e for e in board.competitors if board.overall[e].score is not None]
    references = [e for e in board.references if board.overall[e].score is not None]
    rows = competitors + references
    longest = max((len(e) for e in rows), default=0)
    fig = _figure(max(6.5, 4.5 + 0.065 * longest), 0.3 * len(rows) + 1.7)  # ~0.065 in per tick-label character
    ax = fig.subplots()
    right = blended_transform_factory(ax.transAxes, ax.transData)
    ys = [-k - (1 if references and k >= len(competitors) else 0) for k in range(len(rows))]
    for entry, y in zip(rows, ys, strict=True):
        o, style = board.overall[entry], styles[entry]
        assert o.score is not None  # rows hold the entries with a score
        ax.errorbar([o.score], [y], xerr=[0.0 if math.isnan(o.se) else o.se], color=style.colour,
                    marker=style.marker, capsize=3, markerfacecolor=style.colour if style.filled else "white",
                    linestyle="none")
        if board.info[entry].is_reference:
            note = "reference" + (f", {o.domains} of {o.of_domains} domains" if o.domains < o.of_domains else "")
        else:
            note = f"rank {o.rank}" if o.rank is not None else "no rank (no SE)"
        ax.text(1.02, y, note, transform=right, fontsize=7, va="center", ha="left")
    if competitors and references:
        ax.axhline(-len(competitors) + 0.0, color="0.6", linewidth=0.8)
        ax.text(0.01, -len(competitors) - 0.0, "references: yardsticks, not ranked", transform=right, fontsize=7,
                va="center", ha="left", style="italic", color="0.35")
    ax.set_yticks(ys, rows)
    ax.tick_params(labelsize=8)
    for x in (0.0, 1.0):
        ax.axvline(x, color="0.6", linewidth=0.8, linestyle=":")
    ax.grid(axis="x", alpha=0.3)
    ax.set_ylim(min(ys) - 0.7, 0.7)
    ax.set_xlabel("overall IPPC 2011 score ± bootstrap SE", fontsize=9)
    ceiling = {"best": "best competitor mean", "exact": "exact optimum where known"}.get(board.ceiling, board.ceiling)
    fit_title(fig, [f"Overall score ({board.protocol}", f"ceiling: {ceiling}",
                    f"{board.resamples} bootstrap resamples)"], 10)
    return fig
