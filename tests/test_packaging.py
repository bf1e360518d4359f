"""The project is one distribution that LeRobot's own plugin discovery imports, with no extra flag."""

import importlib.metadata
import importlib.util
import subprocess
import sys

PLUGIN = "lerobot_policy_vla_ext"


def test_distribution_name_is_the_plugin_module():
    # LeRobot imports a distribution whose metadata Name starts with `lerobot_policy_` by that very name.
    names = {dist.metadata["Name"] for dist in importlib.metadata.distributions()}
    assert PLUGIN in names
    assert importlib.util.find_spec(PLUGIN) is not None
    assert importlib.util.find_spec("lerobot_vla_ext") is not None


def test_installs_exactly_two_non_generic_top_level_packages():
    top_level = importlib.metadata.distribution(PLUGIN).read_text("top_level.txt").split()
    assert sorted(top_level) == ["lerobot_policy_vla_ext", "lerobot_vla_ext"]  # in particular, no bare `policies`


def test_lerobot_discovery_imports_the_plugin_and_registers_env_type():
    # A fresh interpreter, as in lerobot-train/lerobot-eval: before discovery our env type is unknown,
    # after it the plugin module is imported (without error: LeRobot would only log one) and registered.
    code = f"""
import logging, sys
records = []
class Keep(logging.Handler):
    def emit(self, record): records.append(record)
logging.getLogger().addHandler(Keep()); logging.getLogger().setLevel(logging.INFO)
from lerobot.envs.configs import EnvConfig
assert "vla_ext_metaworld" not in EnvConfig.get_known_choices()
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
failed = [r.getMessage() for r in records if r.levelno >= logging.ERROR]
assert not failed, failed
assert any("Imported third-party plugin: {PLUGIN}" in r.getMessage() for r in records)
assert "{PLUGIN}" in sys.modules
assert "vla_ext_metaworld" in EnvConfig.get_known_choices()
print("ok")
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().endswith("ok")
