"""Tests for sim.Env as a gymnasium.Env: gymnasium's own env checker on every task, the registered
ids, spaces that hold what reset / step return, vector envs and wrappers, and seeded episodes that
are the same as before the port (values recorded with the pre-gymnasium sim.py).

Budget: about 20 s of CPU for the whole file (small images, one or two cameras).
"""
import importlib.util
import sys
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim

SMALL = {"image_size": 32, "cameras": ("left_shoulder", "wrist")}
# gymnasium's advice that does not apply here: Boxes without a bound (pcd, joint angles, the
# intrinsics' upper bound: see sim.Cameras.observation_spaces, sim.Env._observation_space), an
# action space in metres rather than [-1, 1], and its note that gripper_open is a numpy scalar
# (np.float32, as in robot.py's observations) rather than a 0-d array, which Box.contains accepts
# after casting it.
ADVICE = ("infinity", "symmetric and normalized", "Casting input x to numpy array")
pytestmark = pytest.mark.filterwarnings("ignore:.*Casting input x to numpy array")  # from gymnasium.make's checker
HORIZONTAL_ACTION = [0.6, 0.2, 0.3, 0.0, 0.7071, 0.0, 0.7071, 1.0]  # needs IK restarts: draws from env.rng


def not_advice(caught) -> list[str]:
    """The messages of the caught warnings that are not in ADVICE."""
    return [str(w.message) for w in caught if not any(a in str(w.message) for a in ADVICE)
            and not issubclass(w.category, ResourceWarning)]  # another test's unclosed file, collected here


def assert_same_obs(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert type(a[k]) is type(b[k]), k
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), k


@pytest.mark.parametrize("task", sorted(sim.TASKS))
def test_gymnasium_env_checker_passes_for_every_task(task):
    # check_env resets, seeds, steps, renders and closes; through env.spec it also builds the env
    # again with render_mode="rgb_array". Any warning beyond ADVICE (e.g. "not within the
    # observation space", which it only warns about for step()) fails the test.
    env = gymnasium.make(sim.GYM_IDS[task], **SMALL)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    env.close()
    assert not not_advice(caught)


def test_every_task_has_an_id_and_gymnasium_make_builds_the_env_sim_make_builds():
    assert set(sim.GYM_IDS) == set(sim.TASKS)
    assert {i for i in gymnasium.registry if i.startswith("hiveformer/")} == set(sim.GYM_IDS.values())
    for task, env_id in sim.GYM_IDS.items():
        env = gymnasium.make(env_id, image_size=32, cameras="wrist")
        plain = sim.make(task, image_size=32, cameras="wrist")
        assert type(env.unwrapped) is sim.Env and env.unwrapped.task is sim.TASKS[task]
        assert env.spec.id == env_id and plain.spec is None  # gymnasium's EnvSpec, free of the variation spec
        assert env.observation_space == plain.observation_space and env.action_space == plain.action_space
        assert_same_obs(env.reset(seed=3)[0], plain.reset(seed=3)[0])
        env.close()
        plain.close()


def test_importing_sim_a_second_time_registers_nothing_twice(monkeypatch):
    spec = importlib.util.spec_from_file_location("sim_again", Path(sim.__file__))
    again = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "sim_again", again)  # as an import does (its dataclasses need it)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        spec.loader.exec_module(again)  # runs the registration again
    assert not [str(w.message) for w in caught if "Overriding" in str(w.message)]
    env = gymnasium.make(sim.GYM_IDS["push_button"], image_size=32, cameras="wrist")
    assert type(env.unwrapped) is sim.Env  # the entry point is sim.make
    env.close()


def test_sync_vector_env_of_two_resets_and_steps():
    envs = gymnasium.vector.SyncVectorEnv(
        [lambda: gymnasium.make(sim.GYM_IDS["push_buttons"], image_size=32, cameras="wrist")] * 2)
    obs, infos = envs.reset(seed=0)  # sub-env i gets seed i
    assert obs["rgb"].shape == (2, 1, 32, 32, 3) and obs["gripper_open"].shape == (2,)
    assert envs.observation_space.contains(obs)
    single = sim.make("push_buttons", image_size=32, cameras="wrist")
    assert_same_obs({k: v[1] for k, v in obs.items()}, single.reset(seed=1)[0])
    envs.action_space.seed(0)
    obs, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())
    assert rewards.shape == terminated.shape == truncated.shape == (2,)
    assert envs.observation_space.contains(obs)
    envs.close()
    single.close()


@pytest.mark.parametrize("kwargs", [
    {"image_size": 32},  # the three cameras, with depth and point cloud
    {"image_size": (24, 40), "cameras": "wrist", "render_depth": False},
], ids=["three_cameras_rgbd", "one_camera_rgb_non_square"])
def test_observations_of_reset_and_step_are_in_observation_space_with_its_dtypes_and_shapes(kwargs):
    env = sim.make("tower", **kwargs)
    space = env.observation_space
    env.action_space.seed(1)
    obs, _ = env.reset(seed=2)
    observations = [obs]
    for action in (HORIZONTAL_ACTION, env.action_space.sample()):
        assert env.action_space.contains(np.asarray(action, np.float32))
        obs, _, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        if terminated or truncated:
            break
    for obs in observations:
        assert obs.keys() == space.keys() and space.contains(obs)
        for k, v in obs.items():
            assert np.asarray(v).dtype == space[k].dtype and np.shape(v) == space[k].shape, k
    env.close()


