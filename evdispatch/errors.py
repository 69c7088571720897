"""Typed errors of evdispatch, so that callers can choose between retry and safe state."""


class EvDispatchError(Exception):
    """Base class of every error raised on purpose by evdispatch."""


class ConfigError(EvDispatchError):
    """The site configuration is invalid; ``problems`` lists every finding of the file."""

    def __init__(self, problems: list[str], path: str | None = None):
        self.problems = list(problems)
        self.path = path
        where = f"{path}: " if path else ""
        head = f"{where}{len(self.problems)} configuration problem(s)"
        super().__init__(head + "\n" + "\n".join(f"  {p}" for p in self.problems))


class DataError(EvDispatchError):
    """Input data (history files, forecasts, CSV) are missing or malformed."""


class ConvergenceError(EvDispatchError):
    """A numerical iteration (load flow, LOPF loop) did not converge."""


class SolverError(EvDispatchError):
    """An optimization solve failed or was infeasible; ``family`` names the cause if known."""

    def __init__(self, message: str, family: str | None = None, status: str | None = None):
        self.family = family
        self.status = status
        super().__init__(message)
