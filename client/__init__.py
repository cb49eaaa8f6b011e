"""The client side: ``commands/`` (the ``ippc`` command line), ``daemon/`` (planner daemons over Zenoh),
``rddlsim/`` (the competition protocol), ``results/`` (evaluations, store, replay, leaderboard) and ``stats.py``."""
