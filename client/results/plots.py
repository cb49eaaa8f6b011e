"""Leaderboard plots (matplotlib, Agg canvas, no display): mean return vs instance with standard-error bars, one
panel per domain, one line per entry, as in Figure 3 of the paper (with a small horizontal jitter between
entries), and the IPPC 2011 floor as a dashed grey line."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from client.results.leaderboard import Leaderboard

_MARKERS = "os^vD<>ph*"
_JITTER = 0.07  # horizontal offset between entries, in instance units (the paper's Figure 3 jitters too)


def plot_returns(board: Leaderboard, path: Path, columns: int = 4) -> Path:
    """Write a PNG grid of panels (one per domain, ``columns`` per row); returns ``path``."""
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    domains = board.domain_names
    cols = min(columns, len(domains))
    rows = math.ceil(len(domains) / cols)
    fig = Figure(figsize=(3.6 * cols, 3.0 * rows + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    handles: dict[str, object] = {}
    # up to 10 entries: the default cycle; more: tab20, so that no two entries share a colour
    tab20 = colormaps["tab20"]
    palette = [f"C{i}" for i in range(10)] if len(board.entries) <= 10 else [tab20(i) for i in range(tab20.N)]
    for k, domain in enumerate(domains):
        ax = axes[k // cols][k % cols]
        instances = [(inst, num) for inst, d, num in board.instances if d == domain]
        positions = {inst: (num if num is not None else j + 1) for j, (inst, num) in enumerate(instances)}
        floors = {c.instance: c.floor for c in board.cells.values() if c.domain == domain and c.floor is not None}
        if floors:
            xs = sorted(floors, key=positions.__getitem__)
            floor_line = ax.plot([positions[i] for i in xs], [floors[i] for i in xs], color="0.55", linestyle="--",
                                 linewidth=1.0, marker="_", markersize=14, label="IPPC floor")[0]
            handles.setdefault("IPPC floor", floor_line)
        for e, entry in enumerate(board.entries):
            cells = [board.cells[entry, inst] for inst, _ in instances if (entry, inst) in board.cells]
            if not cells:
                continue
            jitter = (e - (len(board.entries) - 1) / 2) * _JITTER  # keeps equal means of entries apart
            x = [positions[c.instance] + jitter for c in cells]
            y = [c.mean for c in cells]
            err = [0.0 if math.isnan(c.se) else c.se for c in cells]
            line = ax.errorbar(x, y, yerr=err, marker=_MARKERS[e % len(_MARKERS)], markersize=4, capsize=2.5,
                               linewidth=1.2, label=entry, color=palette[e % len(palette)])
            handles.setdefault(entry, line)
        ax.set_title(domain, fontsize=10)
        ticks = sorted(set(positions.values()))
        ax.set_xticks(ticks)
        ax.set_xlim(ticks[0] - 0.6, ticks[-1] + 0.6)  # also keeps a single instance's jitter narrow
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        if k % cols == 0:
            ax.set_ylabel("mean return", fontsize=9)
        if k // cols == rows - 1 or k + cols >= len(domains):
            ax.set_xlabel("instance", fontsize=9)
    for k in range(len(domains), rows * cols):
        axes[k // cols][k % cols].set_visible(False)
    # matplotlib's hints want Artists; legend also takes the errorbar containers ``ax.errorbar`` returns
    fig.legend(list(handles.values()), list(handles), loc="outside lower center",  # type: ignore[call-overload]
               ncols=min(len(handles), 6), fontsize=9, frameon=False)
    fig.suptitle(f"Mean return ± standard error ({board.protocol})", fontsize=11)
    fig.savefig(path, dpi=110)
    return path
