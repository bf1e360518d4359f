"""What every `lerobot-vla-*` command shares: expected errors end in one line on stderr and exit code 2.

A traceback is printed only with VLA_EXT_DEBUG=1. Expected errors are bad values (`ConfigError`,
`ValueError`), missing or clashing files, and what the operating system refuses (a full disk, a read-only
folder): `OSError`.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path

from lerobot_vla_ext.checks import ConfigError, hub_errors, hub_failure, local_or_repo_id
from lerobot_vla_ext.io import check_writable

EXPECTED = (ConfigError, ValueError, RuntimeError, OSError)  # FileExistsError, PermissionError, ... are OSErrors


class LeRobotArgumentParser(argparse.ArgumentParser):
    """argparse spelled as LeRobot's CLIs spell flags: `--output_dir`, `--num_samples`; each hyphenated spelling
    (`--output-dir`) stays as an alias, so older commands keep working. No abbreviations (`--output` for
    `--output_dir`), as LeRobot 0.7's own CLIs (draccus 0.11). Subcommand parsers inherit it.

    `add_config_path()` gives the command LeRobot's `--config_path`: a JSON file of its flags, nested as
    LeRobot's configs are ({"policy": {"path": ...}, "output_dir": ...}) or dotted ({"policy.path": ...});
    flags on the command line override the file, and a key that is no flag of the command is an error."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)  # as LeRobot 0.7's draccus 0.11: `--output` is not `--output_dir`
        super().__init__(*args, **kwargs)

    def add_argument(self, *names, **kwargs):
        spelled = []
        for name in names:
            if name.startswith("--") and "-" in name[2:]:
                spelled.append("--" + name[2:].replace("-", "_"))
            spelled.append(name)
        return super().add_argument(*dict.fromkeys(spelled), **kwargs)

    def add_config_path(self) -> None:
        self.add_argument(
            "--config_path", type=Path, default=None,
            help="A JSON file of this command's flags, e.g. {\"policy\": {\"path\": ...}, \"output_dir\": ...}; "
            "flags given on the command line override it.",
        )  # fmt: skip

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        path = _flag_value(args, "--config_path") if "--config_path" in self._option_string_actions else None
        if path is None:
            return super().parse_known_args(args, namespace)
        saved = [(action, action.default, action.required) for action in self._actions]
        try:  # the file's values are defaults of this parse only
            self._defaults_from_config(Path(path))
            return super().parse_known_args(args, namespace)
        finally:
            for action, default, required in saved:
                action.default, action.required = default, required

    def _defaults_from_config(self, path: Path) -> None:
        import json

        try:
            flags = _flatten(json.loads(path.read_text()))
        except (OSError, ValueError) as error:
            self.error(f"--config_path {path}: cannot read it as JSON ({error}).")
        if not isinstance(flags, dict):
            self.error(f"--config_path {path}: expected a JSON object of flags, got {type(flags).__name__}.")
        actions = {name[2:]: a for name, a in self._option_string_actions.items() if name.startswith("--")}
        actions.pop("config_path", None)
        actions.pop("help", None)
        for key, value in flags.items():
            action = actions.get(key) or actions.get(key.replace("-", "_"))
            if action is None:
                valid = sorted(name for name in actions if "-" not in name)
                self.error(f"--config_path {path}: {key!r} is not a flag of {self.prog}; valid: {valid}.")
            switch = isinstance(action, argparse._StoreConstAction | argparse.BooleanOptionalAction)
            if switch and not isinstance(value, bool):
                self.error(f"--config_path {path}: {key!r} must be true or false, got {value!r}.")
            if isinstance(action, argparse._StoreConstAction):  # store_true / store_false
                value = action.const if value else action.default
            elif not switch and value is not None:
                value = self._typed(path, key, action, value)
            if action.choices is not None and value not in action.choices:
                self.error(f"--config_path {path}: {key!r} is {value!r}; choose from {list(action.choices)}.")
            action.default, action.required = value, False  # given by the file

    def _typed(self, path: Path, key: str, action: argparse.Action, value):
        """A JSON value as the flag's type: a string goes through the flag's type as argparse would pass it;
        another value must already be of that type (5 for an int flag, never 5.5)."""
        kind = action.type or str
        if isinstance(value, str):
            try:
                return kind(value)
            except (TypeError, ValueError) as error:
                self.error(f"--config_path {path}: {key!r} is {value!r}, not a valid "
                           f"{getattr(kind, '__name__', kind)} ({error}).")  # fmt: skip
        if isinstance(kind, type) and isinstance(value, kind) and not isinstance(value, bool):
            return value
        name = getattr(kind, "__name__", kind)
        self.error(f"--config_path {path}: {key!r} must be of type {name} (as on the command line, e.g. a string "
                   f"\"a,b\" for a comma list), got {value!r}.")  # fmt: skip


