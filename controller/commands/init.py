"""``evdispatch init DIR [--site ell]``: an editable copy of a bundled site.

Copies the site's YAML, every bundled YAML that extends it (``ell-sim.yaml`` for ``ell``) and
the folders they name by relative path (register maps, CAN databases, fitted models, the
systemd unit) into ``DIR``, the starting point of one's own site: the copied files find each
other relative to themselves, so ``evdispatch plan --config DIR/ell.yaml`` works at once.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from evdispatch.errors import EvDispatchError

#: Bundled folders and files that every site copy carries.
SHARED = ("registers", "can", "models", "evdispatch.service")


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "init",
        help="write an editable copy of a bundled site (YAML, maps, models)",
        description="Copy a bundled site (its YAML files, register maps, CAN database, "
        "fitted forecast models and systemd unit) into DIR, to edit as one's own site. "
        "DIR must not exist or be empty.",
    )
    parser.add_argument("dir", metavar="DIR", help="folder to create")
    parser.add_argument("--site", default="ell", help="bundled site to copy (default: ell)")
    parser.set_defaults(func=run)
    return parser


def site_files(site: str) -> list[Path]:
    """The bundled YAML files of ``site``: its own and those that extend it."""
    from evdispatch.paths import CONFIG_DIR, bundled_sites

    main = CONFIG_DIR / f"{site}.yaml"
    if not main.is_file():
        raise EvDispatchError(f"no bundled site {site!r} (bundled: "
                              f"{', '.join(_roots(bundled_sites()))})")
    files = [main]
    for path in sorted(CONFIG_DIR.glob("*.yaml")):
        if path != main and _extends(path) == main.name:
            files.append(path)
    return files


def _roots(names: list[str]) -> list[str]:
    from evdispatch.paths import CONFIG_DIR

    return [n for n in names if _extends(CONFIG_DIR / f"{n}.yaml") is None]


def _extends(path: Path) -> str | None:
    import yaml

    raw = yaml.safe_load(path.read_text())
    return raw.get("extends") if isinstance(raw, dict) else None


def run(args) -> int:
    from evdispatch.controller.config import load_config
    from evdispatch.paths import CONFIG_DIR

    dest = Path(args.dir)
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise EvDispatchError(f"{dest} exists and is not an empty folder")
    files = site_files(args.site)
    dest.mkdir(parents=True, exist_ok=True)
    for src in files:
        shutil.copy2(src, dest / src.name)
    for name in SHARED:
        src = CONFIG_DIR / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__"))
        elif src.is_file():
            shutil.copy2(src, dest / name)
    for path in files:  # the copy must be a valid site as it stands
        load_config(dest / path.name)
    names = ", ".join(p.name for p in files)
    print(f"site {args.site!r} written to {dest}: {names} with {', '.join(SHARED)}")
    print(f"next: evdispatch check-config {dest / files[0].name}")
    return 0
