"""A read-only directory for tests of stores and outputs on read-only media.

An unprivileged user gets one from ``chmod``; root, whom permissions do not stop, gets a read-only bind mount. Where
neither is possible (root without the right to mount) the test is skipped, with the reason.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest


@contextlib.contextmanager
def read_only_directory(source: Path, target: Path) -> Iterator[Path]:
    """``target``: a read-only directory holding what ``source`` holds (``source`` itself for chmod)."""
    if os.geteuid() != 0:
        modes = {p: p.stat().st_mode for p in [source, *source.iterdir()]}
        for p in modes:
            p.chmod(stat.S_IMODE(modes[p]) & ~0o222)
        try:
            yield source
        finally:
            for p, mode in modes.items():
                p.chmod(stat.S_IMODE(mode))
        return
    target.mkdir()
    mount = shutil.which("mount")
    done = mount is not None and subprocess.run([mount, "--bind", "-o", "ro", str(source), str(target)],
                                                capture_output=True).returncode == 0
    if not done:
        pytest.skip("running as root without the right to mount: no read-only directory to test with")
    try:
        if os.access(target, os.W_OK):
            pytest.skip("the bind mount is not read-only on this system")
        yield target
    finally:
        subprocess.run(["umount", "--lazy", str(target)], check=True)  # lazy: also while a failed test holds a file
