"""A cache of the simulated day's realizations, so that ``evdispatch sim`` starts in seconds.

Computing a day's load and PV profiles reads a year of SimBench profiles and runs the pvlib
chain on the Payerne weather (pandas and pvlib imports included, seconds of CPU); sampling a
day of EV sessions imports pandas for the fitted EV models. Both are deterministic functions
of their inputs, so their results are stored once and read back exactly: the profiles as an
``.npz`` of float64 arrays on int64 epoch-nanosecond instants, the sessions as JSON of the
values the charger simulator uses. Reading either needs only numpy.

An entry is keyed by a SHA-256 fingerprint of everything the result depends on: the site's
sections that enter the computation, the day (and seed), the source files (path, size and
modification time), the code that computes it (a hash of its source files) and the versions of
the libraries in the chain. Any change gives a new key, so a stale entry is never read; old
entries are simply left behind (the folder can be deleted at any time).

The folder is ``$EVDISPATCH_CACHE``, else ``$XDG_CACHE_HOME/evdispatch``, else
``~/.cache/evdispatch``; ``EVDISPATCH_CACHE=off`` turns the cache off. A folder that cannot
be written only costs the recomputation (logged once per entry).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Iterable, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from evdispatch.sim_devices.plant import Profiles

__all__ = ["cache_dir", "fingerprint", "file_stamp", "code_stamp", "read_profiles",
           "write_profiles", "read_sessions", "write_sessions"]

log = logging.getLogger(__name__)

#: Bumped when the layout of an entry changes.
FORMAT = 1

_OFF = {"off", "0", "no", "false", "none"}


def cache_dir() -> Path | None:
    """The cache folder (not created here), or None when ``EVDISPATCH_CACHE=off``."""
    env = os.environ.get("EVDISPATCH_CACHE")
    if env is not None:
        if env.strip().lower() in _OFF or not env.strip():
            return None
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "evdispatch"


def file_stamp(path: str | Path) -> list:
    """``[resolved path, size, mtime_ns]`` of a source file (``[path, None, None]`` if absent)."""
    p = Path(path).resolve()
    try:
        st = p.stat()
    except OSError:
        return [str(p), None, None]
    return [str(p), st.st_size, st.st_mtime_ns]


def code_stamp(paths: Iterable[str | Path]) -> str:
    """SHA-256 of the contents of source files (the code that computes an entry)."""
    h = hashlib.sha256()
    for p in sorted(str(x) for x in paths):
        h.update(p.rsplit("/", 1)[-1].encode())
        try:
            h.update(Path(p).read_bytes())
        except OSError:
            h.update(b"\0missing")
    return h.hexdigest()


def versions(*dists: str) -> dict[str, str | None]:
    """Installed versions of distributions (None when not installed), without importing them."""
    out = {}
    for d in dists:
        try:
            out[d] = metadata.version(d)
        except metadata.PackageNotFoundError:
            out[d] = None
    return out


def fingerprint(parts: Mapping[str, Any]) -> str:
    """Key of an entry: SHA-256 (24 hex digits) of its inputs as canonical JSON."""
    text = json.dumps({"format": FORMAT, **parts}, sort_keys=True, default=str,
                      separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _entry(kind: str, key: str, suffix: str) -> Path | None:
    root = cache_dir()
    return None if root is None else root / f"{kind}-{key}{suffix}"


def _write_atomic(path: Path, write) -> None:
    """Write through a temporary file in the same folder, then rename (readers never see a
    partial entry, concurrent writers of one key write the same bytes)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                write(fh)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as exc:
        log.info("cache entry %s not written: %s", path, exc)


# --------------------------------------------------------------------------- profiles


def read_profiles(key: str) -> Profiles | None:
    """The cached profiles of ``key``, or None (absent, unreadable or cache off)."""
    path = _entry("profiles", key, ".npz")
    if path is None or not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            parts: dict[str, dict[str, np.ndarray]] = {
                "p_load_kw": {}, "q_load_kvar": {}, "p_pv_kw": {}}
            for name in z.files:
                kind, _, rid = name.partition("/")
                if kind in parts:
                    parts[kind][rid] = z[name]
            return Profiles.from_epoch_ns(z["t_ns"], **parts)
    except (OSError, ValueError, KeyError) as exc:
        log.info("cache entry %s unreadable (%s): recomputing", path, exc)
        return None


def write_profiles(key: str, profiles: Profiles) -> None:
    """Store ``profiles`` under ``key`` (no-op when the cache is off)."""
    path = _entry("profiles", key, ".npz")
    if path is None:
        return
    arrays = {"t_ns": profiles.t_ns}
    for kind in ("p_load_kw", "q_load_kvar", "p_pv_kw"):
        for rid, arr in getattr(profiles, kind).items():
            arrays[f"{kind}/{rid}"] = np.asarray(arr, dtype=float)
    _write_atomic(path, lambda fh: np.savez(fh, **arrays))


# --------------------------------------------------------------------------- sessions


def read_sessions(key: str) -> dict[str, list[dict]] | None:
    """The cached sessions of ``key`` (station id -> list of session dicts), or None."""
    path = _entry("sessions", key, ".json")
    if path is None or not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
            raise ValueError("not a mapping of station id to a list")
        return data
    except (OSError, ValueError) as exc:
        log.info("cache entry %s unreadable (%s): recomputing", path, exc)
        return None


def write_sessions(key: str, sessions: Mapping[str, list[dict]]) -> None:
    """Store sessions (station id -> list of JSON-able dicts) under ``key``."""
    path = _entry("sessions", key, ".json")
    if path is None:
        return
    text = json.dumps(sessions, sort_keys=True, indent=0)
    _write_atomic(path, lambda fh: fh.write(text.encode("utf-8")))
