"""Small controllers for the solver-process tests, importable by name in the worker."""

from __future__ import annotations

import os


class Doubler:
    """Answers ``(its pid, 2 x, calls so far)``; raises on a negative input."""

    name = "doubler"

    def __init__(self, cfg):
        self.calls = 0

    def solve(self, x):
        if x < 0:
            raise ValueError(f"negative input {x}")
        self.calls += 1
        return os.getpid(), 2 * x, self.calls


def broken(cfg):
    raise ValueError("this site has no MPC")
