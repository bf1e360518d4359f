"""The cue-memory task: the cue is visible only at the start, the goal is invisible afterwards, the expert
always succeeds; dataset maker; MVP through the real CLIs on it."""

import json

import numpy as np
import pytest
from conftest import BIN, MVP_TINY, run_cli

from lerobot_vla_ext.data.memory_cue import MemoryCueMakerConfig, make_memory_cue_dataset
from lerobot_vla_ext.envs.memory_cue import MemoryCueEnv, MemoryCueExpert, VlaExtMemoryCueEnvConfig


def rollout(seed: int, steps: int | None = None):
    env, expert = MemoryCueEnv(image_size=32), MemoryCueExpert()
    observation, info = env.reset(seed=seed)
    frames, states = [observation["pixels"]], [observation["agent_pos"]]
    for _ in range(steps or env.max_episode_steps):
        observation, reward, terminated, truncated, info = env.step(expert.action(env))
        frames.append(observation["pixels"])
        states.append(observation["agent_pos"])
        if terminated or truncated:
            break
    return env, frames, states, info, reward


def test_cue_only_at_the_start_and_the_goal_invisible_until_the_turn():
    goals = {}
    for seed in range(20):
        env, frames, states, info, reward = rollout(seed)
        assert info["is_success"] and reward == 1.0  # the expert always succeeds
        goals.setdefault(info["goal"], (frames, states))
    (left_frames, left_states), (right_frames, right_states) = goals[0], goals[1]
    assert not np.array_equal(left_frames[0], right_frames[0])  # t = 0: the cue differs
    for t in range(3, 6):  # cue gone, still approaching: frames and states identical for both goals
        assert np.array_equal(left_frames[t], right_frames[t]) and np.array_equal(left_states[t], right_states[t])
    assert not np.array_equal(left_states[7], right_states[7])  # after the turn


def test_wrong_target_ends_the_episode_as_a_failure():
    env = MemoryCueEnv()
    env.reset(seed=0)
    wrong = 1 - env.goal
    for _ in range(40):
        direction = np.clip((np.array([[-0.6, 0.6], [0.6, 0.6]])[wrong] - env.position) / 0.12, -1, 1)
        _, reward, terminated, truncated, info = env.step(np.array([*direction, 0, 0], np.float32))
        if terminated or truncated:
            break
    assert terminated and not info["is_success"] and reward == 0.0


def test_maker_writes_the_env_features(tmp_path):
    dataset = make_memory_cue_dataset(MemoryCueMakerConfig(root=tmp_path / "cue", episodes=4))
    assert dataset.meta.total_episodes == 4 and dataset.features["observation.image"]["shape"] == (32, 32, 3)
    env_config = VlaExtMemoryCueEnvConfig()
    assert set(env_config.features_map.values()) >= {"observation.image", "observation.state", "action"}
    with pytest.raises(ValueError, match=r"`approach_steps` \(2\) must be >= `cue_steps` \(3\)"):
        MemoryCueMakerConfig(root=tmp_path / "x", approach_steps=2)


@pytest.mark.slow
def test_mvp_train_then_eval_on_the_memory_task(tmp_path):
    dataset = make_memory_cue_dataset(MemoryCueMakerConfig(root=tmp_path / "cue", episodes=6))
    output = run_cli(
        [str(BIN / "lerobot-train"), *MVP_TINY, "--dataset.repo_id=local/cue", f"--dataset.root={dataset.root}",
         "--steps=3", "--batch_size=4", "--num_workers=0", "--save_freq=3", "--log_freq=1", "--trackio.enable=false",
         f"--output_dir={tmp_path / 'train'}"],
        cwd=tmp_path,
    )  # fmt: skip
    assert "history_steps:" in output
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    steps = json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]
    assert "lerobot_vla_ext_so3_augmentation" in [s["registry_name"] for s in steps]
    run_cli(
        [str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=vla_ext_memory_cue",
         "--eval.n_episodes=2", "--eval.batch_size=2", f"--output_dir={tmp_path / 'eval'}"],
        cwd=tmp_path,
    )  # fmt: skip
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 2
