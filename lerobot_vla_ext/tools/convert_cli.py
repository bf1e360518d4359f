"""`lerobot-vla-convert`: a checkpoint of one of our types, ready for `lerobot-train --policy.path`, from a base
checkpoint (LeRobot's pi0 / pi0.5, one of ours, or OpenVLA-7B for the OFT types: `--policy.openvla_path`) and the
training dataset.

    lerobot-vla-convert --policy.type=swol_pi0 --policy.pretrained_path=lerobot/pi0_base \\
        --dataset.repo_id=HuggingFaceVLA/libero --convert_to=outputs/swol_pi0_init
    lerobot-train --policy.path=outputs/swol_pi0_init --dataset.repo_id=HuggingFaceVLA/libero ...

Why: `lerobot-train --policy.type=swol_pi0 --policy.pretrained_path=lerobot/pi0_base` trains from a base
directly (LeRobot 0.7 builds our processors through our types' `make_<type>_pre_post_processors_from_pretrained`,
lerobot_vla_ext.checkpoints); this command writes a checkpoint of our type without training it, to inspect,
evaluate or push an initialization. The command takes lerobot-train's own flags (`--config_path` of a train
config too; `--steps`, `--batch_size`, `--output_dir` ... are read and not used) plus `--convert_to`, and
writes there, all at once (a staging folder renamed into place):
- config.json and model.safetensors: the policy `--policy.*` describes, with every tensor of the base
  checkpoint loaded (strictly) and the tensors new to it initialized as training would;
- policy_preprocessor.json / policy_postprocessor.json (+ their state): our factory's processors for that
  config, with the dataset's statistics (lerobot-train's own choice when it starts a policy afresh;
  lerobot-train replaces them by the same dataset's statistics again when it loads this folder);
- README.md: the model card (`lerobot_vla_ext.cards`), with the base checkpoint as `base_model`.
`--policy.path=<a checkpoint of ours>` with changed `--policy.*` flags rebuilds its processors the same way.

This module is the console script's entry point: `--help` answers from here without importing LeRobot, torch
or the policies; the converter itself is `lerobot_vla_ext.tools.convert`.
"""

from __future__ import annotations

import sys

PROG = "lerobot-vla-convert"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if any(arg in ("-h", "--help") for arg in args):
        print(f"usage: {PROG} [lerobot-train's flags] --convert_to=PATH\n{__doc__}\nThe flags are lerobot-train's: "
              "`lerobot-train --help` lists them all (with the plugin installed, our --policy.type values too); "
              "--convert_to is the folder to write (new; never replaced).")  # fmt: skip
        return 0
    from lerobot_vla_ext.tools.convert import main as convert

    return convert(argv)


if __name__ == "__main__":
    sys.exit(main())
