"""Talking to planner daemons over Zenoh: ``session.py`` (``PlannerSession``, discovery), ``play.py`` (episodes
simulated here, decided by a daemon) and ``local.py`` (a daemon started as a subprocess on loopback)."""
