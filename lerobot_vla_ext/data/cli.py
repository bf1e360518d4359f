"""`lerobot-vla-data <maker> --help`: make LeRobotDataset v3 folders locally (no hub needed)."""

from __future__ import annotations

import argparse
import logging
import sys

from lerobot_vla_ext.data import metaworld, synthetic
from lerobot_vla_ext.data.options import dataclass_from_args


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lerobot-vla-data", description=__doc__)
    subparsers = parser.add_subparsers(dest="maker", required=True, metavar="{metaworld,synthetic}")
    metaworld.add_cli(subparsers)
    synthetic.add_cli(subparsers)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        cfg = dataclass_from_args(args.config_cls, args)
        dataset = args.make(cfg)
    except (ValueError, FileExistsError, RuntimeError) as error:
        print(f"lerobot-vla-data {args.maker}: error: {error}", file=sys.stderr)
        return 2
    print(
        f"Wrote {dataset.root}: {dataset.num_episodes} episodes, {dataset.num_frames} frames, "
        f"{len(dataset.meta.tasks)} tasks, fps {dataset.fps}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
