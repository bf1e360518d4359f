"""The main job's dataset suites: one `Suite` per dataset kind.

A suite: how its data is made, which lerobot-eval env flags evaluate it, how
many steps and evaluation episodes its runs get, and the rates that estimate its wall time. Adding a dataset
kind is one `Suite` subclass and one entry of `SUITES`; runs (runs.py) name their suite.
"""

from __future__ import annotations

from argparse import Namespace
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Suite:
    """A dataset kind. Rates (seconds, 2-core CPU): per evaluated env step (inference, rendering and video
    included), per evaluation episode reset, per expert episode made; `train_step_s` overrides the runs'."""

    name: str
    title: str
    description: str
    eval_step_s: float
    eval_reset_s: float = 0.0
    expert_episode_s: float = 0.0
    train_step_s: float | None = None

    def maker_options(self, a: Namespace) -> dict:
        """The maker's options, as its record stores them (a dataset is reused only if they match)."""
        raise NotImplementedError

    def describe(self, a: Namespace) -> str:
        """The report's paragraph on how this job made and evaluates the data."""
        return self.description

    def maker_defaults(self) -> dict:
        """Defaults of maker options that older records may lack (a record without one was made with it)."""
        return {}

    def make(self, root: Path, a: Namespace) -> None:
        raise NotImplementedError

    def check_record(self, record: dict, a: Namespace) -> None:
        """Raise ValueError when the made (or reused) data cannot serve this job's evaluation."""

    def env_flags(self, a: Namespace) -> list[str]:
        raise NotImplementedError

    def steps(self, a: Namespace) -> int:
        return a.steps

    def eval_episodes(self, a: Namespace) -> int:
        return a.eval_episodes

    def num_tasks(self, a: Namespace) -> int:
        return 1

    def episode_length(self, a: Namespace) -> int:
        return a.eval_episode_length

    def data_seconds(self, a: Namespace) -> float:
        return 0.0

    def image_size(self, a: Namespace) -> int | None:
        """The square camera size of the data and the evaluation (--image-size), or None where it is fixed."""
        return a.image_size


class MetaworldSuite(Suite):
    def maker_options(self, a):
        return {"tasks": a.tasks, "episodes_per_task": a.episodes_per_task, "image_height": a.image_size,
                "image_width": a.image_size, "seed": a.seed,
                "instructions_per_task": a.instructions_per_task}  # fmt: skip

    def make(self, root, a):
        from lerobot_vla_ext.data.metaworld import MetaworldMakerConfig, make_metaworld_dataset

        make_metaworld_dataset(MetaworldMakerConfig(root=root, **self.maker_options(a)))

    def env_flags(self, a):
        return ["--env.type=vla_ext_metaworld", f"--env.task={a.tasks}", f"--env.observation_height={a.image_size}",
                f"--env.observation_width={a.image_size}", f"--env.episode_length={a.eval_episode_length}"]  # fmt: skip

    def num_tasks(self, a):
        from lerobot_vla_ext.envs.metaworld import resolve_tasks

        return len(resolve_tasks(a.tasks, "--tasks"))

    def data_seconds(self, a):  # ~30 % of the expert's attempts fail
        return self.num_tasks(a) * a.episodes_per_task * self.expert_episode_s * 1.3


LIBERO_FIXED_SCENES = "initial states 49, 48, ..."
LIBERO_DESCRIPTION = (
    "Scripted-expert demonstrations made locally (`lerobot-vla-data libero`, {data}), evaluated with `lerobot-eval "
    "--env.type=vla_ext_libero --env.task=libero_object` on LIBERO's initial states 0, 1, ... (disjoint from the "
    "data's)."
)


