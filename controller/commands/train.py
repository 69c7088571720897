"""``evdispatch train --config FILE [--data DIR] [--models DIR]``: fit every forecast model."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "train",
        help="fit the EV, load and PV forecast models of a site",
        description="Fit every forecast model of the site (EV session mixtures per station, "
        "day-type load Gaussians per load, the PV analog ensemble) from the data folder and "
        "write small JSON parameter files to the models folder. Prints a summary table "
        "(per model: variant, order, A, B, R, E, KS p-value).",
    )
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument("--data", default=None,
                        help="data folder (default: $EVDISPATCH_DATA or ../shared/data)")
    parser.add_argument("--models", default=None, metavar="DIR",
                        help="fitted models folder (default: models/ beside the site YAML)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the fits (default 0)")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes for the independent fits (default: cores, "
                        "at most 2; 1 = in this process); the models do not depend on it")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    from evdispatch.controller.config import load_config
    from evdispatch.controller.forecast.train import format_summary, train_all
    from evdispatch.errors import DataError

    cfg = load_config(args.config)
    t0 = time.perf_counter()
    if args.workers is not None and args.workers < 1:
        raise DataError(f"--workers must be >= 1, got {args.workers}")
    models = Path(args.models) if args.models else cfg.models_dir
    rows = train_all(cfg, args.data, models, progress=not args.no_progress, seed=args.seed,
                     workers=args.workers)
    print(format_summary(rows))
    print(f"models written to {models} in {time.perf_counter() - t0:.1f} s")
    return 0
