"""What a plain Python script imports: every policy, config and processor factory of ours from the plugin module,
and registration by importing it."""

import argparse
import re
import subprocess
import sys
from pathlib import Path

import lerobot_policy_vla_ext
import pytest


def test_every_name_in_all_is_importable_and_is_what_lerobot_resolves():
    from lerobot.policies.factory import get_policy_class

    for name in lerobot_policy_vla_ext.__all__:
        assert getattr(lerobot_policy_vla_ext, name) is not None, name
    for policy_name, policy_type in lerobot_policy_vla_ext._POLICIES.items():
        assert get_policy_class(policy_type) is getattr(lerobot_policy_vla_ext, policy_name)


def test_a_plain_script_registers_the_types_with_one_import():
    code = (
        "import lerobot_policy_vla_ext\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "from lerobot_policy_vla_ext import GFVLAPolicy, make_gf_vla_pre_post_processors\n"
        "print(PreTrainedConfig.get_choice_class('gf_vla').__name__, GFVLAPolicy.name)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split()[-2:] == ["GFVLAConfig", "gf_vla"]


def test_our_clis_spell_flags_as_lerobot_and_keep_the_hyphenated_aliases():
    from lerobot_vla_ext.cli import LeRobotArgumentParser

    parser = LeRobotArgumentParser(prog="x")
    parser.add_argument("--output-dir", default="a")
    parser.add_argument("--fast-render", action=argparse.BooleanOptionalAction, default=True)
    sub = parser.add_subparsers(dest="command").add_parser("make")
    sub.add_argument("--num-episodes", type=int)
    assert parser.parse_args(["--output_dir", "b"]).output_dir == "b"
    assert parser.parse_args(["--output-dir", "c"]).output_dir == "c"
    assert parser.parse_args(["--no-fast_render"]).fast_render is False
    assert parser.parse_args(["make", "--num_episodes", "3"]).num_episodes == 3
    assert "--output_dir OUTPUT_DIR" in parser.format_usage()
    parser.add_argument("--seed", type=int)
    assert parser.parse_args(["--seed", "1"]).seed == 1
    with pytest.raises(SystemExit):  # no abbreviations, as LeRobot 0.7's CLIs (draccus 0.11)
        parser.parse_args(["--se", "1"])


def test_config_path_gives_the_flags_and_the_command_line_overrides_them(tmp_path, capsys):
    import json

    from lerobot_vla_ext.cli import LeRobotArgumentParser

    parser = LeRobotArgumentParser(prog="x")
    parser.add_argument("--policy.path", dest="policy_path", required=True)
    parser.add_argument("--num-samples", type=int, default=20)
    parser.add_argument("--output", type=Path)
    parser.add_argument("--recompute", action="store_true")
    parser.add_argument("--layers", choices=("all", "last"), default="all")
    parser.add_config_path()
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"policy": {"path": "a/b"}, "num_samples": 5, "output": "o.json",
                                  "recompute": True, "layers": "last"}))  # fmt: skip
    args = parser.parse_args([f"--config_path={config}", "--num-samples", "7"])
    assert (args.policy_path, args.num_samples, args.output, args.recompute, args.layers) == (
        "a/b", 7, Path("o.json"), True, "last")  # fmt: skip
    for bad, message in (({"num_samples": 5.5}, "'num_samples' must be of type int"),
                         ({"nope": 1}, "'nope' is not a flag of x; valid: \\['layers', 'num_samples'"),
                         ({"layers": "first"}, "'layers' is 'first'; choose from \\['all', 'last'\\]"),
                         ({"recompute": "yes"}, "'recompute' must be true or false")):  # fmt: skip
        config.write_text(json.dumps({"policy.path": "a/b", **bad}))
        with pytest.raises(SystemExit):
            parser.parse_args([f"--config_path={config}"])
        assert re.search(message, capsys.readouterr().err)
    with pytest.raises(SystemExit):  # required, and neither the file nor the command line gives it
        parser.parse_args([])
