"""The closed loop as a Gymnasium environment (closed_loop/rl_env.py): Gymnasium's own checks, the
paper's reward term by term, termination, and the same episode for the same seed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from karnet_models.driving.policy import WaypointPolicy
from karnet_models.experiment.closed_loop.environment import DriveConfig
from karnet_models.experiment.closed_loop.rl_env import (
    CORRECTED,
    DriveEnv,
    ResidualAction,
    RewardConfig,
    imitation_action,
    policy_features,
    reward_terms,
    scaled_action,
    unscaled_action,
)
from karnet_models.windows import StateForm

SHORT = dataclasses.replace(DriveConfig(), route_m=20.0, time_limit_s=1.0)


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> WaypointPolicy:
    from karnet_models.training.waypoints import load_waypoint_net
    from tests.cli.test_eval_drive_cli import _tiny_run

    run = _tiny_run(tmp_path_factory.mktemp("rl"), StateForm.EGO)
    net, config = load_waypoint_net(run)
    return WaypointPolicy(net, config.data.normaliser)


@pytest.fixture(scope="module")
def env(policy: WaypointPolicy) -> DriveEnv:
    return DriveEnv(policy_features(policy), policy.net.config.in_features, SHORT)


def test_the_imitation_action_read_from_the_observation_is_the_policy_s_own(
    env: DriveEnv, policy: WaypointPolicy
) -> None:
    """The residual agent's base reads the z-scored observation instead of the frames: the same action
    as the waypoint policy planning on the observation itself."""
    observation, _ = env.reset(seed=3)
    base = imitation_action(policy.net)(observation, env.observation.command)
    assert base.dtype == np.float32 and base.shape == (5,)
    np.testing.assert_allclose(base, unscaled_action(*policy.plan(env.observation)), atol=1e-5)


def test_a_residual_action_drives_the_base_plus_its_bounded_correction(env: DriveEnv) -> None:
    base = np.array([0.5, -0.2, 0.0, 0.9, -1.0], np.float32)
    residual = ResidualAction(env, lambda obs, command: base, 0.3)
    residual.reset(seed=4)
    *_, info = residual.step(np.ones(5, np.float32))
    np.testing.assert_allclose(info["driven_action"], [0.8, 0.1, 0.3, 1.0, -0.7], atol=1e-6)  # 1 clipped
    *_, info = residual.step(np.zeros(5, np.float32))
    np.testing.assert_array_equal(info["driven_action"], base)  # no correction: the base itself
    speed = ResidualAction(env, lambda obs, command: base, 0.3, CORRECTED["speed"])
    assert speed.action_space.shape == (1,) and speed.zero().shape == (1,)
    speed.reset(seed=4)
    *_, info = speed.step(np.ones(1, np.float32))  # the waypoints stay the base's
    np.testing.assert_allclose(info["driven_action"], [0.5, -0.2, 0.0, 0.9, -0.7], atol=1e-6)


def test_gymnasium_finds_nothing_wrong_with_the_environment(env: DriveEnv) -> None:
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)


def test_an_episode_runs_to_its_time_limit_with_every_reward_term(env: DriveEnv) -> None:
    first, _ = env.reset(seed=3)
    assert first.shape == env.observation_space.shape and first.dtype == np.float32
    rewards, steps, truncated, terminated = [], 0, False, False
    obs, before_t = first, env.observation.t_ns[-1]
    while not (truncated or terminated):
        previous, before_t = obs, env.observation.t_ns[-1]
        obs, reward, terminated, truncated, step_info = env.step(
            unscaled_action(np.array([[5.0, 0.0], [10.0, 0.0]]), 6.0)
        )
        terms = step_info["reward_terms"]
        assert set(terms) == {"collision", "v_lon", "fast", "out", "steering", "lateral", "step"}
        assert reward == pytest.approx(sum(terms.values()))
        rewards.append(reward)
        steps += 1
    assert steps <= 21  # 1 s at 20 decisions per second
    assert "episode_result" in step_info
    # the last observation is the state the episode ended in, seen later than the one before it
    assert env.observation.t_ns[-1] > before_t and not np.array_equal(obs, previous)
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(again, first)  # the same seed, the same episode


def test_a_restored_generator_draws_the_training_episodes_that_followed(env: DriveEnv) -> None:
    """`train rl --resume` restores the draw of training episodes (env_rng.json), not a fresh one."""
    env.reset(seed=11)
    saved = env.rng_state()
    following = [env.reset()[1]["episode_seed"] for _ in range(2)]
    env.reset(seed=12)  # elsewhere in the stream
    env.restore_rng(saved)
    # the first reset after it is seeded, as a loaded SB3 agent seeds it: the restored state still wins
    assert [env.reset(seed=11)[1]["episode_seed"], env.reset()[1]["episode_seed"]] == following


def test_the_paper_reward_penalises_a_crash_leaving_the_road_and_speeding() -> None:
    config = RewardConfig()
    calm = reward_terms(speed=5.0, v_lon=5.0, steering=0.0, collision=False, out=False, config=config)
    assert sum(calm.values()) == pytest.approx(5.0 - 0.1)
    crash = reward_terms(speed=5.0, v_lon=5.0, steering=0.0, collision=True, out=True, config=config)
    assert crash["collision"] == -200.0 and crash["out"] == -40.0
    fast = reward_terms(
        speed=2 * config.desired_speed_mps, v_lon=0.0, steering=0.1, collision=False, out=False, config=config
    )
    assert fast["fast"] == pytest.approx(-20.0) and fast["steering"] == pytest.approx(-0.05)
    assert fast["lateral"] == pytest.approx(-0.2 * 0.1 * (2 * config.desired_speed_mps) ** 2)


def test_actions_scale_to_waypoints_and_back() -> None:
    waypoints, speed = scaled_action(np.array([-1.0, 0.0, 1.0, 0.0, 0.0]))
    np.testing.assert_allclose(waypoints, [[0.0, 0.0], [30.0, 0.0]])
    assert speed == pytest.approx(7.5)
    np.testing.assert_allclose(unscaled_action(waypoints, speed), [-1.0, 0.0, 1.0, 0.0, 0.0])


def test_an_evaluation_episode_that_ends_in_its_warm_up_is_named(env: DriveEnv) -> None:
    from karnet_models.experiment.closed_loop.rl_env import HandoverNotReached

    # 2551446428: an evaluation seed whose expert leaves the road before the hand-over (found by
    # `karnet train rl`'s evaluation); a training reset draws another episode instead
    with pytest.raises(HandoverNotReached, match="ended before the hand-over") as ended:
        env.reset(options={"episode_seed": 2551446428})
    assert ended.value.result.route_completion == 0.0
    first, info = env.reset(seed=5)
    assert first.shape == env.observation_space.shape and info["episode_seed"] != 2551446428
