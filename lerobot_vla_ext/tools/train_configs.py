"""`lerobot-vla-configs`: where the packaged train configs are (`lerobot_vla_ext/configs/`, package data).

    lerobot-vla-configs                        # every config, one path per line
    lerobot-train --config_path=$(lerobot-vla-configs gf_vla_libero.json) ...

From a wheel the configs sit in site-packages; in a checkout the top-level `configs/` links to the same
folder, so `--config_path=configs/<name>` works there too.
"""

from __future__ import annotations

import argparse
import os
import sys
from importlib.resources import files
from pathlib import Path

from lerobot_vla_ext.cli import LeRobotArgumentParser, run_cli


def config_dir() -> Path:
    """The folder of the packaged configs (a real folder: the package is installed unzipped, as pip does)."""
    return Path(os.fspath(files("lerobot_vla_ext") / "configs"))


def config_names() -> list[str]:
    return sorted(path.name for path in config_dir().glob("*.json"))


def config_path(name: str) -> Path:
    """The packaged config `name` (with or without `.json`)."""
    file = config_dir() / (name if name.endswith(".json") else f"{name}.json")
    if not file.is_file():
        raise FileNotFoundError(f"No packaged config {name!r}; the configs are {config_names()}.")
    return file


def main(argv: list[str] | None = None) -> int:
    parser = LeRobotArgumentParser(prog="lerobot-vla-configs", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("name", nargs="?", help="one config (e.g. gf_vla_libero.json); all when left out")
    args = parser.parse_args(argv)

    def run() -> int:
        paths = [config_path(args.name)] if args.name else [config_dir() / name for name in config_names()]
        print("\n".join(str(path) for path in paths))
        return 0

    return run_cli("lerobot-vla-configs", run)


if __name__ == "__main__":
    sys.exit(main())
