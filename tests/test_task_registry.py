"""The task registry: adding a task is one `TaskSpec` plus its env module.

A tiny third task, *reach* (bring the bar's centre within 10 cm of a target point and keep it
there), is written here as a real env on the same `BatchedTask` machinery as the catcher, with a
scripted oracle, and registered for the test only. The config, the command line, training,
evaluation, transfer and ``unn reproduce`` then take it like the paper's two tasks.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from unn.cli import main
from unn.envs import presets as P
from unn.envs.base import MAX_EPISODE_STEPS, BatchedTask, TaskEnv, TaskVectorEnv, check_max_episode_steps
from unn.envs.physics import BatchedWorlds, PhysicsConfig, arm_joint_state
from unn.envs.render import Scene, draw_scene
from unn.envs.tasks import CATCHER, DOUBLE_CATCHER, TaskSpec, get_task, register_task, task_names, unregister_task
from unn.evaluation import ZeroPolicy, evaluate
from unn.experiments.reproduce import Planner, load_target, plan_target
from unn.experiments.reproduce.runner import run_job
from unn.experiments.train import EnvConfig, TrainConfig
from unn.robots import bar_jacobian, bar_pose, resolve_arm

# ---------------------------------------------------------------------- the third task's env module
REACH_PRESETS = 6
TARGET_LOW, TARGET_HIGH = np.array([-0.5, 0.5]), np.array([0.5, 1.0])
REACH_RADIUS = 0.1
SUCCESS_STEPS = 15
EPISODE_STEPS = 60


class ReachTask(BatchedTask):
    """``n_worlds`` reach episodes of one arm: reward 1 per step with the bar's centre near the target."""

    n_presets = REACH_PRESETS
    version = 0
    task_obs = ("target_x", "target_y", "near")
    episode_arrays = ("target",)

    def __init__(self, robot="arm3", n_worlds=1, max_episode_steps=MAX_EPISODE_STEPS, physics=None) -> None:
        self.arm = resolve_arm(robot)
        self.n_worlds = n_worlds
        self.max_episode_steps = check_max_episode_steps(max_episode_steps)
        n = self.arm.n_joints
        self.observation_space = gym.spaces.Dict(
            {
                "robot": gym.spaces.Box(-np.inf, np.inf, (2 * n,), np.float32),
                "task": gym.spaces.Box(
                    np.array([-np.inf, -np.inf, 0], np.float32), np.array([np.inf, np.inf, 1], np.float32)
                ),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n,), np.float32)
        self.worlds = BatchedWorlds([self.arm], n_worlds, lambda space, offset: [], physics or PhysicsConfig())
        self.target = np.zeros((n_worlds, 2))
        self.init_episodes()
        self._update(self.worlds.read())

    def reset_worlds(self, worlds, presets, rng) -> None:
        worlds = np.asarray(worlds, dtype=np.int64)
        if len(worlds) == self.n_worlds:
            self.worlds.build()
        q = P.draw_arm_start(self.arm, rng, len(worlds))
        target = rng.uniform(TARGET_LOW, TARGET_HIGH, (len(worlds), 2))
        for k, preset in enumerate(presets):
            if preset is not None:  # a preset's start depends on its index only
                fixed = np.random.default_rng([99, P.check_preset(preset, REACH_PRESETS)])
                q[k], target[k] = P.draw_arm_start(self.arm, fixed), fixed.uniform(TARGET_LOW, TARGET_HIGH)
        self.worlds.set_arms(worlds, 0, q)
        self.target[worlds] = target
        self.start_episodes(worlds)
        self._update(self.worlds.read())

    def step(self, actions: np.ndarray):
        self.worlds.step(actions * self.arm.max_joint_speed, self.q)
        self._update(self.worlds.read())
        blown_up = ~np.isfinite(self.state).all(axis=(1, 2))
        reward, terminated, truncated = self.end_step(self.near * 1.0, self.near, np.zeros_like(self.near), blown_up)
        return reward, terminated, truncated, self.last_info()

    def last_info(self) -> dict[str, np.ndarray]:
        return {
            "held": self.held.copy(),
            "success": self.held > SUCCESS_STEPS,
            "physics_error": self.physics_error.copy(),
        }

    def _update(self, state: np.ndarray) -> None:
        self.state = state
        self.q, self.qdot = arm_joint_state(state, self.worlds.link_slices[0])
        self.near = np.linalg.norm(bar_pose(self.arm, self.q)[:, :2] - self.target, axis=-1) < REACH_RADIUS

    def observe(self) -> dict[str, np.ndarray]:
        task = np.concatenate([self.target, self.near[:, None]], axis=-1)
        return {
            "robot": np.concatenate([self.q, self.qdot], axis=-1).astype(np.float32),
            "task": task.astype(np.float32),
        }

    def frame(self, world: int, size: int) -> np.ndarray:
        return draw_scene(Scene(arms=[(self.arm, self.q[world])], balls=[(self.target[world], 0.03)]), size)


