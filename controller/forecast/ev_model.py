"""The fitted EV model of a station: day-type groups, persistence and scenario sampling."""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from evdispatch.controller.forecast.ev_data import DAY_TYPES, FEATURES, day_type
from evdispatch.controller.forecast.ev_data import FEATURE_INDEX as _IX
from evdispatch.controller.forecast.ev_days import (
    EvScenario,
    EvSession,
    _place_on_day,
    assign_plugs,
    day_bounds,
    day_features,
)
from evdispatch.controller.forecast.ev_variants import VariantModel
from evdispatch.controller.serialize import jsonable
from evdispatch.errors import DataError
from evdispatch.paths import MODELS_DIR

MODEL_KIND = "ev-gmm"
MODEL_VERSION = 1
N_DAYS_SAMPLED = 1000


@dataclass
class GroupModel:
    """The chosen variant and the daily session-count distribution of one day-type group."""

    key: str
    day_types: list[str]
    variant: VariantModel
    count_values: np.ndarray
    count_probs: np.ndarray
    n_sessions: int
    n_days: int

    def to_dict(self) -> dict:
        return {
            "key": self.key,
            "day_types": list(self.day_types),
            "variant": self.variant.to_dict(),
            "count_values": self.count_values.astype(int).tolist(),
            "count_probs": self.count_probs.tolist(),
            "n_sessions": int(self.n_sessions),
            "n_days": int(self.n_days),
        }

    @classmethod
    def from_dict(cls, d: dict) -> GroupModel:
        vals = np.asarray(d["count_values"], dtype=int)
        probs = np.asarray(d["count_probs"], dtype=float)
        if vals.size == 0 or vals.size != probs.size or np.any(vals < 0):
            raise DataError(f"EV group {d.get('key')}: bad session-count distribution")
        if np.any(probs < 0) or not np.isclose(probs.sum(), 1.0, atol=1e-6):
            raise DataError(f"EV group {d.get('key')}: count probabilities must sum to 1")
        return cls(
            str(d["key"]),
            list(d["day_types"]),
            VariantModel.from_dict(d["variant"]),
            vals,
            probs,
            int(d.get("n_sessions", 0)),
            int(d.get("n_days", 0)),
        )