def _flag_value(args: list[str], flag: str) -> str | None:
    """The value of `flag` (`--flag=value` or `--flag value`, also spelled with hyphens) in `args`."""
    spellings = {flag, flag.replace("_", "-")}
    for i, arg in enumerate(args):
        name, _, value = arg.partition("=")
        if name in spellings:
            return value if "=" in arg else (args[i + 1] if i + 1 < len(args) else None)
    return None


def _flatten(tree, prefix: str = ""):
    """{"policy": {"path": p}} -> {"policy.path": p}; a non-dict is returned as is."""
    if not isinstance(tree, dict):
        return tree
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def checkpoint_comparison_parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """The flags of our analyses of one or two checkpoints on a dataset (`--policy.path`, `--compare.path`,
    `--dataset.repo_id`, `--dataset.root`, `--config_path`), spelled as LeRobot's CLIs spell them. A checkpoint
    is a local folder or a hub repo id; the dataset a hub repo id, a local folder, or both (see `open_dataset`)."""
    parser = LeRobotArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True,
                        help="a checkpoint's pretrained_model folder or a hub repo id")  # fmt: skip
    parser.add_argument("--compare.path", dest="compare_path", default=None,
                        help="a second checkpoint (folder or repo id) to compare")  # fmt: skip
    parser.add_argument("--dataset.repo_id", dest="repo_id", default=None,
                        help="the dataset's repo id: without --dataset.root, LeRobot reads $HF_LEROBOT_HOME/<repo_id> "
                        "or downloads it from the hub")  # fmt: skip
    parser.add_argument("--dataset.root", dest="dataset_root", default=None, help="a local LeRobot dataset folder")
    parser.add_config_path()
    return parser


def add_json_output(parser: argparse.ArgumentParser, what: str) -> None:
    """`--output FILE`: where an analysis writes `what` as JSON (checked by `check_json_output`)."""
    parser.add_argument("--output", type=Path, default=None, help=f"write {what} as JSON here")


def check_json_output(path: Path | None) -> None:
    """An `--output` that is a folder, or in a folder this user cannot write, is refused before any work."""
    if path is not None and path.is_dir():
        raise IsADirectoryError(f"`--output` {path} is a folder; give a file path for the JSON.")
    if path is not None:
        check_writable(path, "`--output`")


def run_cli(prog: str, body: Callable[[], int]) -> int:
    """`body()`'s exit code; an expected error becomes `<prog>: error: <message>` and exit code 2."""
    try:
        return body()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except EXPECTED as error:
        if os.environ.get("VLA_EXT_DEBUG"):
            raise
        message = " ".join(str(error).split()) or type(error).__name__
        print(f"{prog}: error: {message}  (VLA_EXT_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 2


def install_one_line_errors() -> None:
    """Under LeRobot's own console scripts (lerobot-train, lerobot-eval, ...; the plugin is imported there),
    an uncaught `ConfigError` of ours, the errors naming a flag, a value and what is valid, prints as the one
    line `<script>: error: <message>` instead of a traceback that buries it. Every other exception keeps
    LeRobot's traceback; VLA_EXT_DEBUG=1 keeps it for ours too. Python sessions are left alone."""
    script = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else ""
    if not script.startswith("lerobot-") or getattr(sys.excepthook, "vla_ext", False):
        return
    previous = sys.excepthook

    def hook(kind, error, traceback):
        message = None if os.environ.get("VLA_EXT_DEBUG") else one_line(error)
        if message is None:
            previous(kind, error, traceback)
        else:
            _close_progress_bars()
            print(f"{script}: error: {message}  (VLA_EXT_DEBUG=1 shows the traceback)", file=sys.stderr)

    hook.vla_ext = True
    sys.excepthook = hook


def _close_progress_bars() -> None:
    """Close the tqdm bars an exception left open (lerobot-eval's rollout bars), so that their last redraw, which
    would come at exit, after the error, comes before it: the error stays the last line."""
    tqdm = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ())):
        bar.close()


def one_line(error: BaseException) -> str | None:
    """The one-line message `install_one_line_errors` prints for `error`, or None (keep the traceback): our
    ConfigErrors, and a `--config_path` file that is not valid JSON (LeRobot's parser raises the bare
    JSONDecodeError, which names neither the file nor the flag)."""
    import json

    if isinstance(error, ConfigError):
        return " ".join(str(error).split())
    if isinstance(error, json.JSONDecodeError):
        for path in [arg.split("=", 1)[1] for arg in sys.argv[1:] if arg.startswith("--config_path=")]:
            try:
                if Path(path).read_text() == error.doc:
                    where = f"line {error.lineno}, column {error.colno}: {error.msg}"
                    return f"--config_path {path}: not valid JSON ({where})."
            except OSError:
                continue
    return None