def test_render_returns_the_first_cameras_rgb_view_and_render_mode_is_checked():
    env = gymnasium.make(sim.GYM_IDS["reach_target"], render_mode="rgb_array", **SMALL)
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8
    assert np.array_equal(frame, obs["rgb"][0])  # left_shoulder, the first of SMALL's cameras
    env.close()
    with pytest.raises(ValueError, match="render_mode='human'"):
        sim.make("reach_target", image_size=32, render_mode="human")


def test_same_seed_gives_bit_identical_observations_and_np_random_does_not_change_the_episode():
    env = gymnasium.make(sim.GYM_IDS["push_buttons"], **SMALL)

    def episode(draw_from_np_random: bool) -> list[dict]:
        obs, _ = env.reset(seed=5, options={"variation": 3})
        assert env.unwrapped.np_random_seed == 5
        if draw_from_np_random:  # a wrapper or agent using gymnasium's generator
            env.unwrapped.np_random.random(100)
        return [obs, env.step(HORIZONTAL_ACTION)[0]]

    first = episode(draw_from_np_random=False)
    for again in (episode(draw_from_np_random=False), episode(draw_from_np_random=True)):
        for a, b in zip(first, again):
            assert_same_obs(a, b)
    fresh = sim.make("push_buttons", **SMALL)
    assert_same_obs(first[0], fresh.reset(seed=5, options={"variation": 3})[0])
    assert_same_obs(first[1], fresh.step(HORIZONTAL_ACTION)[0])
    assert fresh.np_random.bit_generator.state == np.random.default_rng(5).bit_generator.state  # unused
    assert fresh.variation_spec == sim.variation_spec("push_buttons", 3)  # was env.spec before gymnasium
    env.close()
    fresh.close()


# Recorded with sim.py before it became a gymnasium.Env (commit 016d38b), from physics and rng only
# (no pixels, which depend on the OpenGL driver): the env rng's PCG64 state after reset(seed), after a
# step that needs IK restarts (HORIZONTAL_ACTION) and after a reset() without a seed; the sum of all
# bodies' world positions after reset (where the task placed its objects) and the gripper pose the
# step reached (which IK restart won).
RECORDED = {
    ("push_buttons", 0, 3): dict(
        instruction="push the green button", xpos_sum=[4.66367, -0.30701, 3.59633],
        gripper_pose=[0.59962, 0.1998, 0.29996, -0.00037, 0.70703, 0.00011, 0.70718],
        rng_after_reset=330451938118264538079808705421462464836,
        rng_after_step=149016169330749493134370448296911543734,
        rng_after_unseeded_reset=168677426677434925423947086578114734628),
    ("tower", 1, 5): dict(
        instruction="stack the lime block", xpos_sum=[3.77183, 0.2231, 3.60832],
        gripper_pose=[0.59997, 0.20038, 0.30014, -0.00015, 0.70705, 0.00064, 0.70716],
        rng_after_reset=99513546243802295432144021604194798220,
        rng_after_step=288514794402043327389427592626368753378,
        rng_after_unseeded_reset=79776732711522407342814902424862153856),
    ("pick_and_lift", 2, 0): dict(
        instruction="pick up the red block and lift it up to the target", xpos_sum=[3.75602, -0.3441, 3.85872],
        gripper_pose=[0.59973, 0.19978, 0.30018, 0.00027, 0.70682, 0.00027, 0.7074],
        rng_after_reset=251281416984815698380954355940212656594,
        rng_after_step=288471395411178885866786362417739141184,
        rng_after_unseeded_reset=227747290062125781108416102683235049281),
}


@pytest.mark.parametrize("task,seed,variation", sorted(RECORDED))
def test_seeded_episodes_match_the_values_recorded_before_the_gymnasium_port(task, seed, variation):
    want = RECORDED[task, seed, variation]
    env = gymnasium.make(sim.GYM_IDS[task], image_size=32, cameras="wrist")
    rng_state = lambda: env.unwrapped.rng.bit_generator.state["state"]["state"]
    _, info = env.reset(seed=seed, options={"variation": variation})
    assert info["instructions"][0] == want["instruction"]
    assert rng_state() == want["rng_after_reset"]
    assert np.allclose(env.unwrapped.data.xpos.sum(axis=0), want["xpos_sum"], atol=1e-4)
    obs, *_ = env.step(HORIZONTAL_ACTION)
    assert rng_state() == want["rng_after_step"]
    assert np.allclose(obs["gripper_pose"], want["gripper_pose"], atol=1e-4)
    env.reset(options={"variation": variation})  # no seed: the rng goes on
    assert rng_state() == want["rng_after_unseeded_reset"]
    env.close()


def test_record_episode_statistics_reports_one_episode():
    env = gymnasium.wrappers.RecordEpisodeStatistics(gymnasium.make(sim.GYM_IDS["reach_target"], **SMALL))
    env.reset(seed=0)
    target = env.unwrapped.privileged()["target"]["pos"]
    _, reward, terminated, truncated, info = env.step([*(target + [0.0, 0.0, 0.1]), *sim.DOWN_QUAT, 1.0])  # above
    assert (reward, terminated, truncated) == (0.0, False, False) and "episode" not in info
    _, reward, terminated, truncated, info = env.step([*target, *sim.DOWN_QUAT, 1.0])  # at the target: success
    assert (reward, terminated) == (1.0, True)
    assert info["episode"]["r"] == 1.0 and info["episode"]["l"] == 2 and info["episode"]["t"] >= 0
    env.close()