@dataclass
class EvModel:
    """Fitted EV-session model of one station (JSON-able through ``to_dict``/``from_dict``).

    Attributes
    ----------
    station_id : str
        EVCS id of the site config.
    history : str
        History it was fitted on (``"desl-level3"`` | ``"acn-caltech"``).
    groups : dict[str, GroupModel]
        Day-type groups.
    day_type_group : dict[str, str]
        Fine day type (``mon-thu``, ``fri``, ``sat``, ``sun``) -> group key.
    scores : list of dict
        One row per (group, variant): ``day_type, variant, order, A, B, R, E, ks_p,
        ks_passed, chosen`` and per-feature KS p-values ``ks_p_<feature>``.
    meta : dict
        Training facts (sessions, days, dropped rows, seed, settings, the choice made on
        inner folds and its criteria, time).
    count_by_type : dict
        Fine day type -> (values, probabilities) of the daily session count when the
        chosen count model is not the group's (empty: every type uses its group's).
    """

    station_id: str
    history: str
    groups: dict[str, GroupModel]
    day_type_group: dict[str, str]
    scores: list[dict] = field(default_factory=list)
    meta: dict = field(default_factory=dict)
    count_by_type: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def count_distribution(self, day_type_: str) -> tuple[np.ndarray, np.ndarray]:
        """(values, probabilities) of the daily session count of a fine day type."""
        if day_type_ in self.count_by_type:
            return self.count_by_type[day_type_]
        g = self.groups[self.day_type_group[day_type_]]
        return g.count_values, g.count_probs / g.count_probs.sum()

    # -- persistence -------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "kind": MODEL_KIND,
            "version": MODEL_VERSION,
            "station_id": self.station_id,
            "history": self.history,
            "features": list(FEATURES),
            "day_type_group": dict(self.day_type_group),
            "groups": {k: g.to_dict() for k, g in self.groups.items()},
            "scores": [jsonable(s) for s in self.scores],
            "meta": jsonable(self.meta),
            "count_by_type": {t: {"values": v.astype(int).tolist(), "probs": p.tolist()}
                              for t, (v, p) in self.count_by_type.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> EvModel:
        if d.get("kind") != MODEL_KIND:
            raise DataError(f"not an EV model (kind={d.get('kind')!r})")
        if int(d.get("version", -1)) != MODEL_VERSION:
            raise DataError(f"EV model version {d.get('version')} unsupported (need {MODEL_VERSION})")
        if list(d.get("features", [])) != list(FEATURES):
            raise DataError(f"EV model features {d.get('features')} != {list(FEATURES)}")
        groups = {k: GroupModel.from_dict(g) for k, g in d["groups"].items()}
        dtg = {str(k): str(v) for k, v in d["day_type_group"].items()}
        missing = [t for t in DAY_TYPES if dtg.get(t) not in groups]
        if missing:
            raise DataError(f"EV model {d.get('station_id')}: no group for day type(s) {missing}")
        by_type = {}
        for t, c in d.get("count_by_type", {}).items():
            vals = np.asarray(c["values"], dtype=int)
            probs = np.asarray(c["probs"], dtype=float)
            if (t not in DAY_TYPES or vals.size == 0 or vals.size != probs.size
                    or np.any(vals < 0) or np.any(probs < 0)
                    or not np.isclose(probs.sum(), 1.0, atol=1e-6)):
                raise DataError(f"EV model {d.get('station_id')}: bad session-count "
                                f"distribution of day type {t!r}")
            by_type[str(t)] = (vals, probs)
        return cls(
            str(d["station_id"]),
            str(d["history"]),
            groups,
            dtg,
            list(d.get("scores", [])),
            dict(d.get("meta", {})),
            by_type,
        )

    # -- reporting ---------------------------------------------------------------------
    def summary(self) -> pd.DataFrame:
        """Table of every fitted variant per day-type group.

        Columns: ``station, day_type, variant, order, A, B, R, E, ks_p`` (smallest KS p-value
        over the scored features), ``ks_passed`` (features with p >= 0.05, out of
        ``ks_of``), ``chosen`` (the variant chosen on inner folds).
        """
        cols = ["station", "day_type", "variant", "order", "A", "B", "R", "E", "ks_p",
                "ks_passed", "ks_of", "chosen"]
        rows = [{c: s.get(c) for c in cols if c != "station"} | {"station": self.station_id}
                for s in self.scores]
        return pd.DataFrame(rows, columns=cols)

    # -- sampling ----------------------------------------------------------------------
    def group_for(self, day_local: dt.date) -> GroupModel:
        """The group model of a local day (by its day type)."""
        return self.groups[self.day_type_group[day_type(day_local)]]

    def sample_sessions(self, day_local: dt.date, n: int, rng=None) -> np.ndarray:
        """``n`` raw session feature rows of the day's type, within bounds, (n, 6)."""
        rng = np.random.default_rng(rng)
        return self.group_for(day_local).variant.sample(n, rng)

    def sample_days(
        self, day_local: dt.date, n_days: int, station_cfg, tz, rng=None
    ) -> list[list[EvSession]]:
        """Sample ``n_days`` independent realizations of the station's sessions on a day.

        Each day: a session count from the day type's distribution, session features from
        the chosen GMM variant, times placed on the local day (departures cut at the end
        of the day), plugs assigned greedily (:func:`assign_plugs`).

        Parameters
        ----------
        day_local : datetime.date
            The local day of the site.
        n_days : int
            Number of days to sample.
        station_cfg : EVCS config
            Needs ``id``, ``max_active_plugs``, ``p_max_kw`` and ``plugs`` (``id``,
            ``p_max_kw``).
        tz : str or zoneinfo.ZoneInfo
            Site time zone.
        rng : numpy Generator, int or None

        Returns
        -------
        list of list of EvSession
            Sessions of each day, sorted by arrival.
        """
        rng = np.random.default_rng(rng)
        grp = self.group_for(day_local)
        vals, probs = self.count_distribution(day_type(day_local))
        counts = rng.choice(vals, size=n_days, p=probs)
        total = int(counts.sum())
        feats = grp.variant.sample(total, rng) if total else np.empty((0, len(FEATURES)))
        arr_s, dep_s, start_utc, end_utc = _place_on_day(feats, day_local, tz)
        plug_ids = [p.id for p in station_cfg.plugs]
        plug_p = [float(p.p_max_kw) for p in station_cfg.plugs]
        p_station = float(station_cfg.p_max_kw)
        max_active = int(station_cfg.max_active_plugs)
        out: list[list[EvSession]] = []
        pos = 0
        for c in counts:
            idx = np.arange(pos, pos + int(c))
            pos += int(c)
            if idx.size:
                order = idx[np.argsort(arr_s[idx], kind="stable")]
                plugs = assign_plugs(arr_s[order], dep_s[order], len(plug_ids), max_active)
            else:
                order, plugs = idx, np.empty(0, dtype=int)
            day_sessions = []
            for i, pl in zip(order, plugs, strict=True):
                if pl < 0:
                    continue
                f = feats[i]
                day_sessions.append(
                    EvSession(
                        station_id=str(station_cfg.id),
                        plug_id=str(plug_ids[pl]),
                        arrival=start_utc + pd.Timedelta(seconds=float(arr_s[i])),
                        departure=start_utc + pd.Timedelta(seconds=float(dep_s[i])),
                        e_kwh=float(f[_IX["e_kwh"]]),
                        soc_arrival=float(f[_IX["soc_arrival"]]),
                        soc_target=float(f[_IX["soc_target"]]),
                        p_max_kw=float(min(f[_IX["p_max_kw"]], plug_p[pl], p_station)),
                    )
                )
            out.append(day_sessions)
        return out

    def sample_scenarios(
        self,
        day_local: dt.date,
        n: int,
        station_cfg,
        tz,
        rng=None,
        n_days: int = N_DAYS_SAMPLED,
    ) -> list[EvScenario]:
        """``n`` weighted scenarios of the station's sessions on a local day.

        Samples ``n_days`` (default 1000) days (:meth:`sample_days`), computes
        :func:`day_features` of each, clusters them with k-means (scikit-learn, standardized
        features) into ``n`` clusters and returns per cluster the member day nearest to the
        centroid, weighted by the cluster's share of the sampled days. Every scenario is a
        concrete, feasible session list (at most ``max_active_plugs`` at once, no overlap on
        a plug, plug ids from the config).

        Returns
        -------
        list of EvScenario
            ``n`` scenarios (fewer only if the sampled days have fewer than ``n`` distinct
            feature vectors, e.g. a station nearly always empty), sorted by decreasing weight;
            weights sum to 1.
        """

        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        from threadpoolctl import threadpool_limits

        rng = np.random.default_rng(rng)
        with threadpool_limits(limits=1):
            return self._sample_scenarios(day_local, n, station_cfg, tz, rng, n_days)

    def _sample_scenarios(self, day_local, n, station_cfg, tz, rng, n_days) -> list[EvScenario]:
        from sklearn.cluster import KMeans

        days = self.sample_days(day_local, n_days, station_cfg, tz, rng)
        start, end = day_bounds(day_local, tz)
        feats = np.array(
            [day_features(d, start, end, int(station_cfg.max_active_plugs)) for d in days]
        )
        n_distinct = len(np.unique(np.round(feats, 9), axis=0))
        k = min(n, n_distinct)
        sd = feats.std(axis=0)
        sd[sd == 0] = 1.0
        z = (feats - feats.mean(axis=0)) / sd
        if k == 1:
            labels = np.zeros(len(days), dtype=int)
            centers = z.mean(axis=0, keepdims=True)
        else:
            km = KMeans(n_clusters=k, n_init=4, random_state=int(rng.integers(2**31 - 1)))
            labels = km.fit_predict(z)
            centers = km.cluster_centers_
        scen = []
        for c in range(k):
            members = np.flatnonzero(labels == c)
            if members.size == 0:
                continue
            dist = np.sum((z[members] - centers[c]) ** 2, axis=1)
            pick = members[int(np.argmin(dist))]
            scen.append(EvScenario(sessions=list(days[pick]), weight=members.size / len(days)))
        scen.sort(key=lambda s: -s.weight)
        return scen


def save_ev_models(models: dict[str, EvModel], models_dir=MODELS_DIR) -> list[Path]:
    """Write ``ev-<station id>.json`` per model into ``models_dir``; return the paths."""
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for sid, m in models.items():
        p = models_dir / f"ev-{sid}.json"
        p.write_text(json.dumps(m.to_dict(), indent=1, allow_nan=False) + "\n")
        paths.append(p)
    return paths


def load_ev_models(models_dir=MODELS_DIR) -> dict[str, EvModel]:
    """Read every ``ev-*.json`` of ``models_dir`` -> station id -> EvModel.

    Raises
    ------
    DataError
        A file that is not valid JSON or not a valid EV model.
    """
    models = {}
    for p in sorted(Path(models_dir).glob("ev-*.json")):
        try:
            d = json.loads(p.read_text())
            m = EvModel.from_dict(d)
        except (ValueError, KeyError, TypeError, DataError) as exc:
            raise DataError(f"{p}: invalid EV model ({exc})") from exc
        models[m.station_id] = m
    return models

