"""The catcher env: Gymnasium contract, determinism, presets, vector = single, physics checks."""

from __future__ import annotations

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from unn.envs import CATCHER_ID, CatcherEnv, PhysicsConfig
from unn.envs import presets as P
from unn.envs.catcher import BALL_RADIUS, FALL_HEIGHT, CatcherTask
from unn.envs.physics import BAR_LENGTH, BAR_RADIUS, X, Y, chain_scaled
from unn.envs.render import BALL, BAR
from unn.robots import PRESET_NAMES, bar_jacobian, bar_pose, joint_positions, preset_arm

FAR_AWAY = np.array([[5.0, 3.0]])
"""A ball position no arm can reach: the ball falls freely to the termination height."""


def make(robot="arm3", **kwargs) -> CatcherEnv:
    return gym.make(CATCHER_ID, robot=robot, **kwargs).unwrapped


def make_vec(robot="arm3", num_envs=2, **kwargs):
    return gym.make_vec(CATCHER_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", robot=robot, **kwargs)


def move_ball(task: CatcherTask, world: int, position, velocity=(0.0, 0.0)) -> None:
    worlds = np.array([world])
    task.worlds.set_bodies(
        worlds, task.ball, np.asarray(position, float).reshape(1, 2), np.asarray(velocity, float).reshape(1, 2)
    )
    task._update(task.worlds.read())


def rollout(env, seed: int, steps: int, action_seed: int) -> list:
    actions = np.random.default_rng(action_seed).uniform(-1, 1, (steps, *env.action_space.shape))
    out = [env.reset(seed=seed)]
    for a in actions:
        out.append(env.step(a))
    return out


# --------------------------------------------------------------------------------- the contract
@pytest.mark.parametrize("robot", PRESET_NAMES)
def test_gymnasium_env_checker_passes(robot):
    env = make(robot, render_mode="rgb_array")
    with pytest.warns(UserWarning, match="infinity"):  # unbounded positions/velocities, by design
        check_env(env, skip_render_check=False)


@pytest.mark.parametrize("robot", PRESET_NAMES)
def test_spaces(robot):
    env = make(robot)
    n = preset_arm(robot).n_joints
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (n,), np.float32)
    robot_space, task_space = env.observation_space["robot"], env.observation_space["task"]
    assert robot_space.shape == (2 * n,) and robot_space.dtype == np.float32
    assert task_space.shape == (5,) and task_space.dtype == np.float32
    np.testing.assert_array_equal(task_space.low, [-np.inf] * 4 + [0.0])
    np.testing.assert_array_equal(task_space.high, [np.inf] * 4 + [1.0])
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info == {"contact": False, "held": 0, "success": False, "physics_error": False}


def test_reset_observation_is_the_drawn_start():
    env = make("arm4")
    obs, _ = env.reset(seed=7)
    q, qdot = obs["robot"][:4], obs["robot"][4:]
    np.testing.assert_array_equal(qdot, 0.0)
    arm = preset_arm("arm4")
    assert np.all(q >= np.float32(arm.joint_lower)) and np.all(q <= np.float32(arm.joint_upper))
    assert P.BALL_LOW[0] <= obs["task"][0] <= P.BALL_HIGH[0]
    assert P.BALL_LOW[1] <= obs["task"][1] <= P.BALL_HIGH[1]
    assert obs["task"][4] == 0.0


# -------------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("robot", ["arm3", "arm6"])
def test_same_seed_same_rollout(robot):
    a = rollout(make(robot), seed=3, steps=200, action_seed=11)
    b = rollout(make(robot), seed=3, steps=200, action_seed=11)
    for x, y in zip(a, b, strict=True):
        for u, v in zip(x, y, strict=True):
            if isinstance(u, dict):
                assert u.keys() == v.keys()
                for key in u:
                    np.testing.assert_array_equal(u[key], v[key])
            else:
                assert u == v
    c = rollout(make(robot), seed=4, steps=1, action_seed=11)
    assert not np.array_equal(a[0][0]["task"], c[0][0]["task"])


