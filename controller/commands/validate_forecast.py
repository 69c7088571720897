"""``evdispatch validate-forecast --config FILE``: held-out KS of the forecast models.

Fits every model on a random share of the history days and tests it on the others, for
several split seeds (see :mod:`evdispatch.controller.forecast.validate`). A report: the exit
code is 0 whenever it ran, whatever the p-values; 2 for bad input.
"""

from __future__ import annotations

import argparse


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(t) for t in text.split(",") if t.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected seeds like 0,1,2, got {text!r}") from exc
    if not seeds:
        raise argparse.ArgumentTypeError("expected at least one seed")
    return seeds


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1), got {text!r}") from exc
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1), got {text!r}")
    return v


def _workers(text: str) -> int:
    try:
        v = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number of workers >= 1, got {text!r}") from exc
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a number of workers >= 1, got {text!r}")
    return v


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "validate-forecast",
        help="held-out KS validation of the EV, load and PV forecast models",
        description="Fit the forecast models on the training days only (a random share of "
        "the history days per seed) and test them on the held-out days: per EV station and "
        "feature the two-sample KS p-value per seed and how many pass at 5 %%, beside the KS "
        "of the raw training against the raw test data (the floor any model can reach); "
        "the load model's daily energy KS and 5-95 %% band coverage; the PV band coverage.",
    )
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument("--station", default=None, help="only this EVCS id")
    parser.add_argument("--holdout", type=_fraction, default=0.2,
                        help="share of the days held out (default 0.2)")
    parser.add_argument("--seeds", type=_seeds, default=[0, 1, 2, 3, 4],
                        help="split seeds, comma separated (default 0,1,2,3,4)")
    parser.add_argument("--data", default=None,
                        help="data folder (default: $EVDISPATCH_DATA or ../shared/data)")
    parser.add_argument("--workers", type=_workers, default=None, metavar="N",
                        help="worker processes for the EV split seeds (default: cores, at "
                        "most 2; 1 = in this process); the report does not depend on it")
    parser.add_argument("--no-load", action="store_true", help="skip the load models")
    parser.add_argument("--no-pv", action="store_true", help="skip the PV model")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--markdown", action="store_true",
                        help="print markdown tables (for docs/forecasting.md)")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    import json
    from pathlib import Path

    from evdispatch.controller.config import load_config
    from evdispatch.controller.forecast import validate
    from evdispatch.errors import DataError
    from evdispatch.paths import data_dir as default_data_dir

    cfg = load_config(args.config)
    data = Path(args.data) if args.data else default_data_dir()
    if not data.is_dir():
        raise DataError(f"data folder not found: {data} (set EVDISPATCH_DATA or --data)")
    ids = [st.id for st in cfg.resources.evcs]
    if args.station is not None and args.station not in ids:
        raise DataError(f"--station {args.station!r}: no such EVCS (expected one of {ids})")
    import os

    workers = args.workers if args.workers is not None else min(2, os.cpu_count() or 1)
    report = validate.validate_site(cfg, data, station=args.station, holdout=args.holdout,
                                    seeds=args.seeds, loads=not args.no_load, pv=not args.no_pv,
                                    workers=workers)
    if args.json:
        print(json.dumps(report, indent=1, allow_nan=False, default=float))
    else:
        print(validate.format_report(report, markdown=args.markdown))
    return 0