class ReachEnv(TaskEnv):
    def __init__(self, robot="arm3", max_episode_steps=None, render_mode=None, physics=None) -> None:
        super().__init__(ReachTask(robot, 1, max_episode_steps, physics), render_mode)


class ReachVectorEnv(TaskVectorEnv):
    def __init__(
        self, num_envs=1, robot="arm3", max_episode_steps=MAX_EPISODE_STEPS, autoreset_mode="NextStep", render_mode=None
    ) -> None:
        super().__init__(ReachTask(robot, num_envs, max_episode_steps), autoreset_mode, render_mode)


class ReachOracle:
    """Moves the bar's centre straight to the target: a proportional velocity through damped least squares
    on the position rows of the bar's Jacobian (the bar may turn as it likes)."""

    def __init__(self, arm, gain: float = 5.0) -> None:
        self.arm, self.gain = resolve_arm(arm), gain

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        q = np.asarray(obs["robot"][:, : self.arm.n_joints], dtype=np.float64)
        velocity = self.gain * (obs["task"][:, :2] - bar_pose(self.arm, q)[:, :2])
        jac = bar_jacobian(self.arm, q)[:, :2, :]
        solved = np.linalg.solve(jac @ jac.transpose(0, 2, 1) + 0.01 * np.eye(2), velocity[..., None])
        qdot = (jac.transpose(0, 2, 1) @ solved)[..., 0]
        return np.clip(qdot / self.arm.max_joint_speed, -1, 1).astype(np.float32)


# ---------------------------------------------------------------------- its registry entry
REACH = TaskSpec(
    name="reach",
    env_id="test/Reach-v0",
    entry_point=ReachEnv,
    vector_entry_point=ReachVectorEnv,
    n_robots=1,
    n_presets=REACH_PRESETS,
    default_robots=("arm3",),
    oracle=ReachOracle,
    max_episode_steps=EPISODE_STEPS,
)


@pytest.fixture
def reach():
    yield register_task(REACH)
    unregister_task(REACH.name)


def run_cli(argv: list) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main([str(a) for a in argv])
    return code, out.getvalue()


# ---------------------------------------------------------------------- the shipped tasks
@pytest.mark.parametrize("spec", [CATCHER, DOUBLE_CATCHER], ids=lambda s: s.name)
def test_each_registry_entry_matches_its_env(spec):
    assert get_task(spec.name) is spec and spec.name in task_names()
    env = gym.make(spec.env_id, **spec.env_kwargs())
    task = env.unwrapped.task
    assert task.n_presets == spec.n_presets and spec.env_id.endswith(f"-v{task.version}")
    assert env.spec.max_episode_steps == spec.max_episode_steps == 500
    assert sum(key.startswith("robot") for key in env.observation_space) == spec.n_robots
    oracle = spec.make_oracle()
    obs, _ = env.reset(options={"preset": 0})
    oracle.reset(np.arange(1))
    action = oracle.act({key: value[None] for key, value in obs.items()})
    assert action.shape == (1, *env.action_space.shape)
    env.close()