# ------------------------------------------------------------------------------------- presets
def test_preset_reproduces_its_start_and_presets_differ():
    env = make("arm3")
    first, _ = env.reset(seed=1, options={"preset": 5})
    env.step(np.ones(3))
    again, _ = env.reset(seed=99, options={"preset": 5})
    other, _ = env.reset(options={"preset": 6})
    for key in ("robot", "task"):
        np.testing.assert_array_equal(first[key], again[key])
        assert not np.array_equal(first[key], other[key])
    np.testing.assert_array_equal(first["task"][:4], P.catcher_ball(5).astype(np.float32))
    np.testing.assert_allclose(first["robot"][:3], P.catcher_arm_start(preset_arm("arm3"), 5), atol=1e-6)


def test_preset_ball_is_shared_between_robots_but_arm_start_is_not():
    for i in (0, 17, 1999):
        obs3, _ = make("arm3").reset(options={"preset": i})
        obs6, _ = make("arm6").reset(options={"preset": i})
        np.testing.assert_array_equal(obs3["task"], obs6["task"])
        assert obs3["robot"][0] != obs6["robot"][0]


@pytest.mark.parametrize("bad", [-1, 2000, 1.5, "3", True])
def test_invalid_preset_raises(bad):
    with pytest.raises(ValueError, match="preset"):
        make().reset(options={"preset": bad})


def test_vector_preset_list_must_have_one_entry_per_env():
    with pytest.raises(ValueError, match="one preset index per env"):
        make_vec(num_envs=3).reset(options={"preset": [0, 1]})


# ----------------------------------------------------------------------------- batched = single
def ball_touches_anything(task: CatcherTask, world: int) -> bool:
    touching = []
    task.worlds.bodies[world][task.ball].each_arbiter(lambda arbiter: touching.append(arbiter))
    return bool(touching)


def compare_vector_with_singles(robot: str, num: int = 16) -> int:
    """Presets 0..num-1 in one vector env and in ``num`` single envs, with the same actions:
    observations, rewards and episode ends must agree bit for bit. Returns the steps compared."""
    vec = make_vec(robot, num_envs=num, autoreset_mode="Disabled")
    singles = [gym.make(CATCHER_ID, robot=robot) for _ in range(num)]  # with the spec's TimeLimit (500)
    n = preset_arm(robot).n_joints
    actions = np.random.default_rng(0).uniform(-1, 1, (500, num, n)).astype(np.float32)
    obs, _ = vec.reset(options={"preset": list(range(num))})
    for w, env in enumerate(singles):
        o, _ = env.reset(options={"preset": w})
        for key in o:
            np.testing.assert_array_equal(obs[key][w], o[key])
    alive = np.ones(num, dtype=bool)
    compared = 0
    for t in range(500):
        obs, reward, terminated, truncated, _ = vec.step(actions[t])
        for w in np.flatnonzero(alive):
            o, r, term, trunc, _ = singles[w].step(actions[t, w])
            for key in o:
                np.testing.assert_array_equal(obs[key][w], o[key])
            # TimeLimit also flags a step that terminates on the limit truncated; the vector env
            # (and SB3's TimeLimit.truncated) only one that did not terminate.
            assert (reward[w], terminated[w], truncated[w]) == (r, term, trunc and not term)
            compared += 1
            alive[w] = not (term or trunc)
        if not alive.any():
            break
    return compared


@pytest.mark.parametrize("robot", ["arm3", "arm6"])
def test_vector_env_equals_single_envs_bit_for_bit(robot):
    assert compare_vector_with_singles(robot) > 16 * 20


# --------------------------------------------------------------------- forward kinematics vs bodies
def body_positions(task: CatcherTask, world: int) -> np.ndarray:
    n = task.arm.n_joints
    return np.array([tuple(b.position) for b in task.worlds.bodies[world][:n]]) - task.worlds.offsets[world]