class LiberoSuite(Suite):
    def maker_options(self, a):
        return {"task_ids": a.libero_tasks, "episodes_per_task": a.libero_episodes_per_task, "image_size": a.image_size,
                "max_attempts_per_episode": a.libero_attempts_per_episode, "init_states": a.libero_init_states,
                "action_noise": a.libero_action_noise}  # fmt: skip

    def describe(self, a):
        sampled = a.libero_init_states == "sampled"
        scenes = "scenes drawn by LIBERO's placement sampler" if sampled else LIBERO_FIXED_SCENES
        noise = f", noise injection std {a.libero_action_noise:g}" if a.libero_action_noise else ""
        return LIBERO_DESCRIPTION.format(data=scenes + noise)

    def maker_defaults(self):
        from dataclasses import MISSING, fields

        from lerobot_vla_ext.data.libero import LiberoMakerConfig

        return {f.name: f.default for f in fields(LiberoMakerConfig) if f.default is not MISSING}

    def check_record(self, record, a):
        """The evaluation's initial states (0 .. --libero-eval-episodes - 1) must be none the data started from
        (episodes of sampled scenes, init_state None, start from none of LIBERO's fixed states)."""
        starts = [e["init_state"] for e in record["episodes"] if e.get("init_state") is not None]
        shared = sorted({state for state in starts if state < a.libero_eval_episodes})
        if shared:
            lowest = min(starts)
            raise ValueError(
                f"--libero-eval-episodes {a.libero_eval_episodes} evaluates on LIBERO's initial states 0-"
                f"{a.libero_eval_episodes - 1}, but the data's episodes start from {shared} of them. Use at most "
                f"{lowest} evaluation episodes, fewer --libero-episodes-per-task x --libero-attempts-per-episode, "
                "or --libero-init-states=sampled."
            )

    def make(self, root, a):
        from lerobot_vla_ext.data.libero import LiberoMakerConfig, make_libero_dataset

        make_libero_dataset(LiberoMakerConfig(root=root, **self.maker_options(a)))

    def env_flags(self, a):
        return ["--env.type=vla_ext_libero", "--env.task=libero_object", f"--env.task_ids=[{a.libero_tasks}]",
                f"--env.observation_height={a.image_size}", f"--env.observation_width={a.image_size}",
                f"--env.episode_length={a.libero_episode_length}"]  # fmt: skip

    def steps(self, a):
        return a.libero_steps

    def eval_episodes(self, a):
        return a.libero_eval_episodes

    def num_tasks(self, a):
        return len(a.libero_tasks.split(","))

    def episode_length(self, a):
        return a.libero_episode_length

    def data_seconds(self, a):
        return self.num_tasks(a) * a.libero_episodes_per_task * self.expert_episode_s


CUE_IMAGE_SIZE = 32  # the memory-cue env's default resolution, which its evaluation uses


class MemoryCueSuite(Suite):
    def maker_options(self, a):
        return {"episodes": a.cue_episodes, "image_size": CUE_IMAGE_SIZE, "seed": a.seed}

    def make(self, root, a):
        from lerobot_vla_ext.data.memory_cue import MemoryCueMakerConfig, make_memory_cue_dataset

        make_memory_cue_dataset(MemoryCueMakerConfig(root=root, **self.maker_options(a)))

    def env_flags(self, a):
        return ["--env.type=vla_ext_memory_cue", f"--env.observation_height={CUE_IMAGE_SIZE}",
                f"--env.observation_width={CUE_IMAGE_SIZE}"]  # fmt: skip

    def steps(self, a):
        return a.cue_steps

    def episode_length(self, a):
        return 40

    def image_size(self, a):
        return None


SUITES: dict[str, Suite] = {
    suite.name: suite
    for suite in [
        MetaworldSuite(
            "metaworld", "MetaWorld",
            "Scripted-expert demonstrations made locally (`lerobot-vla-data metaworld`), evaluated with "
            "`lerobot-eval --env.type=vla_ext_metaworld` at the dataset's resolution.",
            eval_step_s=0.06, expert_episode_s=2.5,
        ),
        LiberoSuite(
            "libero_object", "LIBERO-Object",
            LIBERO_DESCRIPTION.format(data=LIBERO_FIXED_SCENES),
            eval_step_s=0.14, eval_reset_s=3.0, expert_episode_s=25.0, train_step_s=0.45,  # LIBERO rebuilds its model
        ),
        MemoryCueSuite(
            "memory_cue", "Memory cue task",
            "MVP's memory-dependent task (`lerobot-vla-data memory_cue`, `--env.type=vla_ext_memory_cue`): the goal "
            "is shown for the first steps only, so a Markovian policy can do no better than guessing.",
            eval_step_s=0.01,
        ),
    ]
}  # fmt: skip
