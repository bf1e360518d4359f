"""Which processors run when a policy of ours starts from, or is evaluated from, a checkpoint.

LeRobot 0.7 asks the type's processor module first (`make_<type>_pre_post_processors_from_pretrained`, called by
`make_pre_post_processors(config, pretrained_path=...)` in lerobot-train, lerobot-eval and user code) and loads
the checkpoint's saved `policy_preprocessor.json` / `policy_postprocessor.json` when that returns None. Our
types' hooks (`pretrained_processors`) return None when the checkpoint's processors are ours for this config
(same type, same `processor_fields`: evaluation, `--resume`, same-type fine-tuning), and otherwise build our
factory's processors for the config: a base checkpoint of another type (a `pi05` one under
`--policy.type=gf_vla`, `pi0` under `swol_pi0`) or ours with changed processor settings. They are built with
the dataset's statistics when the caller passes them (lerobot-train does), else with the statistics the
checkpoint's normalizer saved, and then go through LeRobot's own loading (`load_pretrained_policy_processors`)
with the caller's overrides (device, rename map, the normalizer's features and stats), so they arrive exactly
as a checkpoint of our type would load.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from lerobot_vla_ext.checks import ConfigError, local_or_repo_id, reading_from_hub

CONFIG_NAME = "config.json"  # LeRobot's `CONFIG_NAME` (pinned in tests/test_lerobot_surface.py)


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


@contextmanager
def reading_checkpoint(name: str | Path, flag: str = "--policy.pretrained_path") -> Iterator[None]:
    """Around a policy class's `from_pretrained(name)`: what goes wrong becomes one ConfigError naming `flag` or
    the file, before or instead of a traceback. A path-like `name` that does not exist is "no such folder"
    before any hub lookup (`local_or_repo_id`); a hub repo that cannot be read says whether the hub is off or
    unreachable; a truncated or corrupt model.safetensors is named as such."""
    from safetensors import SafetensorError

    local = local_or_repo_id(name, flag)
    if isinstance(local, Path):
        check_weights_unchanged(local)
    try:
        with reading_from_hub(str(name), flag):  # the path and hub errors, as for a backbone
            yield
    except SafetensorError as error:
        where = local / "model.safetensors" if isinstance(local, Path) else f"model.safetensors of {name}"
        raise ConfigError(f"{where} is not a readable safetensors file ({error}): the checkpoint is truncated or "
                          "corrupt; copy or download it again.") from None  # fmt: skip


def check_weights_unchanged(folder: Path) -> None:
    """Raise ConfigError when `folder`'s model.safetensors is not the file our card there recorded (its
    `model_sha256`): edited or damaged since it was written. Checkpoints without that record are not checked."""
    from lerobot_vla_ext.cards import recorded_model_sha256
    from lerobot_vla_ext.io import sha256_file

    weights = folder / "model.safetensors"
    recorded = recorded_model_sha256(folder) if weights.is_file() else None
    if recorded and sha256_file(weights) != recorded:
        raise ConfigError(f"{weights} was edited since it was written: its sha256 is not the one its README.md "
                          f"recorded ({recorded[:12]}...). Copy the checkpoint again.")  # fmt: skip


def keep_saved_backbone_configs(config, path: str | Path, revision: str | None = None) -> None:
    """A config of the user's (e.g. a paper config) given with a checkpoint of `mvp` / `vla_ext_oft` takes the
    checkpoint's saved backbone configs, so the backbones build without the hub (MVPConfig.backbone_configs)."""
    saved = (checkpoint_config(path, revision) or {}).get("backbone_configs")
    config.backbone_configs = {**(saved or {}), **config.backbone_configs}


def processors_are_ours(config, saved: dict[str, Any]) -> bool:
    """Whether a checkpoint saved with config.json `saved` holds the processors `config` asks for: same type, and
    every field in `config.processor_fields` as saved."""
    if saved.get("type") != config.type:
        return False
    fields = [name for name in type(config).processor_fields if name in saved]
    return all(saved[name] == _jsonable(getattr(config, name)) for name in fields)