@pytest.mark.parametrize("robot", PRESET_NAMES)
def test_forward_kinematics_matches_the_simulated_bodies(robot):
    vec = make_vec(robot, num_envs=3, autoreset_mode="Disabled")
    task = vec.unwrapped.task
    arm = task.arm
    n = arm.n_joints
    obs, _ = vec.reset(seed=0)
    # Right after a reset the links are placed by forward kinematics: exact.
    for w in range(3):
        np.testing.assert_allclose(body_positions(task, w), joint_positions(arm, task.q[w])[:-1], atol=1e-12)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(60):
        obs, *_ = vec.step(rng.uniform(-1, 1, (3, n)))
        np.testing.assert_allclose(obs["robot"], np.concatenate([task.q, task.qdot], -1).astype(np.float32))
        for w in range(3):
            bodies = task.worlds.bodies[w][:n]
            angles = np.array([b.angle for b in bodies])
            # q is read from the body angles exactly: phi = cumsum(q).
            np.testing.assert_allclose(np.cumsum(task.q[w]), angles, atol=1e-12)
            # The bar centre is on the last link's tip, by pymunk's own transform.
            tip = np.array(tuple(bodies[-1].local_to_world((arm.link_lengths[-1], 0.0)))) - task.worlds.offsets[w]
            np.testing.assert_allclose(task.bar[w, :2], tip, atol=1e-12)
            theta = bar_pose(arm, task.q[w])[2]
            np.testing.assert_allclose(task.bar[w, 2:], [-math.cos(theta), -math.sin(theta)], atol=1e-12)
            # Positions chained from the base differ from the bodies only by the pivot joints'
            # compliance (the iterative solver lets a pivot stretch by millimetres under the
            # motors' torques; more with more links).
            worst = max(worst, np.abs(body_positions(task, w) - joint_positions(arm, task.q[w])[:-1]).max())
            worst = max(worst, np.abs(bar_pose(arm, task.q[w])[:2] - task.bar[w, :2]).max())
    assert worst < 0.01 * n / 3 + 0.01


# --------------------------------------------------------------------------------- joint limits
def press_on_limits(robot: str, direction: float, steps: int = 300):
    """Drive every joint at full speed one way; the lowest / highest q seen and the final q."""
    env = make(robot, max_episode_steps=1000)
    env.reset(seed=2)
    move_ball(env.task, 0, FAR_AWAY)
    n = env.task.arm.n_joints
    lowest, highest = np.full(n, np.inf), np.full(n, -np.inf)
    for _ in range(steps):
        env.step(np.full(n, direction, dtype=np.float32))
        lowest, highest = np.minimum(lowest, env.task.q[0]), np.maximum(highest, env.task.q[0])
    return env.task.arm, lowest, highest, env.task.q[0]


@pytest.mark.parametrize("robot", PRESET_NAMES)
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_joint_limits_hold_at_full_speed(robot, direction):
    arm, lowest, highest, final = press_on_limits(robot, direction)
    lower, upper = np.asarray(arm.joint_lower), np.asarray(arm.joint_upper)
    # Even on impact at full speed, within 0.05 rad: the soft stop brakes the commands before the
    # limits. Measured worst case 0.048 rad: arm6 folding all its joints at full speed onto joint
    # 1's lower limit, where the other motors' reaction torques swing joint 1 at ~10 rad/s,
    # beyond what its own torque-limited motor holds (without the soft stop: 0.16 rad).
    assert (lowest >= lower - 0.05).all() and (highest <= upper + 0.05).all(), (lowest, highest)
    # Once pressed on, within 0.02 rad.
    assert (final >= lower - 0.02).all() and (final <= upper + 0.02).all(), final
    # 300 steps at 3 rad/s (18 rad) are enough to reach the limit: the test did press on it.
    assert final[0] == pytest.approx(upper[0] if direction > 0 else lower[0], abs=0.02)


# -------------------------------------------------------------------------------- action checks
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_action_raises(bad):
    env = make("arm3")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0.0, bad, 0.0], dtype=np.float32))
    vec = make_vec(num_envs=2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        vec.step(np.array([[0.0, 0.0, 0.0], [bad, 0.0, 0.0]]))


def test_wrong_action_shape_raises():
    env = make("arm3")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"wrong shape: expected \(3,\)"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="array of numbers"):
        env.step(["a", "b", "c"])


