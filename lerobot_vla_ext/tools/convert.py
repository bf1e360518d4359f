"""The converter behind `lerobot-vla-convert` (usage and what it writes: `lerobot_vla_ext.tools.convert_cli`)."""

import sys
from dataclasses import dataclass
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.train import TrainPipelineConfig

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.cli import local_dataset_root, run_cli
from lerobot_vla_ext.io import check_writable, staged_folder

PROG = "lerobot-vla-convert"


@dataclass
class ConvertConfig(TrainPipelineConfig):
    # Where the ready checkpoint is written (a new folder; an existing one is never replaced).
    convert_to: Path | None = None


def resolve_policy(cfg: ConvertConfig) -> None:
    """`--policy.path` as lerobot-train reads it: the saved config, with the `--policy.*` flags over it."""
    from lerobot.configs import PreTrainedConfig

    path = parser.get_path_arg("policy")
    if path:
        cfg.policy = PreTrainedConfig.from_pretrained(path, cli_overrides=parser.get_cli_overrides("policy") or [])
        cfg.policy.pretrained_path = Path(path)


def base_checkpoint(policy_cfg) -> str | None:
    """What the weights come from: `--policy.pretrained_path`, or for the OFT types OpenVLA's `openvla_path`."""
    base = policy_cfg.pretrained_path or getattr(policy_cfg, "openvla_path", None)
    return str(base) if base else None


def convert(cfg: ConvertConfig) -> Path:
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_vla_ext.cards import run_command, write_card

    resolve_policy(cfg)
    policy_cfg = cfg.policy
    if policy_cfg is None:
        raise ConfigError("Give `--policy.type=<one of ours>` with `--policy.pretrained_path`, or `--policy.path`.")
    if not type(policy_cfg).__module__.startswith("lerobot_policy_vla_ext"):
        raise ConfigError(f"`--policy.type` {policy_cfg.type!r} is not one of lerobot_vla_ext's types; "
                          "LeRobot's own types need no conversion.")  # fmt: skip
    base = base_checkpoint(policy_cfg)
    if not base:
        raise ConfigError("`--policy.pretrained_path` is not set (nor, for the OFT types, `--policy.openvla_path`): "
                          "there is no checkpoint to convert.")  # fmt: skip
    if cfg.convert_to is None:
        raise ConfigError("`--convert_to` is not set: give the folder to write the converted checkpoint to.")
    target = Path(cfg.convert_to).expanduser()
    if target.exists():
        raise FileExistsError(f"`--convert_to` {target} exists; the converter never replaces a folder. "
                              "Choose a new one or move it away.")  # fmt: skip
    check_writable(target, "`--convert_to`")
    root = local_dataset_root(cfg.dataset.root) if cfg.dataset.root else None
    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=root, revision=cfg.dataset.revision)
    policy = make_policy(policy_cfg, ds_meta=meta, rename_map=cfg.rename_map)
    preprocessor, postprocessor = make_pre_post_processors(policy_cfg, dataset_stats=meta.stats)

    with staged_folder(target, PROG, "--convert_to", overwrite=None) as staging:
        policy.save_pretrained(staging)
        preprocessor.save_pretrained(staging)
        postprocessor.save_pretrained(staging)
        write_card(staging, policy_cfg, base_model=base, dataset_repo_id=cfg.dataset.repo_id, command=run_command(),
                   converted=True)  # fmt: skip
    return target


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = [PROG, *argv]
    from lerobot.utils.utils import init_logging

    init_logging()  # lerobot-train's logging (INFO: the tensors new to the checkpoint are listed)
    import lerobot_policy_vla_ext  # noqa: F401  (registers our types before the flags are parsed)

    @parser.wrap()
    def run(cfg: ConvertConfig) -> int:
        target = convert(cfg)
        print(f"Wrote {target}: a `{cfg.policy.type}` checkpoint from {base_checkpoint(cfg.policy)}, with "
              f"{cfg.policy.type}'s processors. Train it with: lerobot-train --policy.path={target} "
              "<your --dataset.* and training flags>")  # fmt: skip
        return 0

    return run_cli(PROG, run)


if __name__ == "__main__":
    sys.exit(main())
