"""Fitting the EV model of a station on its history (tool chain steps 1-4) and the
held-out KS check."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from evdispatch.controller.forecast import metrics
from evdispatch.controller.forecast.ev_data import DAY_TYPES, FEATURES, EvHistory
from evdispatch.controller.forecast.ev_model import EvModel, GroupModel
from evdispatch.controller.forecast.ev_select import (
    COUNT_MODELS,
    FitChoice,
    GroupData,
    choose_count_model,
    choose_session_model,
    count_distribution,
)
from evdispatch.controller.forecast.ev_sources import history_label, read_history
from evdispatch.controller.forecast.ev_variants import (
    SCORE_FEATURES,
    _score_columns,
    dequantize,
    fit_at_orders,
    plan_orders,
    score_samples,
)
from evdispatch.errors import DataError


def _group_day_types(
    hist: EvHistory, min_days: int, min_sessions: int
) -> dict[str, tuple[list[str], list[str]]]:
    """Group key -> (day types it serves, day types whose data it is fitted on) (step 1)."""
    days = hist.day_counts.groupby("day_type")["day"].nunique()
    sess = hist.sessions.groupby("day_type").size()

    def enough(types) -> bool:
        nd = sum(int(days.get(t, 0)) for t in types)
        ns = sum(int(sess.get(t, 0)) for t in types)
        return nd >= min_days and ns >= min_sessions

    groups: dict[str, list[str]] = {}
    leftovers: list[str] = []
    for coarse_key, fine in (("mon-fri", ["mon-thu", "fri"]), ("sat-sun", ["sat", "sun"])):
        if all(enough([t]) for t in fine):
            for t in fine:
                groups[t] = ([t], [t])
        elif enough(fine):
            groups[coarse_key] = (fine, fine)
        else:
            leftovers.extend(fine)
    if leftovers:
        if not enough(DAY_TYPES):
            raise DataError(
                f"{hist.source}: too few data for any day type: "
                f"{int(days.sum())} days, {int(sess.sum())} sessions "
                f"(need {min_days} days and {min_sessions} sessions)"
            )
        groups["all"] = (leftovers, list(DAY_TYPES))
    return groups



def fit_ev_model(*args, **kwargs) -> EvModel:
    """Fit the EV model of a station on a history; see :func:`_fit_ev_model` for parameters.

    BLAS is limited to one thread while fitting: the GMM fits solve thousands of tiny
    triangular systems, for which multi-threaded BLAS is an order of magnitude slower
    (measured 4.3 s against 0.26 s for one order-8 fit on a shared 2-core machine).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return _fit_ev_model(*args, **kwargs)


