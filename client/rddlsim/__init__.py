"""The IPPC competition protocol (rddlsim's XML over TCP): ``protocol.py`` (framing, messages, errors),
``bridge.py`` (``play_session``: one whole session with a player) and ``players.py`` (noop, in-process, daemon)."""
