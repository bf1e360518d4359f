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

from lerobot_vla_ext.checks import ConfigError

EXPECTED = (ConfigError, ValueError, RuntimeError, OSError)  # FileExistsError, PermissionError, ... are OSErrors


class LeRobotArgumentParser(argparse.ArgumentParser):
    """argparse spelled as LeRobot's CLIs spell flags: `--output_dir`, `--num_samples`; each hyphenated spelling
    (`--output-dir`) stays as an alias, so older commands keep working. Subcommand parsers inherit it."""

    def add_argument(self, *names, **kwargs):
        spelled = []
        for name in names:
            if name.startswith("--") and "-" in name[2:]:
                spelled.append("--" + name[2:].replace("-", "_"))
            spelled.append(name)
        return super().add_argument(*dict.fromkeys(spelled), **kwargs)


def checkpoint_comparison_parser(prog: str, doc: str, repo_id: str) -> argparse.ArgumentParser:
    """The flags of our analyses of one or two checkpoints on a dataset (`--policy.path`, `--compare.path`,
    `--dataset.root`, `--dataset.repo_id`), spelled as LeRobot's CLIs spell them."""
    parser = LeRobotArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True, help="a checkpoint folder or repo id")
    parser.add_argument("--compare.path", dest="compare_path", default=None, help="a second checkpoint to compare")
    parser.add_argument("--dataset.root", dest="dataset_root", required=True, help="a local LeRobot dataset")
    parser.add_argument("--dataset.repo_id", dest="repo_id", default=repo_id)
    return parser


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


def checkpoint_path(path: str, flag: str = "--policy.path") -> str:
    """`path` when it is a local checkpoint folder (with config.json) or reads as a hub repo id (owner/name,
    which LeRobot downloads); an error for a local path that does not hold a checkpoint."""
    local = Path(path).expanduser()
    if (local / "config.json").is_file():
        return str(local)
    looks_like_repo = path.count("/") == 1 and not path.startswith((".", "/", "~")) and not local.exists()
    if looks_like_repo:
        return path
    raise FileNotFoundError(f"`{flag}` {path} holds no config.json: give a checkpoint's pretrained_model folder "
                            "or a hub repo id (owner/name).")  # fmt: skip