def test_robot_counts_and_names_are_checked_by_the_entry():
    assert [arm.name for arm in DOUBLE_CATCHER.arms()] == ["arm3", "arm3"]
    assert set(CATCHER.env_kwargs(["arm4"])) == {"robot"} and set(DOUBLE_CATCHER.env_kwargs()) == {"robots"}
    with pytest.raises(ValueError, match=r"the double-catcher takes 2 robot\(s\), got \['arm3'\]"):
        DOUBLE_CATCHER.arms(["arm3"])
    with pytest.raises(ValueError, match=r"unknown task 'juggler'; tasks are \['catcher', 'double-catcher'\]"):
        get_task("juggler")
    with pytest.raises(ValueError, match="there are at most 1500 presets on the double-catcher, got 2000"):
        DOUBLE_CATCHER.preset_count(2000)
    with pytest.raises(ValueError, match="a number of presets is at least 1, got 0"):
        CATCHER.preset_count(0)
    assert DOUBLE_CATCHER.preset_count() == 1500 and CATCHER.preset_count(7) == 7
    with pytest.raises(ValueError, match="task 'catcher' is registered already"):
        register_task(TaskSpec(**{**vars(CATCHER), "n_presets": 10}))
    with pytest.raises(ValueError, match="give 2 default robot"):
        TaskSpec(**{**vars(DOUBLE_CATCHER), "default_robots": ("arm3",)})
    # An env id another package registered in Gymnasium is not taken over (nor removed later).
    gym.register("test/Foreign-v0", entry_point="gymnasium.envs.classic_control:CartPoleEnv")
    try:
        foreign = TaskSpec(**{**vars(CATCHER), "name": "foreign", "env_id": "test/Foreign-v0"})
        with pytest.raises(ValueError, match="env id test/Foreign-v0 is registered in Gymnasium for 'gymnasium"):
            register_task(foreign)
        assert "foreign" not in task_names()
    finally:
        gym.registry.pop("test/Foreign-v0")


# ---------------------------------------------------------------------- a third task
@pytest.mark.filterwarnings("ignore:.*is probably too (low|high):UserWarning")  # unbounded Boxes, as the catcher's
def test_the_third_task_is_a_real_gymnasium_env(reach):
    check_env(gym.make(reach.env_id).unwrapped, skip_render_check=True)
    vec = gym.make_vec(reach.env_id, num_envs=3, vectorization_mode="vector_entry_point")
    assert vec.unwrapped.task.max_episode_steps == EPISODE_STEPS
    vec.close()


def test_a_registered_task_is_seen_by_the_config_and_the_command_line(reach, capsys):
    assert task_names() == ["catcher", "double-catcher", "reach"]
    env = EnvConfig(task="reach")
    assert env.robots == ("arm3",) and env.env_id == "test/Reach-v0" and set(env.env_kwargs()) == {"robot"}
    assert TrainConfig(env={"task": "reach"}).eval_presets == REACH_PRESETS  # all of the task's presets
    with pytest.raises(ValueError, match=r"eval_presets must be in 0 .. 6 \(the reach's presets\), got 7"):
        TrainConfig(env={"task": "reach"}, eval_presets=7)
    with pytest.raises(ValueError, match=r"the reach takes 1 robot\(s\), got \['arm3', 'arm4'\]"):
        EnvConfig(task="reach", robots=("arm3", "arm4"))

    code, text = run_cli(["train", "--task", "reach", "--robot", "arm4", "--print-config"])
    assert code == 0 and 'task = "reach"' in text and 'robots = ["arm4"]' in text and "eval_presets = 6" in text
    assert main(["train", "--task", "reach", "--robot", "arm3", "arm4"]) == 2
    assert "the reach takes 1 robot(s), got ['arm3', 'arm4']" in capsys.readouterr().err