def test_out_of_range_action_is_clipped():
    big, clipped = make("arm3"), make("arm3")
    for env in (big, clipped):
        env.reset(seed=5)
    for _ in range(20):
        a = big.step(np.array([5.0, -7.0, 0.5]))
        b = clipped.step(np.array([1.0, -1.0, 0.5]))
        for key in a[0]:
            np.testing.assert_array_equal(a[0][key], b[0][key])
        assert a[1:4] == b[1:4]


# ------------------------------------------------------------------------- reward and termination
def test_free_fall_terminates_when_predicted():
    env = make("arm3")
    env.reset(seed=0)
    move_ball(env.task, 0, FAR_AWAY, (0.3, 0.5))
    # Four physics steps per env step: p += v h, then v += g h.
    h, g = env.task.physics.physics_dt, env.task.physics.gravity
    y, vy, x = 3.0, 0.5, 5.0
    for step in range(1, 100):
        for _ in range(4):  # chipmunk moves the bodies first, then applies gravity
            y += vy * h
            x += 0.3 * h
            vy -= g * h
        obs, reward, terminated, truncated, info = env.step(np.zeros(3))
        np.testing.assert_allclose(env.task.state[0, env.task.ball, [X, Y]], [x, y], atol=1e-9)
        assert reward == 0.0 and not info["contact"]
        assert terminated == (y < FALL_HEIGHT)
        if terminated:
            ended_at = step
            break
    # Time to fall from 3 m to 0.25 m with vy0 = 0.5 m/s: t = (0.5 + sqrt(0.25 + 2 g 2.75)) / g
    t = (0.5 + math.sqrt(0.25 + 2 * g * 2.75)) / g
    assert ended_at == math.ceil(t / env.task.physics.dt) == 41
    assert not truncated


def test_ball_resting_on_a_level_bar_earns_its_height():
    env = make("arm3")
    env.reset(seed=0)
    task = env.task
    q = np.array([[math.pi / 2, -math.pi / 2, math.pi / 2]])  # joints (0,0) (0,.4) (.4,.4), bar level at (.4,.8)
    task.worlds.set_arms(np.array([0]), 0, q)
    move_ball(task, 0, (0.4, 0.8 + BAR_RADIUS + BALL_RADIUS))
    np.testing.assert_allclose(bar_pose(task.arm, q[0]), [0.4, 0.8, 0.0], atol=1e-12)
    total = 0.0
    for _ in range(50):
        obs, reward, terminated, _, info = env.step(np.zeros(3))
        assert info["contact"] and obs["task"][4] == 1.0
        assert reward == task.state[0, task.ball, Y]  # contact x height, exactly
        total += reward
    assert info["held"] == 50
    assert not info["success"]  # needs more than 450 steps
    assert total / 50 == pytest.approx(0.8 + BAR_RADIUS + BALL_RADIUS, abs=0.02)


# ------------------------------------------------------------------------------------ autoreset
def run_until_world0_ends(vec):
    task = vec.unwrapped.task
    vec.reset(seed=0)
    move_ball(task, 0, FAR_AWAY)
    move_ball(task, 1, FAR_AWAY * [1.0, 10.0])  # world 1 falls from 30 m: it runs on
    for _ in range(200):
        rng = copy.deepcopy(vec.unwrapped.np_random)  # what the autoreset will draw from
        result = vec.step(np.zeros((2, 3)))
        if result[2][0]:
            return rng, result
    raise AssertionError("world 0 never terminated")