def saved_normalizer_stats(
    path: str | Path, revision: str | None, config_filename: str
) -> dict[str, dict[str, Any]] | None:
    """The statistics the checkpoint's normalizer step saved (LeRobot's `NormalizerProcessorStep.state_dict`:
    flat `<feature>.<stat>` keys in the step's `state_file`), as a `dataset_stats` dict; None if it has none."""
    from safetensors.torch import load_file

    def fetch(name: str) -> Path | None:
        local = Path(path)
        if local.is_dir():
            return local / name if (local / name).is_file() else None
        try:
            from huggingface_hub import hf_hub_download

            return Path(hf_hub_download(str(path), name, revision=revision))
        except Exception:
            return None

    pipeline = fetch(config_filename)
    if pipeline is None:
        return None
    steps = json.loads(pipeline.read_text()).get("steps", [])
    files = [step.get("state_file") for step in steps if step.get("registry_name") == "normalizer_processor"]
    state = fetch(files[0]) if files and files[0] else None
    if state is None:
        return None
    stats: dict[str, dict[str, Any]] = {}
    for key, tensor in load_file(str(state)).items():
        feature, stat = key.rsplit(".", 1)
        stats.setdefault(feature, {})[stat] = tensor
    return stats


def pretrained_processors(
    make_processors,
    config,
    pretrained_path: str | Path,
    *,
    revision: str | None = None,
    dataset_stats: dict | None = None,
    preprocessor_overrides: dict[str, Any] | None = None,
    postprocessor_overrides: dict[str, Any] | None = None,
    preprocessor_config_filename: str = "policy_preprocessor.json",
    postprocessor_config_filename: str = "policy_postprocessor.json",
    **_: Any,
):
    """Our types' `make_<type>_pre_post_processors_from_pretrained` (module docstring), `make_processors` being
    the type's `make_<type>_pre_post_processors`. None: LeRobot loads the checkpoint's own processors.

    The pipelines are built, saved to a temporary folder and loaded from it with LeRobot's loader, so its
    overrides apply as to any saved pipeline; files saved with a step (the FAST tokenizer's copy) are read
    before that folder goes (`load_artifacts`)."""
    import tempfile

    from lerobot.processor.factory import load_pretrained_policy_processors

    saved = checkpoint_config(pretrained_path, revision)
    if saved is None or processors_are_ours(config, saved):
        return None
    stats = dataset_stats
    if stats is None:
        stats = saved_normalizer_stats(pretrained_path, revision, preprocessor_config_filename)
    if stats is None:
        raise ConfigError(
            f"`--policy.pretrained_path={pretrained_path}` is a `{saved.get('type')}` checkpoint whose processors "
            f"are not {config.type}'s, and neither the caller nor its {preprocessor_config_filename} gives the "
            "normalization statistics to build them with: pass the dataset's (`dataset_stats`)."
        )
    preprocessor, postprocessor = make_processors(config, dataset_stats=stats)
    with tempfile.TemporaryDirectory(prefix="vla_ext_processors_") as folder:
        preprocessor.save_pretrained(folder)
        postprocessor.save_pretrained(folder)
        pipelines = load_pretrained_policy_processors(
            folder,
            preprocessor_overrides=preprocessor_overrides,
            postprocessor_overrides=postprocessor_overrides,
        )
        for step in (step for pipeline in pipelines for step in pipeline.steps):
            if hasattr(step, "load_artifacts"):  # a step that reads its saved files lazily reads them now
                step.load_artifacts()
        return pipelines


def _jsonable(value):
    """A config value as `config.json` holds it (tuples are lists there)."""
    return json.loads(json.dumps(value, default=str))


def from_pretrained_hook(make_processors):
    """`make_<type>_pre_post_processors_from_pretrained` for the type whose factory is `make_processors`: what
    LeRobot 0.7's `make_pre_post_processors(config, pretrained_path=...)` calls first (`pretrained_processors`)."""

    def hook(config, pretrained_path, **kwargs):
        return pretrained_processors(make_processors, config, pretrained_path, **kwargs)

    hook.__name__ = hook.__qualname__ = f"{make_processors.__name__}_from_pretrained"
    hook.__module__ = make_processors.__module__
    hook.__doc__ = (
        f"LeRobot 0.7's processor hook for checkpoints, built on `{make_processors.__name__}` "
        "(lerobot_vla_ext.checkpoints.pretrained_processors)."
    )
    return hook
