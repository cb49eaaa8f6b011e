"""RDDL front end: parse, ground, compile and the catalog of shipped instances."""