def test_a_task_is_unknown_once_unregistered(capsys):
    register_task(REACH)
    unregister_task(REACH.name)
    assert "reach" not in task_names() and REACH.env_id not in gym.registry
    with pytest.raises(SystemExit):
        main(["train", "--task", "reach", "--print-config"])
    assert "unknown task 'reach'; tasks are ['catcher', 'double-catcher']" in capsys.readouterr().err


def test_a_registered_task_trains_evaluates_and_transfers_from_the_command_line(reach, tmp_path, capsys):
    run = tmp_path / "run"
    tiny = ["--num-envs", "8", "--rollout", "16", "--ppo.update-epochs", "1"]
    code, _ = run_cli(["train", "--task", "reach", "--steps", "256", *tiny, "--run-dir", run])
    assert code == 0
    trained = json.loads((run / "eval.json").read_text())
    assert trained["episodes"] == REACH_PRESETS  # the final evaluation: all of the task's presets

    code, text = run_cli(["evaluate", run, "--json"])  # the default: all of the run's task's presets
    assert code == 0 and json.loads(text.splitlines()[-1]) == {k: trained[k] for k in json.loads(text.splitlines()[-1])}
    assert main(["evaluate", str(run), "--presets", "7"]) == 2
    assert "there are at most 6 presets on the reach, got 7" in capsys.readouterr().err

    code, text = run_cli(["transfer", run / "notice.pt", "--task", "reach", "--robot", "arm4"])
    assert code == 0 and f"/{REACH_PRESETS} successes" in text


def test_the_oracle_of_a_registered_task(reach, tmp_path):
    oracle = evaluate(reach.env_id, reach.make_oracle(["arm4"]), num_envs=3, **reach.env_kwargs(["arm4"]))
    zero = evaluate(reach.env_id, ZeroPolicy(), num_envs=3, **reach.env_kwargs(["arm4"]))
    assert oracle.presets.tolist() == list(range(REACH_PRESETS))
    # measured: the oracle holds the bar at the target 24 .. 50 of the 60 steps, doing nothing 0
    assert oracle.success.sum() == REACH_PRESETS and zero.success.sum() == 0

    gif = tmp_path / "reach.gif"
    code, text = run_cli(["render", "--task", "reach", "--policy", "oracle", "--robot", "arm4", "--out", gif])
    assert code == 0 and gif.is_file() and "success True" in text

    # unn reproduce plans and runs its oracle jobs like the catcher's
    result = run_job("oracle", {"task": "reach", "robots": ["arm4"], "presets": 6, "num_envs": 3}, "x", str(tmp_path))
    assert result["eval"]["successes"] == int(oracle.success.sum())


def test_a_registered_task_in_an_experiment_file(reach, tmp_path: Path):
    text = """
target = "reach-table"
kind = "versus"
task = "reach"
bases = "A"
[presets.quick]
seeds = [0, 1]
total_steps = 256
num_envs = 8
eval_presets = 6
ppo = { num_steps = 32 }
[[rows]]
name = "3 joints"
robot = "arm3"
"""
    (tmp_path / "t.toml").write_text(text)
    plan = plan_target(planner := Planner(), load_target(tmp_path / "t.toml"), "quick")
    assert planner.jobs[plan.oracle["3 joints"]].spec == {
        "task": "reach",
        "robots": ["arm3"],
        "presets": 6,
        "num_envs": 8,
    }
    trains = [job.spec["config"] for job in planner.jobs.values() if job.kind == "train"]
    assert len(trains) == 4 and {c["env"]["task"] for c in trains} == {"reach"}
    (tmp_path / "bad.toml").write_text(text.replace("eval_presets = 6", "eval_presets = 7"))
    with pytest.raises(ValueError, match=r"eval_presets 7 > the task's 6"):
        plan_target(Planner(), load_target(tmp_path / "bad.toml"), "quick")
