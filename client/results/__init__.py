"""Evaluations and their results: ``store.py`` (SQLite), the evaluation plan and loop, episode runners, ``replay.py``,
``leaderboard.py`` and ``plots.py``; ``data/`` holds the IPPC 2011 floors."""