def test_next_step_autoreset_returns_the_reset_observation():
    vec = make_vec(num_envs=2, autoreset_mode="NextStep")
    task = vec.unwrapped.task
    _, (obs, reward, terminated, truncated, _) = run_until_world0_ends(vec)
    assert obs["task"][0, 1] < FALL_HEIGHT and not terminated[1]
    rng = copy.deepcopy(vec.unwrapped.np_random)
    q, ball = P.draw_arm_start(task.arm, rng, 1)[0], P.draw_ball(rng, 1)[0]
    obs, reward, terminated, truncated, info = vec.step(np.ones((2, 3)))
    np.testing.assert_allclose(obs["robot"][0], np.concatenate([q, np.zeros(3)]).astype(np.float32), atol=1e-6)
    np.testing.assert_array_equal(obs["task"][0], np.append(ball, 0.0).astype(np.float32))
    assert reward[0] == 0.0 and not terminated[0] and not truncated[0]
    assert info["held"][0] == 0
    # The restarted episode then runs normally.
    obs, *_ = vec.step(np.zeros((2, 3)))
    assert obs["task"][0, 1] < ball[1]


def test_same_step_autoreset_puts_final_obs_in_info():
    vec = make_vec(num_envs=2, autoreset_mode="SameStep")
    task = vec.unwrapped.task
    rng, (obs, reward, terminated, truncated, info) = run_until_world0_ends(vec)
    np.testing.assert_array_equal(info["_final_obs"], [True, False])
    assert info["final_obs"]["task"][0, 1] < FALL_HEIGHT
    q, ball = P.draw_arm_start(task.arm, rng, 1)[0], P.draw_ball(rng, 1)[0]
    np.testing.assert_array_equal(obs["task"][0], np.append(ball, 0.0).astype(np.float32))
    np.testing.assert_allclose(obs["robot"][0, :3], q, atol=1e-6)
    np.testing.assert_array_equal(obs["task"][1], info["final_obs"]["task"][1])


# -------------------------------------------------------------------------------------- render
def test_render_draws_arm_and_ball():
    env = make("arm3", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3)}
    assert BALL in colours and BAR in colours and len(colours) > 3
    for _ in range(10):
        env.step(np.ones(3))
    assert not np.array_equal(frame, env.render())
    assert make("arm3").render() is None
    vec = make_vec(num_envs=2, render_mode="rgb_array")
    vec.reset(seed=0)
    frames = vec.render()
    assert len(frames) == 2 and frames[0].shape == (400, 400, 3)


# ------------------------------------------------------------------------------------- physics
def test_physics_config_as_documented():
    config = PhysicsConfig().for_arms([preset_arm("arm3")])
    assert (config.dt, config.substeps, config.physics_dt, config.iterations) == (0.02, 4, 0.005, 10)
    assert config.collision_slop == 0.002  # a few millimetres, not pymunk's pixel-sized 0.1
    space = make("arm3").task.worlds.space
    assert space.collision_slop == 0.002
    assert space.iterations == 10
    assert tuple(space.gravity) == (0.0, -9.81)
    with pytest.raises(ValueError, match="for_arms"):
        _ = PhysicsConfig().physics_dt


def test_substeps_and_iterations_grow_with_the_arm_length():
    # value * n / 3, rounded up, never below the arm3 value: hand-computed.
    assert [chain_scaled(4, n) for n in (1, 2, 3, 4, 5, 6, 9)] == [4, 4, 4, 6, 7, 8, 12]
    assert [chain_scaled(10, n) for n in (1, 2, 3, 4, 5, 6, 9)] == [10, 10, 10, 14, 17, 20, 30]
    configs = [make(r).task.worlds.config for r in PRESET_NAMES]
    assert [(c.substeps, c.iterations) for c in configs] == [(4, 10), (6, 14), (7, 17), (8, 20)]
    assert [make(r).task.worlds.space.iterations for r in PRESET_NAMES] == [10, 14, 17, 20]
    custom = make("arm6", physics=PhysicsConfig(iterations=12, substeps=5)).task.worlds
    assert (custom.config.substeps, custom.space.iterations) == (5, 12)


