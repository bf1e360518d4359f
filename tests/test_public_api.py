"""What a plain Python script imports: every policy, config and processor factory of ours from the plugin module,
and registration by importing it."""

import subprocess
import sys

import lerobot_policy_vla_ext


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
