"""Shared test helpers and independent oracles (pandapower, cvxpy, synthetic data)."""
