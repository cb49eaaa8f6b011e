"""Re-create rddl_domains/ippc2011/ from an installed ``rddlrepository`` 2.2 (MIT); run by hand, never at run time.

    pip install rddlrepository==2.2 && python rddl_domains/import_ippc2011.py

Copies ``archive/competitions/IPPC2011/<Dir>/MDP/{domain,instance1..10}.rddl`` into ``ippc2011/<domain>/``,
normalizing CRLF line endings to LF (nothing else is changed: the known errata stay, so results remain comparable
with IPPC 2011), and writes ``ippc2011/provenance.json`` with the sha256 of every original and shipped file.
"""

from __future__ import annotations

import hashlib
import json
from importlib import metadata, resources
from pathlib import Path

SOURCE_DIRS = {
    "crossing_traffic": "CrossingTraffic", "elevators": "Elevators", "game_of_life": "GameOfLife",
    "navigation": "Navigation", "recon": "CooperativeRecon", "skill_teaching": "SkillTeaching",
    "sysadmin": "SysAdmin", "traffic": "Traffic",
}
FILES = ["domain.rddl"] + [f"instance{k}.rddl" for k in range(1, 11)]


def main() -> None:
    version = metadata.version("rddlrepository")
    root = Path(str(resources.files("rddlrepository"))) / "archive" / "competitions" / "IPPC2011"
    target = Path(__file__).parent / "ippc2011"
    records = []
    for domain, source_dir in sorted(SOURCE_DIRS.items()):
        (target / domain).mkdir(parents=True, exist_ok=True)
        for name in FILES:
            raw = (root / source_dir / "MDP" / name).read_bytes()
            shipped = raw.replace(b"\r\n", b"\n")
            (target / domain / name).write_bytes(shipped)
            records.append({
                "file": f"{domain}/{name}",
                "origin": f"rddlrepository {version} (PyPI, MIT): "
                          f"archive/competitions/IPPC2011/{source_dir}/MDP/{name}",
                "sha256_original": hashlib.sha256(raw).hexdigest(),
                "sha256_shipped": hashlib.sha256(shipped).hexdigest(),
                "crlf_normalized": raw != shipped,
            })
    (target / "provenance.json").write_text(json.dumps(records, indent=1) + "\n")
    licence = Path(str(metadata.distribution("rddlrepository").locate_file(
        f"rddlrepository-{version}.dist-info/licenses/LICENSE.MD")))
    (target / "LICENSE").write_text(licence.read_text())


if __name__ == "__main__":
    main()
