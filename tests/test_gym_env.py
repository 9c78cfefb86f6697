"""HighwayEnv: Gymnasium's env checker, registration, rendering (rgb_array, RecordVideo, rerun), bad configs."""

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from hwysim.errors import ConfigError  # noqa: E402
from hwysim.gym import ENV_ID, EnvConfig, HighwayEnv, HighwayVectorEnv, RewardWeights  # noqa: E402
from hwysim.gym.render import EGO_RGB  # noqa: E402
from hwysim.raster import ego_footprint_box  # noqa: E402

ALL_KEYS = ("ego", "objects", "lane_image", "history", "history_lane_images")


@pytest.mark.parametrize("config", [EnvConfig(), EnvConfig(action="box", observation=ALL_KEYS, decision_period_s=0.2)])
def test_check_env_passes(config):
    env = HighwayEnv(config, render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    env.close()


def test_registered_and_makeable():
    env = gymnasium.make(ENV_ID, config=EnvConfig(episode_s=1.0))
    assert isinstance(env.unwrapped, HighwayEnv)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    envs = gymnasium.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point")
    assert isinstance(envs.unwrapped, HighwayVectorEnv) and envs.num_envs == 2
    envs.close()
    env.close()


def test_rgb_array_frame_shape_and_ego():
    scale = 3
    env = HighwayEnv(EnvConfig(render_scale=scale), render_mode="rgb_array")
    env.reset(seed=1)
    env.step(1)
    frame = env.render()
    assert frame.shape == (100 * scale, 50 * scale, 3) and frame.dtype == np.uint8
    r0, r1, c0, c1 = ego_footprint_box()
    ego = np.all(frame == np.array(EGO_RGB, np.uint8), axis=2)
    expected = np.zeros((100, 50), bool)
    expected[r0:r1 + 1, c0:c1 + 1] = True
    assert np.array_equal(ego, np.repeat(np.repeat(expected, scale, 0), scale, 1))  # the ego, where documented
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) >= 3  # road, off-road / lanes and the ego


def test_record_video_writes_a_file(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(gymnasium.make(ENV_ID, render_mode="rgb_array", config=EnvConfig(episode_s=1.0)),
                      str(tmp_path), episode_trigger=lambda k: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(1)
        done = terminated or truncated
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


def test_rerun_mode_writes_one_rrd_per_episode(tmp_path):
    pytest.importorskip("rerun")
    env = HighwayEnv(EnvConfig(episode_s=1.0, rerun_dir=str(tmp_path)), render_mode="rerun")
    env.reset(seed=3)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(0)
        done = terminated or truncated
    env.reset()  # episode 1, cut short by close()
    for _ in range(3):
        env.step(1)
    assert env.render() is None
    env.close()
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == ["episode-00000.rrd", "episode-00001.rrd"]


@pytest.mark.parametrize("make, words", [
    (lambda: EnvConfig(observation=("ego", "camera")), "unknown observation key 'camera'"),
    (lambda: EnvConfig(decision_period_s=0.13), "multiple of the simulator step"),
    (lambda: EnvConfig(decision_period_s=0.04), "[0.1, 1]"),
    (lambda: EnvConfig(decision_period_s=0.3, observation=("history",)), "whole number of decision periods"),
    (lambda: EnvConfig(rewards=RewardWeights(collision_ego_fault=-1.0)), "rewards.collision_ego_fault must be >= 0"),
    (lambda: EnvConfig(rewards=RewardWeights(progress=float("nan"))), "rewards.progress must be a finite number"),
    (lambda: EnvConfig(action="continuous"), "action must be one of"),
    (lambda: EnvConfig(density_min=30.0, density_max=20.0), "density_min <= density_max"),
    (lambda: HighwayEnv(EnvConfig(track="nowhere")), "unknown track 'nowhere'"),
    (lambda: HighwayEnv(render_mode="human"), "render_mode must be None or one of"),
    (lambda: HighwayVectorEnv(2, autoreset_mode="Later"), "autoreset_mode must be one of"),
    (lambda: HighwayEnv().reset(seed=-1), "seed must be a non-negative integer"),
])
def test_bad_configuration_is_one_clear_line(make, words):
    with pytest.raises(ConfigError) as info:
        make()
    message = str(info.value)
    assert words in message and "\n" not in message


def test_bad_actions_are_config_errors():
    env = HighwayEnv()
    env.reset(seed=0)
    with pytest.raises(ConfigError, match="integers in 0..4"):
        env.step(7)
    box = HighwayEnv(EnvConfig(action="box"))
    box.reset(seed=0)
    with pytest.raises(ConfigError, match="finite"):
        box.step(np.array([np.nan, 0.0]))


def test_history_frames_are_one_second_apart_newest_first():
    env = HighwayEnv(EnvConfig(observation=("ego", "history"), decision_period_s=0.5))
    obs, _ = env.reset(seed=2)
    assert obs["history_valid"].tolist() == [1, 0, 0, 0, 0, 0]
    egos = [obs["ego"]]
    for _ in range(6):  # 3 s
        obs, *_ = env.step(1)
        egos.append(obs["ego"])
    assert obs["history_valid"].tolist() == [1, 1, 1, 1, 0, 0]
    for k in range(4):  # frame k = the observation k seconds (2 decisions) ago
        np.testing.assert_array_equal(obs["history_ego"][k], egos[6 - 2 * k])
    assert not obs["history_ego"][4:].any() and not obs["history_objects"][4:].any()


def test_bench_keys():
    import math

    from hwysim.benchmarks.gym import measure_gym

    figures = measure_gym(quick=True)
    for key in ("gym_vector_env_steps_per_s", "gym_vector_vehicle_updates_per_s", "gym_single_env_steps_per_s"):
        assert math.isfinite(figures[key]) and figures[key] > 0, key


def test_seed_0_is_a_seed_like_any_other():
    """Guards against seed 0 handled as "no seed" (`if seed:` instead of `if seed is not None:`, which draws a
    random base seed): two fresh environments reset with seed=0 start and continue identically (the next
    reset without a seed included), and seed=1 starts another episode."""
    def episode_starts(seed):
        env = HighwayEnv(EnvConfig(episode_s=1.0))
        first, _ = env.reset(seed=seed)
        second, _ = env.reset()
        return first, second

    a, b, other = episode_starts(0), episode_starts(0), episode_starts(1)
    for x, y in zip(a, b):
        for key in x:
            assert np.array_equal(x[key], y[key]), key
    assert any(not np.array_equal(a[0][key], other[0][key]) for key in a[0])
