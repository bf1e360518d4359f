"""`lerobot-vla-data <maker> --help`: make LeRobotDataset v3 folders locally (no hub needed)."""

from __future__ import annotations

import argparse
import logging
import sys

from lerobot_vla_ext.cli import LeRobotArgumentParser, run_cli
from lerobot_vla_ext.data import libero, memory_cue, metaworld, synthetic
from lerobot_vla_ext.data.options import add_dataclass_arguments, dataclass_from_args

# name -> (module whose docstring is the maker's --help text, its options dataclass, its make function, summary)
MAKERS = {
    "metaworld": (
        metaworld,
        metaworld.MetaworldMakerConfig,
        metaworld.make_metaworld_dataset,
        "Scripted-expert MetaWorld demonstrations.",
    ),
    "memory_cue": (
        memory_cue,
        memory_cue.MemoryCueMakerConfig,
        memory_cue.make_memory_cue_dataset,
        "The cue-memory task (MVP): which target to reach was shown only at the start.",
    ),
    "libero": (
        libero,
        libero.LiberoMakerConfig,
        libero.make_libero_dataset,
        "Scripted-expert LIBERO-Object pick-and-place demonstrations (needs `lerobot-vla-libero setup`).",
    ),
    "synthetic": (
        synthetic,
        synthetic.SyntheticMakerConfig,
        synthetic.make_synthetic_dataset,
        "A fast synthetic dataset for tests.",
    ),
}


def main(argv: list[str] | None = None) -> int:
    parser = LeRobotArgumentParser(prog="lerobot-vla-data", description=__doc__)
    subparsers = parser.add_subparsers(dest="maker", required=True, metavar="{" + ",".join(MAKERS) + "}")
    for name, (module, config_cls, make, summary) in MAKERS.items():
        sub = subparsers.add_parser(
            name, help=summary, description=module.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
        )
        add_dataclass_arguments(sub, config_cls)
        sub.add_config_path()
        sub.set_defaults(config_cls=config_cls, make=make)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    def make() -> int:
        dataset = args.make(dataclass_from_args(args.config_cls, args))
        print(
            f"Wrote {dataset.root}: {dataset.num_episodes} episodes, {dataset.num_frames} frames, "
            f"{len(dataset.meta.tasks)} tasks, fps {dataset.fps}"
        )
        return 0

    return run_cli(f"lerobot-vla-data {args.maker}", make)


if __name__ == "__main__":
    sys.exit(main())