def _fit_ev_model(
    hist: EvHistory,
    station_id: str,
    orders=range(1, 9),
    folds: int = 5,
    corr_tol: float = 0.5,
    weights=(1.0, 1.0, 1.0),
    min_days: int = 8,
    min_sessions: int = 150,
    max_sessions: int = 5000,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    fixed_choice: FitChoice | None = None,
    fixed_counts: str | None = None,
) -> EvModel:
    """Fit the EV model of a station on a history (tool chain steps 1-4).

    The orders of every GMM come from the G-fold CV on the history's sessions; the variant,
    the transforms, the order rules and the session-count model are chosen on inner folds
    of the history's days (:mod:`~evdispatch.controller.forecast.ev_select`). Only ``hist``
    enters: fitted on the training days of a split, the held-out days play no part.

    Parameters
    ----------
    hist : EvHistory
        Sessions and day counts (from :mod:`evdispatch.controller.forecast.ev_data`).
    station_id : str
        EVCS id the model is for.
    orders : iterable of int, default 1..8
        Candidate GMM orders.
    folds : int, default 5
        Folds G of the cross-validation of the orders.
    corr_tol : float, default 0.5
        Pearson tolerance of the mixed variant.
    weights : (w1, w2, w3), default (1, 1, 1)
        Weights of E (reported scores).
    min_days, min_sessions : int
        Minimum data of a day-type group before it is merged (step 1).
    max_sessions : int, default 5000
        Sessions per group used for fitting (random subsample above; keeps training fast).
    seed : int
        Seed of subsampling, folds, fits and scoring.
    progress : callable(str), optional
        Called with a short message before each group.
    fixed_choice : FitChoice, optional
        Take this session model instead of choosing one on inner folds (comparisons:
        ``FitChoice()`` is the former fixed model).
    fixed_counts : str, optional
        Take this count model of :data:`COUNT_MODELS` instead of choosing one.

    Raises
    ------
    DataError
        Too few data for any group.
    """
    t0 = time.perf_counter()
    orders = list(orders)
    groups_def = _group_day_types(hist, min_days, min_sessions)
    rng = np.random.default_rng(seed)
    data: dict[str, GroupData] = {}
    dtg: dict[str, str] = {}
    for key, (types, data_types) in groups_def.items():
        if progress is not None:
            progress(f"{station_id}: {key}")
        sel = hist.sessions[hist.sessions["day_type"].isin(data_types)]
        x = sel[list(FEATURES)].to_numpy(dtype=float)
        days = sel["day"].to_numpy()
        if x.shape[0] > max_sessions:
            pick = rng.choice(x.shape[0], size=max_sessions, replace=False)
            x, days = x[pick], days[pick]
        x = dequantize(x, hist.resolution, rng)
        max_order = max(1, min(max(orders), x.shape[0] // (2 * folds)))
        grp_orders = [k for k in orders if k <= max_order] or [1]
        data[key] = GroupData(x, days, plan_orders(x, grp_orders, folds, corr_tol, seed,
                                                   hist.derived))
        for t in types:
            dtg[t] = key
    group_types = {t: groups_def[k][1] for t, k in dtg.items()}
    if fixed_choice is None:
        choice, choice_rows = choose_session_model(data, dtg, hist.sessions, hist.days, seed)
    else:
        choice, choice_rows = fixed_choice, []
    if fixed_counts is None:
        counts, count_rows = choose_count_model(hist.day_counts, group_types, hist.days, seed)
    elif fixed_counts in COUNT_MODELS:
        counts, count_rows = fixed_counts, []
    else:
        raise DataError(f"unknown count model {fixed_counts!r} (expected one of {COUNT_MODELS})")
    groups: dict[str, GroupModel] = {}
    scores: list[dict] = []
    for key, (types, data_types) in groups_def.items():
        x = data[key].x
        variants = fit_at_orders(x, data[key].plan, choice.transform_map(), choice.marginal_se,
                                 choice.joint_se, seed)
        for name, v in variants.items():
            gen = v.sample(max(5 * x.shape[0], 5000), rng)
            s = score_samples(x, gen, weights)
            row = {
                "day_type": key,
                "variant": name,
                "order": v.order_label,
                "A": s["A"],
                "B": s["B"],
                "R": s["R"],
                "E": s["E"],
                "ks_p": s["ks_p_min"],
                "ks_passed": s["ks_passed"],
                "ks_of": len(SCORE_FEATURES),
                "chosen": name == choice.variant,
            }
            row.update({f"ks_p_{f}": p for f, p in s["ks_p"].items()})
            scores.append(row)
        dc = hist.day_counts[hist.day_counts["day_type"].isin(data_types)]["n_sessions"]
        vals, probs = count_distribution(hist.day_counts, "group", types[0], data_types)
        groups[key] = GroupModel(key, list(types), variants[choice.variant], vals, probs,
                                 int(np.isin(hist.sessions["day_type"], data_types).sum()),
                                 int(dc.size))
    by_type = {}
    if counts != "group":
        by_type = {t: count_distribution(hist.day_counts, counts, t, group_types[t])
                   for t in dtg}
    meta = {
        "n_sessions": int(len(hist.sessions)),
        "n_station_days": int(len(hist.day_counts)),
        "history_tz": hist.tz,
        "dropped": dict(hist.dropped),
        "orders": orders,
        "folds": folds,
        "corr_tol": corr_tol,
        "weights": list(weights),
        "max_sessions": max_sessions,
        "seed": seed,
        "choice": {**choice.to_dict(), "counts": counts},
        "choice_criteria": [_round_row(r) for r in choice_rows + count_rows],
        "train_s": round(time.perf_counter() - t0, 2),
    }
    return EvModel(station_id, hist.source, groups, dtg, scores, meta, by_type)


def _round_row(row: dict) -> dict:
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}


def train_ev_models(cfg, data_dir=None, progress=None, seed: int = 0) -> dict[str, EvModel]:
    """Fit the EV model of every ``cfg.resources.evcs`` from its ``history``.

    Parameters
    ----------
    cfg : SiteConfig
        Site configuration; stations without ``history`` are skipped.
    data_dir : path, optional
        Data folder (default :func:`evdispatch.paths.data_dir`).
    progress : callable(str) or tqdm-like, optional
        Called with a message per fitted group (a tqdm bar gets ``set_postfix_str``).
    seed : int
        Seed of the fits.

    Returns
    -------
    dict[str, EvModel]
        Station id -> fitted model.
    """
    from evdispatch.paths import data_dir as _default_data_dir

    data_dir = Path(data_dir) if data_dir is not None else _default_data_dir()
    if callable(progress):
        report = progress
    elif progress is not None and hasattr(progress, "set_postfix_str"):
        def report(msg: str) -> None:
            progress.set_postfix_str(msg)
    else:
        report = None
    models: dict[str, EvModel] = {}
    histories: dict[tuple[str, int], EvHistory] = {}
    for st in cfg.resources.evcs:
        if not st.history:
            continue
        key = (history_label(st.history), int(st.max_active_plugs))
        if key not in histories:
            histories[key] = read_history(st.history, data_dir, int(st.max_active_plugs),
                                          site_dir=cfg.resolve("."))
        models[st.id] = fit_ev_model(histories[key], st.id, seed=seed, progress=report)
    return models



def holdout_ks(model: EvModel, test: EvHistory, per_session: int = 5, rng=None) -> dict[str, float]:
    """Two-sample KS p-values of the model against held-out sessions, per scored feature.

    For every held-out session ``per_session`` sessions are generated from the group of
    its day type, so that the generated sample has the held-out mix of day types.

    Parameters
    ----------
    model : EvModel
        Model fitted without the held-out days.
    test : EvHistory
        The held-out sessions.
    per_session : int, default 5
        Generated sessions per held-out session.
    rng : numpy Generator, int or None

    Returns
    -------
    dict
        Feature of :data:`SCORE_FEATURES` -> p-value.
    """
    rng = np.random.default_rng(rng)
    obs = test.sessions[list(FEATURES)].to_numpy(dtype=float)
    if obs.shape[0] == 0:
        raise DataError("no held-out session")
    gen = []
    for t, n in test.sessions.groupby("day_type").size().items():
        grp = model.groups[model.day_type_group[t]]
        gen.append(grp.variant.sample(int(n) * per_session, rng))
    so = _score_columns(obs)
    sg = _score_columns(np.vstack(gen))
    return {f: metrics.ks_test(so[:, j], sg[:, j])[1] for j, f in enumerate(SCORE_FEATURES)}
