"""Distributed map optimisation: UDON and its baselines as I/O-free agents (see ``factory.make_agent``)."""
