"""``ippc play`` and client.daemon.play: the simulator runs in the client, the daemon chooses the actions."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from client.daemon.play import play
from client.daemon.session import PlannerUnavailable
from planner.agents import build_agent
from planner.simulator import run_episode
from tests.server.helpers import ROOT, boolean_mdp, free_port, start_daemon


def ippc(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "client", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_ippc_play_prints_returns_and_mean_se_equal_to_in_process(tmp_path: Path) -> None:
    mdp = boolean_mdp(seed=9, n=6, n_actions=4, horizon=10)
    mdp.save(tmp_path / "mdp.npz")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp_path, "--agent", "noop", "--listen", endpoint, "--mdp", str(tmp_path / "mdp.npz")):
        out = ippc("play", str(tmp_path / "mdp.npz"), "--episodes", "4", "--seed", "3", "--endpoint", endpoint,
                   "--agent", "random", "--option", "seed=6", "--timeout", "20", "--step-seconds", "5")
    assert out.returncode == 0, out.stderr
    lines = [line for line in out.stdout.splitlines() if line.startswith("episode")]
    returns = [run_episode(mdp, build_agent("random", mdp, seed=6), 3 + e).total for e in range(4)]
    assert len(lines) == 4
    for line, expected in zip(lines, returns, strict=True):
        assert float(re.search(r"return\s+(\S+)", line).group(1)) == pytest.approx(expected, abs=1e-4)
        assert "decision mean" in line
    summary = re.search(r"mean return (\S+) ± (\S+) \(SE, 4 episodes\)", out.stdout)
    assert summary is not None, out.stdout
    assert float(summary.group(1)) == pytest.approx(np.mean(returns), abs=1e-4)
    assert float(summary.group(2)) == pytest.approx(np.std(returns, ddof=1) / math.sqrt(4), abs=1e-4)


def test_ippc_play_without_a_daemon_is_one_clear_error() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    start = time.monotonic()
    out = ippc("play", "sysadmin_inst_mdp__1", "--episodes", "1", "--endpoint", endpoint, "--timeout", "1")
    assert out.returncode == 2
    assert out.stderr.startswith(f"ippc: error: cannot connect to a planner daemon or router at {endpoint}")
    assert "Traceback" not in out.stderr
    assert time.monotonic() - start < 60


def test_play_refuses_a_daemon_instance_with_other_fluents(tmp_path: Path) -> None:
    served = boolean_mdp(seed=1, n=5, horizon=4)
    served.save(tmp_path / "served.npz")
    local = boolean_mdp(seed=1, n=6, horizon=4)        # same name, one more fluent
    assert served.name == local.name
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp_path, "--agent", "noop", "--listen", endpoint, "--mdp", str(tmp_path / "served.npz")):
        with pytest.raises(ValueError, match="has other fluents than the local one .5 vs 6 state fluents"):
            play(local, episodes=1, seed=0, endpoint=endpoint, timeout=10)
        with pytest.raises(ValueError, match="episodes must be >= 1"):
            play(local, episodes=0, seed=0, endpoint=endpoint, timeout=10)


def test_play_without_reconnect_reports_a_dead_daemon(tmp_path: Path) -> None:
    mdp = boolean_mdp(seed=2, n=4, horizon=30)
    mdp.save(tmp_path / "mdp.npz")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = start_daemon(tmp_path, "--agent", "noop", "--listen", endpoint, "--mdp", str(tmp_path / "mdp.npz"))

    def kill_after_first(e: int, _played: object) -> None:
        daemon.proc.kill()
        daemon.wait(10)

    try:
        with pytest.raises(PlannerUnavailable, match="no answer from planner"):
            play(mdp, episodes=3, seed=0, endpoint=endpoint, timeout=5, on_episode=kill_after_first)
    finally:
        daemon.stop()


def test_local_daemon_runs_play_and_stops_cleanly(tmp_path: Path) -> None:
    from client.daemon.local import LocalDaemon

    mdp = boolean_mdp(seed=3, n=4, horizon=5)
    mdp.save(tmp_path / "mdp.npz")
    daemon = LocalDaemon(["--agent", "random", "--mdp", str(tmp_path / "mdp.npz"), "--planner-id", "local"],
                         log_path=tmp_path / "local.log")
    try:
        assert daemon.planner_id == "local" and daemon.endpoint.startswith("tcp/127.0.0.1:")
        report = play(mdp, episodes=2, seed=1, endpoint=daemon.endpoint, timeout=10)
        assert [p.episode.total for p in report.episodes] == pytest.approx(
            [run_episode(mdp, build_agent("random", mdp), 1 + e).total for e in range(2)])
    finally:
        assert daemon.stop() == 0
    assert '"event": "decision"' in (tmp_path / "local.log").read_text()
    with pytest.raises(RuntimeError, match="(?s)the planner daemon exited with status 2:.*unknown agent 'nobody'"):
        LocalDaemon(["--agent", "nobody"], log_path=tmp_path / "bad.log")


def test_ippc_play_reports_a_failing_planner_as_failed_episodes_and_counts_overruns(tmp_path: Path) -> None:
    from tests.server.fake_agents import AGENTS
    from tests.server.helpers import write_config

    mdp = boolean_mdp(seed=4, n=4, n_actions=3, horizon=6)
    mdp.save(tmp_path / "mdp.npz")
    config = write_config(tmp_path / "d.json5", {"plugins": {"ippc": {"agents": AGENTS}}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_daemon(tmp_path, "--config", str(config), "--agent", "noop", "--listen", endpoint,
                      "--mdp", str(tmp_path / "mdp.npz")):
        failing = ippc("play", str(tmp_path / "mdp.npz"), "--episodes", "2", "--endpoint", endpoint,
                       "--agent", "failing", "--option", "every=5", "--timeout", "20")       # raises at step 1
        sleepy = ippc("play", str(tmp_path / "mdp.npz"), "--episodes", "1", "--endpoint", endpoint,
                      "--agent", "sleepy", "--option", "sleep=1.5", "--step-seconds", "0.05", "--timeout", "20")
    assert failing.returncode == 1, failing.stderr
    lines = [line for line in failing.stdout.splitlines() if line.startswith("episode")]
    assert len(lines) == 2 and all("FAILED after 1 steps" in line and "ZeroDivisionError" in line for line in lines)
    assert "return" not in " ".join(lines) and "mean return" not in failing.stdout      # no noop's return
    assert "2 of 2 episodes FAILED" in failing.stdout
    assert sleepy.returncode == 0, sleepy.stderr
    assert "noop after deadline overrun: 6 of 6 decisions" in sleepy.stdout
