"""Which processors `lerobot-train` will run when a policy of ours starts from a checkpoint.

LeRobot 0.6.1's `lerobot-train` loads the pre/post-processors of `--policy.pretrained_path` (its
`policy_preprocessor.json`) and never calls our `make_<type>_pre_post_processors` then. When that checkpoint
is of another type (a `pi0` one under `--policy.type=swol_pi0`) or was made with other processor settings,
what runs is not what our config asks for: no SWOL future-frame split (the first step raises), pi0.5's state
prompt under `gf_vla`'s `discrete_state_input=false`. LeRobot gives no hook there, so our policies check at
the one point they are called (`from_pretrained` with the dataset's metadata, i.e. training) and refuse with
the `lerobot-vla-convert` command that writes a ready checkpoint of our type (weights of the base, our
processors with the dataset's statistics).
"""

from __future__ import annotations

import contextlib
import json
import shlex
from collections.abc import Iterator
from contextvars import ContextVar
from pathlib import Path
from typing import Any

from lerobot_vla_ext.checks import ConfigError

CONFIG_NAME = "config.json"  # LeRobot's `CONFIG_NAME` (pinned in tests/test_lerobot_surface.py)
_CHECKING: ContextVar[bool] = ContextVar("vla_ext_checkpoint_check", default=True)


@contextlib.contextmanager
def converting() -> Iterator[None]:
    """Within: no check (`lerobot-vla-convert` builds our processors itself)."""
    token = _CHECKING.set(False)
    try:
        yield
    finally:
        _CHECKING.reset(token)


def checkpoint_config(path: str | Path, revision: str | None = None) -> dict[str, Any] | None:
    """The checkpoint's `config.json` as saved (a local folder, or a hub repo when reachable); None if absent."""
    local = Path(path)
    if local.is_dir():
        file = local / CONFIG_NAME
        return json.loads(file.read_text()) if file.is_file() else None
    try:
        from huggingface_hub import hf_hub_download

        return json.loads(Path(hf_hub_download(str(path), CONFIG_NAME, revision=revision)).read_text())
    except Exception:  # offline or absent: LeRobot's own loading reports it next, in its words
        return None


def keep_saved_backbone_configs(config, path: str | Path, revision: str | None = None) -> None:
    """A config of the user's (e.g. a paper config) given with a checkpoint of `mvp` / `vla_ext_oft` takes the
    checkpoint's saved backbone configs, so the backbones build without the hub (MVPConfig.backbone_configs)."""
    saved = (checkpoint_config(path, revision) or {}).get("backbone_configs")
    config.backbone_configs = {**(saved or {}), **config.backbone_configs}


def convert_command(config, pretrained_path: str | Path) -> str:
    """The command that writes a `config.type` checkpoint from `pretrained_path` (flags as in lerobot-train)."""
    target = f"outputs/{Path(str(pretrained_path)).name or 'base'}_{config.type}"
    return " ".join(
        [
            "lerobot-vla-convert",
            f"--policy.type={config.type}",
            f"--policy.pretrained_path={shlex.quote(str(pretrained_path))}",
            "<the --policy.* and --dataset.* flags of your lerobot-train command>",
            f"--convert_to={target}",
        ]
    )


def check_start_checkpoint(config, pretrained_path: str | Path, revision: str | None = None) -> None:
    """Refuse a `pretrained_path` whose saved processors are not the ones `config` asks for (module docstring).

    Same type: the fields in `config.processor_fields` must equal the checkpoint's. Another type: always
    refused (its processors come from another factory). A checkpoint whose config cannot be read is left to
    LeRobot's loading, which fails on it with its own message.
    """
    if not _CHECKING.get():
        return
    saved = checkpoint_config(pretrained_path, revision)
    if saved is None:
        return
    then = f"then train with `lerobot-train --policy.path=<that folder> ...` (it holds {config.type}'s processors)."
    saved_type = saved.get("type")
    if saved_type != config.type:
        raise ConfigError(
            f"`--policy.pretrained_path={pretrained_path}` is a `{saved_type}` checkpoint: lerobot-train would run "
            f"its processors (policy_preprocessor.json, {saved_type}'s), not {config.type}'s. Write a "
            f"{config.type} checkpoint from it first: {convert_command(config, pretrained_path)}; {then}"
        )
    changed = {
        name: (saved[name], _jsonable(getattr(config, name)))
        for name in type(config).processor_fields
        if name in saved and saved[name] != _jsonable(getattr(config, name))
    }
    if changed:
        listed = ", ".join(f"`{name}` {old!r} -> {new!r}" for name, (old, new) in sorted(changed.items()))
        raise ConfigError(
            f"`--policy.pretrained_path={pretrained_path}` was saved with other processor settings ({listed}): "
            f"lerobot-train would run its saved processors, built for the old values. Write a checkpoint with the "
            f"new ones first: {convert_command(config, pretrained_path)}; {then}"
        )


def _jsonable(value):
    """A config value as `config.json` holds it (tuples are lists there)."""
    return json.loads(json.dumps(value, default=str))