def joint_speed_error(robot: str, physics: PhysicsConfig | None = None) -> float:
    """Mean |measured - commanded| joint speed (rad/s) over 6 random speed jumps of up to 2.4
    rad/s, each held for 5 steps, over joints away from their limits (the soft stop brakes there)."""
    arm = preset_arm(robot)
    n, lower, upper = arm.n_joints, np.asarray(arm.joint_lower), np.asarray(arm.joint_upper)
    env = make_vec(robot, num_envs=32, autoreset_mode=gym.vector.AutoresetMode.DISABLED, physics=physics)
    obs, _ = env.reset(options={"preset": list(range(32))})
    rng, errors = np.random.default_rng(0), []
    for _ in range(6):
        action = rng.uniform(-0.4, 0.4, (32, n)).astype(np.float32)
        for _ in range(5):
            obs, *_ = env.step(action)
            q, qdot = obs["robot"][:, :n], obs["robot"][:, n:]
            free = (q > lower + 0.3) & (q < upper - 0.3)
            errors.append(np.abs(qdot - action * arm.max_joint_speed)[free].mean())
    return float(np.mean(errors))


def test_long_arms_track_joint_speed_commands_about_as_well_as_arm3():
    arm3, arm6 = joint_speed_error("arm3"), joint_speed_error("arm6")
    arm6_as_arm3 = joint_speed_error("arm6", PhysicsConfig(iterations=10, substeps=4))
    # Measured: arm3 0.086, arm6 0.097 (defaults), arm6 with arm3's 10 iterations x 4 substeps 0.269.
    assert arm6 < 1.5 * arm3
    assert arm6 < 0.5 * arm6_as_arm3


def fastest_ball_at_the_bar() -> np.ndarray:
    """The highest ball velocity the presets produce at the bar (x, y in m/s).

    Highest start (BALL_HIGH y), largest downward and sideways start speeds, caught at the
    lowest height an episode allows (FALL_HEIGHT).
    """
    vy0 = -P.BALL_LOW[3]
    vy = -math.sqrt(vy0**2 + 2 * 9.81 * (P.BALL_HIGH[1] - FALL_HEIGHT))
    return np.array([P.BALL_HIGH[2], vy])


def ball_in_bar_frame(task: CatcherTask) -> tuple[float, float]:
    """Ball centre relative to the bar: (height above the bar's centre line, offset along it)."""
    bar = task.bar[0]
    normal = np.array([bar[3], -bar[2]])  # along the last link, away from the arm
    r = task.state[0, task.ball, X : Y + 1] - bar[:2]
    return float(r @ normal), float(r @ bar[2:])


NO_TUNNEL_CASES = {
    "arm3": np.array([0.3, -0.3, math.pi / 2]),
    "arm6": np.array([0.6, -0.3, -0.3, 0.3, 0.3, math.pi / 2 - 0.6]),
}


def strike(robot: str, offset: float, gap: float, physics: PhysicsConfig, warm: int = 6):
    """Drive every joint at full speed so that the bar point at ``offset`` rises as fast as it can,
    then drop the fastest preset ball onto that point from ``gap`` above contact.

    Returns the bar point's speed towards the ball, whether the ball crossed the bar (between two
    physics steps its centre went from above to below the bar's centre line while within its
    length), and whether it touched the bar from above.
    """
    arm = preset_arm(robot)
    q_strike = NO_TUNNEL_CASES[robot]
    task = CatcherTask(robot, 1, physics=physics)
    task.reset_worlds(np.arange(1), [0], np.random.default_rng(0))
    # Speed of the bar point towards the ball per unit joint speed: the bar's normal times the
    # point's Jacobian; the point lies at tip + offset * u and du/dphi = -normal.
    phi = q_strike.sum()
    normal = np.array([math.cos(phi), math.sin(phi)])
    rise = normal @ bar_jacobian(arm, q_strike)[:2] - offset
    action = np.where(rise >= 0, 1.0, -1.0)
    # Start earlier along the path so that the joints are up to speed when they reach q_strike.
    task.worlds.set_arms(np.arange(1), 0, (q_strike - action * arm.max_joint_speed * physics.dt * warm)[None])
    move_ball(task, 0, (30.0, 5.0))
    for _ in range(warm):
        task.step(action[None])
    bar = task.bar[0]
    normal = np.array([bar[3], -bar[2]])
    point = bar[:2] + offset * bar[2:]
    last_link = task.worlds.bodies[0][arm.n_joints - 1]
    bar_speed = float(np.array(last_link.velocity_at_world_point(tuple(point + task.worlds.offsets[0]))) @ normal)
    move_ball(task, 0, point + normal * (BALL_RADIUS + BAR_RADIUS + gap), fastest_ball_at_the_bar())
    crossed = touched = False
    before = ball_in_bar_frame(task)
    for _ in range(4 * 4):  # four env steps, one physics step at a time (the motor rates are set)
        task.worlds.space.step(physics.physics_dt)
        task._update(task.worlds.read())
        now = ball_in_bar_frame(task)
        within = abs(now[1]) <= BAR_LENGTH / 2 and abs(before[1]) <= BAR_LENGTH / 2
        crossed |= within and before[0] >= 0 > now[0]
        before = now
        touched |= bool(task.contact[0]) and now[0] > 0
    return bar_speed, crossed, touched


