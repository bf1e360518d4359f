"""LeRobot's LIBERO env under our env type ``--env.type=vla_ext_libero``.

Everything of LeRobot's ``--env.type=libero`` works unchanged: it is a subclass, and without the options below
the envs are LeRobot's own (its `libero` simulator integration, which LeRobot 0.7's `make_env` builds from
`sim_settings()`). The type adds our robustness flags and ``--env.init_state_offset``:

    --env.perturbation.kind=cosine|sine|cosine_sine   images of both cameras and the 8-D state
    --env.action_rotation.mode=z|xyz|uniform          the env executes R_test^T a on [dx, dy, dz, rotvec, gripper]
    --env.init_state_offset=K                         episode k starts from LIBERO's initial state K + k, not k

LeRobot 0.7's LIBERO integration builds its sub-envs with no hook for wrappers, so with any of them the same
LeRobot env runs through its `gym` integration, wrapped (`lerobot_vla_ext.envs.libero_gym`). That integration is
one gym suite of one task, so these options take one suite and one task per lerobot-eval
(`--env.task_ids=[k]`), and the episode's reset seed picks the initial state: state K + s for seed s, which is
LeRobot's order K + k under lerobot-eval's default `--seed=1000` (a multiple of LIBERO's 50 states).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.envs.configs import EnvConfig, LiberoEnvConfig

from lerobot_vla_ext.checks import ConfigError, check_number
from lerobot_vla_ext.envs.common import RobustnessFields

ENV_TYPE = "vla_ext_libero"
INIT_STATES_PER_TASK = 50  # LIBERO's fixed initial states of each task (its benchmark's init files)


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class VlaExtLiberoEnvConfig(RobustnessFields, LiberoEnvConfig):
    """LeRobot's `LiberoEnvConfig` plus `perturbation`, `action_rotation` (both off by default) and
    `init_state_offset` (see the module docstring for what LeRobot 0.7 supports of them)."""

    init_state_offset: int = field(
        default=0,
        metadata={
            "help": "The first of LIBERO's fixed initial states the episodes start from: episode k of a task starts "
            f"from state init_state_offset + k (LeRobot's own order, 0, 1, 2, ... at 0; states are taken modulo the "
            f"task's {INIT_STATES_PER_TASK}). For evaluating on the states a dataset was made from (lerobot-vla-data "
            "libero takes 49, 48, ...), e.g. 40 with 10 episodes for states 40-49. Needs one task "
            "(`--env.task_ids=[k]`) and lerobot-eval's `--seed` a multiple of 50 (its default 1000 is): the episode's "
            "reset seed s picks state init_state_offset + s."
        },
    )

    def __post_init__(self):
        super().__post_init__()
        check_number("--env.init_state_offset", self.init_state_offset, 0, INIT_STATES_PER_TASK - 1, integer=True)

    @property
    def wrapped(self) -> bool:
        """Whether an option needs our wrappers, and so LeRobot's gym integration (module docstring)."""
        return self.perturbation.active or self.action_rotation.active or self.init_state_offset != 0

    def sim_settings(self) -> dict[str, Any]:
        """LeRobot's LIBERO integration; with a robustness option or an offset, the same env through its gym
        integration, wrapped, for one suite and one task."""
        check_suites(self.task, self.task_ids)
        settings = super().sim_settings() | {"type": "libero"}  # LeRobot's integration (its `type` would be ours)
        if not self.wrapped:
            return settings
        suites = [name.strip() for name in str(self.task).split(",") if name.strip()]
        options = [flag for flag, on in (("--env.perturbation.kind", self.perturbation.active),
                                         ("--env.action_rotation.mode", self.action_rotation.active),
                                         ("--env.init_state_offset", self.init_state_offset != 0)) if on]  # fmt: skip
        if len(suites) != 1 or len(self.task_ids or ()) != 1:
            raise ConfigError(
                f"`--env.task`={self.task!r} `--env.task_ids`={self.task_ids}: with {', '.join(options)}, "
                f"`--env.type={ENV_TYPE}` runs one suite and one task per lerobot-eval (LeRobot 0.7 runs a wrapped "
                "env as one gym suite): give one suite and e.g. `--env.task_ids=[0]`, one lerobot-eval per task."
            )
        from lerobot.sim.config import SimConfig, SimSettings
        from libero.libero import benchmark

        from lerobot_vla_ext.envs.common import gym_sim_settings

        (task_id,) = self.task_ids
        lerobots = SimConfig.resolve(SimSettings(**settings), suites[0])  # how LeRobot describes this LIBERO env
        gym_kwargs = {"suite": suites[0], "task_id": int(task_id), "init_state_offset": self.init_state_offset,
                      "robustness": self.robustness_options(), "fps": self.fps,
                      "libero_options": settings["kwargs"]}  # fmt: skip
        gym = gym_sim_settings(
            self,
            "libero",
            gym_kwargs,
            instruction=benchmark.get_benchmark_dict()[suites[0]]().get_task(int(task_id)).language,
            state_names=lerobots.state_names,
            action_names=lerobots.action_names,
            robot_type=lerobots.robot_type,
        )
        return gym | {"fps": lerobots.fps, "control_mode": lerobots.control_mode, "semantics": lerobots.semantics}


def check_suites(task: str, task_ids: list[int] | None) -> None:
    """`--env.task` (a comma list of LIBERO suites) and `--env.task_ids` checked against the installed LIBERO
    before any env is built: a ConfigError naming the flag, the value and what is valid (LeRobot's integration
    checks the same, as a traceback from inside its env factory)."""
    from lerobot_vla_ext.checks import require_extra

    require_extra("libero", "libero", "`--env.type=vla_ext_libero`")
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    names = [name.strip() for name in str(task).split(",") if name.strip()]
    unknown = [name for name in names if name not in suites]
    if unknown or not names:
        raise ConfigError(f"`--env.task`={task!r}: unknown LIBERO suite {unknown or names}; valid: {sorted(suites)}.")
    for name in names:
        count = suites[name]().n_tasks
        if bad := sorted(t for t in task_ids or () if not 0 <= int(t) < count):
            raise ConfigError(f"`--env.task_ids`={task_ids}: {bad} out of range for {name} (tasks 0-{count - 1}).")
