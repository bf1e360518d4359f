"""Validation shared by every config of ours: each error names the flag as a user types it, the value and
what is valid, and reaches the user under `lerobot-train` / `lerobot-eval`.

`ConfigError` is deliberately not a ValueError: draccus (LeRobot's CLI parser) catches ValueError and TypeError
raised while it builds a config and reports only "Couldn't instantiate class X using the given arguments",
dropping the message; the text of any other exception is what `lerobot-train` prints.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from numbers import Integral, Real
from pathlib import Path


class ConfigError(Exception):
    """A bad value of a config field (flag, value and what is valid in the message)."""


def check_choice(flag: str, value, valid: Iterable) -> None:
    """Raise unless `value` is one of `valid`."""
    valid = list(valid)
    if value not in valid:
        raise ConfigError(f"`{flag}` must be one of {sorted(valid, key=str)}. Got {value!r}.")


def check_number(
    flag: str,
    value,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
) -> None:
    """Raise unless `value` is a finite number (an int when `integer`) in the range [low, high] (an open end
    where `low_open` / `high_open`; None: unbounded). NaN and infinities are refused: NaN passes every `<` test."""
    kind = "an integer" if integer else "a finite number"
    if isinstance(value, bool) or not isinstance(value, Integral if integer else Real) or not math.isfinite(value):
        raise ConfigError(f"`{flag}` must be {kind}{_range(low, high, low_open, high_open)}. Got {value!r}.")
    if (low is not None and (value < low or (low_open and value == low))) or (
        high is not None and (value > high or (high_open and value == high))
    ):
        raise ConfigError(f"`{flag}` must be {kind}{_range(low, high, low_open, high_open)}. Got {value!r}.")


def _range(low, high, low_open: bool, high_open: bool) -> str:
    if low is not None and high is not None:
        return f" in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
    if low is not None:
        return f" {'>' if low_open else '>='} {low}"
    if high is not None:
        return f" {'<' if high_open else '<='} {high}"
    return ""


DISTRIBUTION = "lerobot_policy_vla_ext"


def require_extra(import_name: str, extra: str, feature: str) -> None:
    """An ImportError naming our extra when `import_name` (a dependency of one extra) is not installed."""
    import importlib.util

    try:
        found = importlib.util.find_spec(import_name) is not None
    except (ImportError, ValueError):  # a broken or blocked install
        found = False
    if not found:
        raise ImportError(f"{feature} needs `{import_name}`, which is not installed: {install_command(extra)} "
                          f"(or the extra 'all').")  # fmt: skip


def install_command(extra: str) -> str:
    """A pip command that installs our `extra` from where this copy came from (the package is not on PyPI yet):
    the checkout of an editable install, or the wheel it was installed from; else the generic form."""
    import json
    from importlib import metadata

    url = ""  # every copy on the path (a checkout's own egg-info has no install record)
    for distribution in metadata.distributions(name=DISTRIBUTION):
        try:
            url = url or json.loads(distribution.read_text("direct_url.json") or "{}").get("url", "")
        except ValueError:
            continue
    if url.startswith("file://"):
        source = url.removeprefix("file://")
        editable = "" if source.endswith(".whl") else "-e "
        return f"pip install {editable}'{source}[{extra}]'"
    return f"pip install '<{DISTRIBUTION} checkout or wheel>[{extra}]' ({DISTRIBUTION}[{extra}] once on PyPI)"


def check_training_dataset(config, dataset_meta) -> None:
    """What a policy checks of the dataset lerobot-train gives it (`dataset_meta`, None at evaluation) before any
    work: the chunk fits its episodes, and its statistics are finite."""
    check_chunk_fits_episodes(config, dataset_meta)
    check_finite_stats(dataset_meta)


def check_finite_stats(dataset_meta) -> None:
    """Refuse a dataset whose statistics hold NaN or inf (LeRobot computes them from the data, so the data does):
    the normalizer would turn every batch into NaN and training would save a checkpoint of NaN weights."""
    import numpy as np

    for feature, stats in (getattr(dataset_meta, "stats", None) or {}).items():
        for name, value in (stats or {}).items():
            array = np.asarray(value.cpu() if hasattr(value, "cpu") else value, dtype=float)
            if array.size and not np.isfinite(array).all():
                raise ConfigError(
                    f"The dataset's statistics of `{feature}` hold non-finite values ({name}: {array.tolist()}): its "
                    f"`{feature}` data has NaN or inf; fix those frames (or leave the episodes out) and recompute."
                )


def check_chunk_fits_episodes(config, dataset_meta) -> None:
    """Refuse a `chunk_size` longer than every episode of the training dataset: every target chunk would run
    past its episode's end, so most of each target is padding (LeRobot's `action_is_pad`)."""
    chunk = getattr(config, "chunk_size", None)
    if dataset_meta is None or not chunk or getattr(dataset_meta, "episodes", None) is None:
        return
    longest = max(int(length) for length in dataset_meta.episodes["length"])
    if chunk > longest:
        raise ConfigError(
            f"--policy.chunk_size={chunk} is longer than every episode of the dataset (the longest has {longest} "
            f"frames): each target chunk would be mostly padding; use a chunk_size of at most {longest}."
        )


def is_path_like(name: str | Path) -> bool:
    """Whether `name` reads as a local path, never a hub repo id: it starts with `.`, `/` or `~`, holds a
    backslash or more than one `/`, or its first part is a folder here (`outputs/model` while ./outputs exists).
    A hub repo id is `owner/name` (or a bare legacy name) whose owner is no local folder."""
    text = str(name)  # LeRobot's `pretrained_path` is a Path even for a repo id: the text decides
    if text.startswith((".", "/", "~")) or "\\" in text or text.count("/") > 1:
        return True
    return "/" in text and Path(text.split("/", 1)[0]).expanduser().is_dir()


def local_or_repo_id(name: str | Path, flag: str) -> Path | str:
    """`name` as a local Path when it exists, else as a hub repo id; a path-like name (`is_path_like`) that does
    not exist raises ConfigError "no such folder" before any hub lookup: a typo such as `outputs/model` is never
    downloaded from the hub."""
    path = Path(name).expanduser()
    if path.exists():
        return path
    if is_path_like(name):
        owner = str(name).split("/", 1)[0]
        hint = f"; for the hub repo, run from a folder without ./{owner}" if str(name).count("/") == 1 else ""
        raise ConfigError(f"`{flag}` {name}: no such folder here (a path is never looked up on the hub; a hub repo "
                          f"id reads owner/name, with no local folder named owner{hint}).")  # fmt: skip
    return str(name)


def hub_errors() -> tuple[type[BaseException], ...]:
    """What reading a hub repo raises when it is offline, unreachable or missing (httpx's connection errors
    included: huggingface_hub lets them through)."""
    import httpx
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError, OfflineModeIsEnabled

    return (LocalEntryNotFoundError, HfHubHTTPError, OfflineModeIsEnabled, httpx.TransportError)


@contextmanager
def reading_from_hub(name: str, flag: str) -> Iterator[None]:
    """Around a transformers `from_pretrained(name)` of a backbone, tokenizer or config: a path-like name that
    does not exist is "no such folder" before any lookup, and a hub repo that cannot be read (offline,
    unreachable, missing; transformers says so with an OSError) is one ConfigError naming `flag`."""
    local = local_or_repo_id(name, flag)
    try:
        yield
    except hub_errors() as error:
        raise hub_failure(flag, str(name), error) from None
    except OSError as error:
        if isinstance(local, Path):
            raise ConfigError(f"`{flag}` {name}: {' '.join(str(error).split())[:300]}") from None
        raise hub_failure(flag, str(name), error) from None


def hub_failure(flag: str, name: str, error: BaseException) -> ConfigError:
    """The one-line error for a hub repo (`name`, given with `flag`) that could not be read: offline (HF_HUB_OFFLINE
    or no connection) or missing."""
    from huggingface_hub import constants

    cause = type(error).__name__
    if constants.HF_HUB_OFFLINE:
        why = "the hub is off (HF_HUB_OFFLINE=1) and it is not in the hub cache"
    elif "Connect" in cause or "Timeout" in cause or "Offline" in cause:
        why = f"the hub cannot be reached ({cause}): offline? Give a local folder, or retry online"
    else:
        why = f"{cause}: {' '.join(str(error).split())[:200]}"
    return ConfigError(f"`{flag}` {name}: not a local folder, and the hub repo could not be read ({why}).")


def check_finite_loss(policy, loss_dict: dict, count: bool = True) -> None:
    """Stop training at the first non-finite loss (`loss_dict["loss"]`, the float the policy logs), naming the
    training batch of this process: the optimizer step would write NaN into every weight, and lerobot-train
    would save it. Counts the policy's training batches (`_training_batches`; `count=False` for a second check
    of the same batch, e.g. SWOL's total after its base's loss)."""
    import math

    if not policy.training:
        return
    if count:
        policy._training_batches = getattr(policy, "_training_batches", 0) + 1
    value = loss_dict.get("loss")
    value = float(value.detach()) if hasattr(value, "detach") and value.numel() == 1 else value
    if isinstance(value, float) and not math.isfinite(value):
        terms = ", ".join(f"{k} {v}" for k, v in loss_dict.items() if isinstance(v, float) and k != "loss")
        raise FloatingPointError(
            f"`{policy.name}`: the training loss is {value} at training batch {policy._training_batches} of this "
            f"run ({terms or 'no other terms'}); stopped before the optimizer step, so no weight became {value}. "
            "Check the data (NaN or inf), the learning rate and the precision."
        )
