"""Shipped RDDL benchmark files (data). ``ippc2011/`` holds the IPPC 2011 MDP domains; see its provenance.json."""