@pytest.mark.parametrize("robot", ["arm3", "arm6"])
def test_fastest_ball_does_not_tunnel_through_a_bar_at_full_speed(robot):
    physics = PhysicsConfig().for_arms([preset_arm(robot)])
    ball_speed = -fastest_ball_at_the_bar()[1]
    assert ball_speed == pytest.approx(6.8086, abs=1e-4)  # sqrt(0.5^2 + 2 * 9.81 * (2.6 - 0.25))
    speeds = []
    for offset in (-0.1, -0.05, 0.0, 0.05, 0.1):
        for gap in (0.0, 0.018, 0.036, 0.054):  # phases of the first contact within a physics step
            bar_speed, crossed, touched = strike(robot, offset, gap, physics)
            speeds.append(bar_speed)
            assert touched and not crossed, (offset, gap)
    # The bar really was fast: the relative speed uses most of the budget of one physics step
    # (measured: 84 % for arm3 at 4 substeps, 56 % for arm6 at 8 substeps).
    assert min(speeds) > 2.0
    used = (ball_speed + max(speeds)) * physics.physics_dt / (BALL_RADIUS + BAR_RADIUS)
    assert used > {"arm3": 0.75, "arm6": 0.5}[robot]


def test_tunnelling_check_detects_a_too_long_physics_step():
    # The same strikes with one 20 ms physics step per env step do pass through the bar, so the
    # test above would notice if the substeps were lost.
    physics = PhysicsConfig(substeps=1, iterations=10)
    crossings = [strike("arm3", offset, 0.0, physics)[1] for offset in (0.0, 0.05, 0.1)]
    assert any(crossings)


def test_blown_up_flags_non_finite_and_impossibly_fast_worlds():
    from unn.envs.catcher import MAX_SPEED, MAX_SPIN, blown_up
    from unn.envs.physics import OMEGA, VX, VY

    state = np.zeros((6, 4, 6))
    state[1, 2, X] = np.nan  # a NaN anywhere
    state[2, 0, VY] = -np.inf
    state[3, 3, VX] = -(MAX_SPEED + 0.1)  # too fast, either sign
    state[4, 1, OMEGA] = MAX_SPIN + 1.0  # spinning too fast
    state[5, :, VX] = MAX_SPEED  # at the limit: still fine
    state[5, :, OMEGA] = -MAX_SPIN
    assert blown_up(state).tolist() == [False, True, True, True, True, False]


def test_a_blown_up_world_terminates_with_no_reward_and_says_so():
    env = make_vec(num_envs=2, autoreset_mode="Disabled")
    env.reset(seed=0)
    task = env.unwrapped.task
    # Fling world 1's ball at 200 m/s: the next state is "impossibly fast".
    task.worlds.set_bodies(np.array([1]), task.ball, np.array([[0.0, 2.4]]), np.array([[200.0, 0.0]]))
    _, reward, terminated, truncated, info = env.step(np.zeros((2, 3), np.float32))
    assert terminated.tolist() == [False, True] and not truncated.any()
    assert info["physics_error"].tolist() == [False, True]
    assert reward[1] == 0.0
