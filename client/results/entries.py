"""What the leaderboard calls a stored run, and whether it is a competitor or a reference.

One label per run, used in every table, CSV and plot: the agent, its non-default options other than the lookahead
in brackets, then ``@K`` for the lookahead, whether it came from the evaluation protocol (``vbp@9``) or from an
option (``exact@9`` is the exact agent with ``lookahead=9``): ``vbp@9``, ``vbp[preset=paper]@4``, ``exact``,
``noop``. Under the best-lookahead protocol a competitor's lookaheads merge into one entry named without ``@K``
(``vbp``), each of its cells saying which lookahead it took.

References (the exact agent at any lookahead, noop and random) are yardsticks, not competitors: they are never
ranked, never merged across lookaheads, and never set the ``best`` ceiling.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from client.results.store import RunKey

REFERENCES = {
    "exact": "the optimum: exact backward induction over the whole remaining horizon",
    "noop": "IPPC baseline: the noop action at every step",
    "random": "IPPC baseline: a uniformly random legal action at every step",
}
_K_STEP_EXACT = "argmax Q*_{k}: exact backward induction over {k} decisions, the best any {k}-step planner can do"


@dataclass(frozen=True)
class EntryInfo:
    """An entry: its label, agent (the family, one colour in the plots), the options text without the lookahead
    (``""`` or ``[preset=paper]``), the lookahead it stands for (None: none, or merged), and a reference's
    description (None for a competitor)."""

    label: str
    agent: str
    variant: str
    lookahead: int | None
    reference: str | None

    @property
    def is_reference(self) -> bool:
        return self.reference is not None


def run_lookahead(key: RunKey) -> int | None:
    """The lookahead a run plans with: the protocol's, else a positive ``lookahead`` option, else None."""
    if key.lookahead:
        return key.lookahead
    value = json.loads(key.options).get("lookahead")
    return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None


def _variant(key: RunKey) -> str:
    options = {k: v for k, v in json.loads(key.options).items() if k != "lookahead"}
    return f"[{','.join(f'{k}={v}' for k, v in options.items())}]" if options else ""


def entry_info(key: RunKey, merge_lookaheads: bool) -> EntryInfo:
    """The entry a run belongs to; ``merge_lookaheads`` (best-lookahead protocol) merges a competitor's lookaheads."""
    lookahead, variant = run_lookahead(key), _variant(key)
    reference = None
    if key.agent in REFERENCES:
        k_step = key.agent == "exact" and lookahead is not None
        reference = _K_STEP_EXACT.format(k=lookahead) if k_step else REFERENCES[key.agent]
        if variant:
            reference += f", options {variant[1:-1]}"
    elif merge_lookaheads:
        lookahead = None
    label = key.agent + variant + (f"@{lookahead}" if lookahead is not None else "")
    return EntryInfo(label, key.agent, variant, lookahead, reference)


def run_label(key: RunKey) -> str:
    """The label of one run on its own (the per-lookahead entry): ``vbp@9``, ``exact@9``, ``noop``."""
    return entry_info(key, merge_lookaheads=False).label
