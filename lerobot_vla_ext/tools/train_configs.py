"""`lerobot-vla-configs`: where the packaged train configs are (`lerobot_vla_ext/configs/`, package data).

    lerobot-vla-configs                        # every config, one path per line
    lerobot-vla-configs --describe             # every config with one line on what it follows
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

# What each packaged config follows (configs/README.md says more).
DESCRIPTIONS = {
    "act_metaworld_cpu.json": "LeRobot's own ACT on MetaWorld, CPU: a baseline outside the pi family",
    "gf_vla_authors_reading.json": "GF-VLA as the GateFlow authors' released code and training scripts compute "
    "it (Being-H's MPG), from lerobot/pi05_base (GPU)",
    "gf_vla_authors_tiny_cpu.json": "the authors' reading of GF-VLA at CPU size",
    "gf_vla_libero.json": "GF-VLA as the GateFlow paper's text and Table 4 give it, on LIBERO from lerobot/pi05_base "
    "(GPU)",
    "gf_vla_tiny_cpu.json": "the paper's reading of GF-VLA at CPU size",
    "mvp_finetune_paper.json": "MVP's fine-tuning stage (memory K = 128), the paper's Tables 5-7 (GPU)",
    "mvp_memory_cue_cpu.json": "MVP on the memory-cue task at CPU size",
    "mvp_pretrain_paper.json": "MVP's pre-training stage on CogACT's backbones, the paper's Tables 5-7 (GPU)",
    "swol_oft_paper.json": "SWOL on OpenVLA-OFT from OpenVLA-7B, the SWOL paper's Table 6 (GPU)",
    "swol_oft_tiny_cpu.json": "SWOL on the OFT-style VLA at CPU size",
    "swol_pi05_tiny_cpu.json": "SWOL on pi0.5 at CPU size",
    "swol_pi0_paper.json": "SWOL on pi0 from lerobot/pi0_base, the SWOL paper's Table 4 and openpi's schedule (GPU)",
    "swol_pi0_tiny_cpu.json": "SWOL on pi0 at CPU size",
    "swol_pi0fast_paper.json": "SWOL on pi0-FAST from lerobot/pi0fast_base with PI's FAST tokenizer (GPU)",
    "swol_pi0fast_tiny_cpu.json": "SWOL on pi0-FAST at CPU size",
    "vla_ext_oft_paper.json": "the OFT-style VLA from OpenVLA-7B, OpenVLA-OFT's recipe (GPU)",
    "vla_ext_oft_tiny_cpu.json": "the OFT-style VLA at CPU size",
    "vla_ext_pi05_state_tiny_cpu.json": "pi0.5 at CPU size with its own prompt (task and discretised state)",
    "vla_ext_pi05_tiny_cpu.json": "pi0.5 at CPU size without the state in its prompt: the base GF-VLA and SWOL "
    "are paired with",
    "vla_ext_pi0_tiny_cpu.json": "pi0 at CPU size",
    "vla_ext_pi0fast_tiny_cpu.json": "pi0-FAST at CPU size, with a FAST tokenizer fitted on your data",
}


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
    parser.add_argument("--describe", action="store_true", help="each config's name and what it follows")
    args = parser.parse_args(argv)

    def run() -> int:
        paths = [config_path(args.name)] if args.name else [config_dir() / name for name in config_names()]
        if args.describe:
            width = max(len(path.name) for path in paths)
            print("\n".join(f"{path.name:<{width}}  {DESCRIPTIONS.get(path.name, '')}" for path in paths))
        else:
            print("\n".join(str(path) for path in paths))
        return 0

    return run_cli("lerobot-vla-configs", run)


if __name__ == "__main__":
    sys.exit(main())
