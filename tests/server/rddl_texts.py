"""RDDL instance texts for the daemon tests: sysadmin (the shipped domain) with any number of computers."""

from __future__ import annotations

from pathlib import Path

SYSADMIN_DOMAIN = (Path(__file__).resolve().parents[2] / "rddl_domains" / "ippc2011" / "sysadmin" /
                   "domain.rddl").read_text()


def sysadmin_instance(computers: int, connections: int | None = None, comment: str = "") -> str:
    """A sysadmin instance with ``computers`` computers; ``connections`` CONNECTED lines (default: a ring), repeated
    around the ring when more than the computers, which makes the text long and its parse slow."""
    n = computers
    lines = connections if connections is not None else n
    names = ",".join(f"c{i}" for i in range(1, n + 1))
    connected = "\n".join(f"CONNECTED(c{i % n + 1},c{(i + 1) % n + 1});" for i in range(lines))
    return f"""// {comment}
non-fluents nf_sysadmin_{n} {{
  domain = sysadmin_mdp;
  objects {{ computer : {{{names}}}; }};
  non-fluents {{ REBOOT-PROB = 0.05;
{connected}
  }};
}}
instance sysadmin_{n} {{
  domain = sysadmin_mdp;
  non-fluents = nf_sysadmin_{n};
  max-nondef-actions = 1;
  horizon = 20;
  discount = 1.0;
}}
"""