def local_dataset_root(root: str | Path, flag: str = "--dataset.root") -> Path:
    """`root` when it holds a LeRobot dataset whose metadata reads; otherwise an error naming what is wrong.
    LeRobot falls back to the hub for a local folder it cannot read (and reports OfflineModeIsEnabled);
    ours never does."""
    import json

    path = Path(root).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"`{flag}` {path} is not a folder (no dataset there; nothing is fetched from the hub).")
    for name, required in (("info.json", True), ("stats.json", False)):
        file = path / "meta" / name
        if not file.is_file():
            if required:
                raise FileNotFoundError(f"`{flag}` {path} is not a LeRobot dataset: meta/info.json is missing.")
            continue
        try:
            json.loads(file.read_text())
        except (ValueError, UnicodeDecodeError) as error:
            raise ValueError(f"`{flag}` {path}: meta/{name} is not valid JSON ({error}).") from None
    return path


def check_checkpoint_flag(path: str, flag: str = "--policy.path") -> bool:
    """Without reading the hub: True for a local checkpoint folder (with config.json), False for what reads as a
    hub repo id (owner/name); an error naming `flag` for a local path that holds no checkpoint."""
    local = local_or_repo_id(path, flag)
    if isinstance(local, str):
        return False
    if (local / "config.json").is_file():
        return True
    raise FileNotFoundError(f"`{flag}` {path} holds no config.json: give a checkpoint's pretrained_model folder or "
                            "a hub repo id (owner/name).")  # fmt: skip


def resolve_checkpoint(path: str, flag: str = "--policy.path", revision: str | None = None) -> Path:
    """The local folder of a checkpoint given as a folder (with config.json) or as a hub repo id (owner/name, at
    `revision`, downloaded into the hub cache, or read from it when HF_HUB_OFFLINE=1); an error naming `flag`
    otherwise."""
    if check_checkpoint_flag(path, flag):
        return Path(path).expanduser()
    from huggingface_hub import snapshot_download

    try:
        folder = Path(snapshot_download(path, repo_type="model", revision=revision))
    except hub_errors() as error:
        raise hub_failure(flag, path, error) from None
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(f"`{flag}` {path}: the hub repo holds no config.json, so it is not a checkpoint.")
    return folder


def check_dataset_flags(repo_id: str | None, root: str | Path | None) -> Path | None:
    """What `open_dataset` checks before reading anything: one of the flags given, a local root readable (it is
    returned, checked). CLIs call it first, so a wrong local path is reported before any hub download."""
    if root is None and repo_id is None:
        raise ValueError("Give `--dataset.repo_id` (a hub dataset) or `--dataset.root` (a local folder), or both.")
    return None if root is None else local_dataset_root(root)


def resolve_comparison(args) -> dict[str, Path]:
    """The checkpoints of a `checkpoint_comparison_parser` command, {"policy": folder, "compare": folder}
    ("compare" only when given), each a local folder or a hub repo's cached snapshot. Local problems (a path
    without a checkpoint, a dataset flag) are reported before any download is tried."""
    given = {"policy": ("--policy.path", args.policy_path), "compare": ("--compare.path", args.compare_path)}
    given = {role: flag_and_path for role, flag_and_path in given.items() if flag_and_path[1]}
    for flag, path in given.values():
        check_checkpoint_flag(path, flag)
    check_dataset_flags(args.repo_id, args.dataset_root)
    return {role: resolve_checkpoint(path, flag) for role, (flag, path) in given.items()}


def open_dataset(repo_id: str | None, root: str | Path | None, policy_config=None, keys: tuple[str, ...] | None = None):
    """The LeRobotDataset of `--dataset.repo_id` / `--dataset.root` as LeRobot's CLIs take them: a local folder
    is checked first (`local_dataset_root`, so a broken one is never fetched from the hub in its place);
    without a root, LeRobot reads $HF_LEROBOT_HOME/<repo_id> or downloads the repo. With `policy_config`, the
    frames carry the policy's delta timestamps (history, future frames; `keys`: only those features').
    `dataset.root` is the folder it was read from."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    root = check_dataset_flags(repo_id, root)
    if root is not None:
        repo_id = repo_id or f"local/{root.name}"
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    deltas = None if policy_config is None else resolve_delta_timestamps(policy_config, meta)
    if deltas is not None and keys is not None:
        deltas = {key: value for key, value in deltas.items() if key in keys} or None
    return LeRobotDataset(repo_id, root=meta.root, delta_timestamps=deltas)
