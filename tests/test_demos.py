"""Tests of demos.py: RLBench keyframe rule, episode files, datasets, resume, experts.

CPU budget: the whole file <= 120 s (small images; the 100-episode expert table is a script:
`python demos.py --expert-table --episodes 100`). HIVEFORMER_FULL=1 enlarges the slow checks.
"""
import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import demos
import sim

FULL = os.environ.get("HIVEFORMER_FULL") == "1"
REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------------------------
# Keyframes: against a literal re-statement of RLBench's rule
# ----------------------------------------------------------------------------------------------
def keyframes_literal(gripper_open, joint_velocities, before_start="clamp"):
    """RLBench's keyframe rule, sentence by sentence, written independently of demos.keyframes.

    before_start="wrap" reads frames i-2, i-1 < 0 from the end of the list, as RLBench's code does
    with Python's negative indices; "clamp" reads frame 0 instead (demos.keyframes' choice)."""
    n = len(gripper_open)
    state = [bool(x > 0.5) for x in gripper_open]

    def frame(j):
        return j if before_start == "wrap" or j >= 0 else 0

    def gripper_same_around(i):  # "gripper state unchanged over frames i-2..i+1"
        if i + 1 >= n:
            return False
        return len({state[frame(j)] for j in (i - 2, i - 1, i, i + 1)}) == 1

    def velocities_near_zero(i):  # "all joint velocities within 0.1 of zero"
        return all(abs(x) <= 0.1 for x in joint_velocities[i])

    stops = []
    for i in range(n):
        if (velocities_near_zero(i) and gripper_same_around(i) and i != n - 2  # "not the 2nd-to-last"
                and all(i - s > 4 for s in stops)):  # "at most one such stop per 4 frames"
            stops.append(i)
    keys = set()
    for i in range(1, n):  # "frame 0 is the initial observation"
        if state[i] != state[i - 1] or i in stops:
            keys.add(i)
    if n > 1:
        keys.add(n - 1)  # "the last frame is always a keyframe"
    keys = sorted(keys)
    if len(keys) >= 2 and keys[-1] == keys[-2] + 1:  # "if the last two are adjacent ..."
        del keys[-2]
    return keys


def _moving(n, rng):
    return rng.uniform(0.3, 2.0, size=(n, 6)) * rng.choice([-1, 1], size=(n, 6))


def test_keyframes_hand_built_pick_and_place():
    # 0..4 at rest (initial), 5..11 moving, 12 arrives and closes (gripper flips at 12), 13..19
    # moving while closed, 20..25 at rest while closed, 26 opens, 27..30 moving away.
    rng = np.random.default_rng(0)
    n = 31
    vel = _moving(n, rng)
    vel[0:5] = 0.0
    vel[12] = 0.0
    vel[20:26] = 0.01
    g = np.ones(n)
    g[12:26] = 0.0
    keys = demos.keyframes(g, vel)
    # 0: at rest (a stop, never a keyframe) blocks 1..4; 12: gripper closes (not a stop: the
    # gripper differs over 10..13); 20: arm at rest, gripper closed over 18..21 -> stop, blocks
    # 21..24; 25: the gripper opens at 26 -> no stop; 26: gripper opens; 30: last frame.
    assert keys == [12, 20, 26, 30]
    assert keys == keyframes_literal(g, vel)


def test_keyframes_stop_buffer_spacing_and_last_two_adjacent_dropped():
    n = 14
    vel = np.zeros((n, 6))  # at rest throughout, gripper open throughout
    g = np.ones(n)
    # stops at 0, 5, 10 (each blocks the next 4 frames); 12 is 2nd-to-last, 13 last
    assert demos.keyframes(g, vel) == [5, 10, 13]
    n = 12  # stops at 0, 5 and ... 10 is 2nd-to-last: excluded; last = 11
    assert demos.keyframes(np.ones(n), np.zeros((n, 6))) == [5, 11]
    n = 11  # stops at 0, 5; frame 9 second-to-last, 10 last
    assert demos.keyframes(np.ones(n), np.zeros((n, 6))) == [5, 10]
    # gripper change at the 2nd-to-last frame: keyframes ... 8, 9 -> the 8 is dropped
    g = np.ones(10)
    g[8:] = 0.0
    vel = _moving(10, np.random.default_rng(1))
    assert demos.keyframes(g, vel) == [9]
    assert keyframes_literal(g, vel) == [9]


def test_keyframes_velocity_threshold_is_inclusive_and_per_joint():
    n = 12
    vel = np.full((n, 6), 1.0)
    vel[6] = 0.1  # exactly 0.1 everywhere: "within 0.1 of zero"
    assert demos.keyframes(np.ones(n), vel) == [6, 11]
    vel[6, 3] = 0.1001  # one joint just above
    assert demos.keyframes(np.ones(n), vel) == [11]
    vel[6] = -0.1
    assert demos.keyframes(np.ones(n), vel) == [6, 11]


def test_keyframes_edge_cases():
    assert demos.keyframes(np.zeros(0), np.zeros((0, 6))) == []
    assert demos.keyframes([1.0], [[0.0] * 6]) == []  # only the initial observation
    assert demos.keyframes([1.0, 1.0], [[0.0] * 6] * 2) == [1]
    assert demos.keyframes([1.0, 0.0], [[1.0] * 6] * 2) == [1]
    assert demos.keyframes([1, 0, 1, 0, 1], np.ones((5, 6))) == [1, 2, 4]  # flip every frame, 3 dropped
    assert demos.keyframes([0.9, 0.2, 0.2], np.ones((3, 7))) == [2]  # binarised at 0.5, any joint count
    with pytest.raises(ValueError, match="shape"):
        demos.keyframes(np.ones(5), np.zeros((4, 6)))
    with pytest.raises(ValueError, match="NaN"):
        demos.keyframes(np.ones(3), np.array([[0.0] * 6, [np.nan] * 6, [0.0] * 6]))


def test_keyframes_match_literal_rule_on_random_trajectories():
    rng = np.random.default_rng(42)
    n_checked_wrap = 0
    for trial in range(400):
        n = int(rng.integers(0, 40))
        # piecewise trajectories: runs of rest / motion, gripper flips at random instants
        vel = np.where(rng.random((n, 1)) < 0.5, rng.uniform(0, 0.12, (n, 6)), _moving(n, rng))
        g = (np.cumsum(rng.random(n) < 0.12) % 2 == 0).astype(float)
        expected = keyframes_literal(g, vel)
        assert demos.keyframes(g, vel) == expected, (trial, g, vel)
        # RLBench's own indexing agrees whenever the wrap-around reads the same gripper state
        if n >= 2 and len({g[0], g[1], g[-1], g[-2]}) == 1:
            assert expected == keyframes_literal(g, vel, before_start="wrap")
            n_checked_wrap += 1
    assert n_checked_wrap > 50


def test_keyframes_clamp_differs_from_rlbench_wraparound_only_at_start():
    # the episode ends closed: RLBench's negative index at i = 0 sees "closed", so no stop at 0,
    # and frame 1..4 may stop; our clamp treats the start as at rest (stop at 0 blocks 1..4).
    n = 12
    vel = np.ones((n, 6))
    vel[:4] = 0.0
    g = np.ones(n)
    g[9:] = 0.0
    assert demos.keyframes(g, vel) == [9, 11]
    assert keyframes_literal(g, vel, before_start="wrap") == [2, 9, 11]


def test_macro_steps_merges_keyframes_at_one_pose():
    # a move-then-close step: the arm stops at frame 6 (gripper open), the gripper closes at 9,
    # the arm is still at rest at 11 (3 raw keyframes at one pose); then a move to a new pose.
    n = 20
    vel = np.ones((n, 6))
    vel[:3] = 0.0
    vel[6:13] = 0.0
    g = np.ones(n)
    g[9:] = 0.0
    pose = np.zeros((n, 7))
    pose[:, 6] = 1.0  # identity quaternion (xyzw)
    pose[:, 0] = np.r_[np.linspace(0, 0.3, 7), np.full(6, 0.3), np.linspace(0.3, 0.5, 7)]
    pose[10, 0] += 0.002  # 2 mm jitter within the run
    pose[11, 3:] = [0, 0, np.sin(np.radians(0.5)), np.cos(np.radians(0.5))]  # 1 degree turn
    assert demos.keyframes(g, vel) == [6, 9, 11, 19]
    assert demos.macro_steps(g, vel, pose) == [11, 19]
    pose[11, 0] += 0.01  # 1 cm away: a distinct step
    assert demos.macro_steps(g, vel, pose) == [9, 11, 19]
    with pytest.raises(ValueError, match="gripper_pose"):
        demos.macro_steps(g, vel, pose[:, :3])


# ----------------------------------------------------------------------------------------------
# Episode files
# ----------------------------------------------------------------------------------------------
def _fake_episode(rng, t=3, k=2, h=8, w=8, depth=True):
    ep = {
        "rgb": rng.integers(0, 256, (t, k, h, w, 3), dtype=np.uint8),
        "pcd": rng.normal(size=(t, k, h, w, 3)).astype(np.float32),
        "gripper_pose": rng.normal(size=(t, 7)).astype(np.float32),
        "gripper_open": rng.integers(0, 2, t).astype(np.float32),
        "joint_positions": rng.normal(size=(t, 6)).astype(np.float32),
        "intrinsics": rng.normal(size=(t, k, 3, 3)).astype(np.float32),
        "extrinsics": rng.normal(size=(t, k, 4, 4)).astype(np.float32),
        "action": rng.normal(size=(t, 8)).astype(np.float32),
        "task": "push_buttons", "variation": 3, "seed": demos.demo_seed(3, 0), "n_steps": t,
        "instructions": ["push the red button", "press the red button"],
        "variation_spec": {"buttons": ["red"]}, "episode": 0, "attempt": 0, "discarded": [],
    }
    if depth:
        ep["depth"] = rng.uniform(0.1, 2, (t, k, h, w)).astype(np.float32)
    return ep


def test_save_load_round_trip_exact(tmp_path):
    ep = _fake_episode(np.random.default_rng(0))
    path = tmp_path / "push_buttons" / "3" / "episode_0.npz"
    demos.save_episode(path, ep)
    back = demos.load_episode(path)
    assert set(back) == set(ep)
    for k, v in ep.items():
        if isinstance(v, np.ndarray):
            assert back[k].dtype == v.dtype and back[k].shape == v.shape
            assert np.array_equal(back[k], v), k
        else:
            assert back[k] == v, k
    # a plain np.load reads it too (standard .npz, no pickle)
    with np.load(path, allow_pickle=False) as z:
        assert np.array_equal(z["pcd"], ep["pcd"])
    assert not list(path.parent.glob("*.tmp"))


def test_episode_files_are_identical_when_written_at_different_times(tmp_path):
    """save_episode's bytes are a function of the episode only: no write time inside the zip."""
    ep = _fake_episode(np.random.default_rng(1))
    demos.save_episode(tmp_path / "a.npz", ep)
    time.sleep(2.1)  # zip timestamps have a 2 s resolution
    demos.save_episode(tmp_path / "b.npz", ep)
    a, b = (tmp_path / "a.npz").read_bytes(), (tmp_path / "b.npz").read_bytes()
    assert a == b == demos.episode_bytes(ep)
    with zipfile.ZipFile(tmp_path / "b.npz") as zf:  # read by the standard library, not by demos.py
        assert {info.date_time for info in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
        assert {Path(info.filename).stem for info in zf.infolist()} >= {"rgb", "pcd", "action"}


@pytest.mark.parametrize("damage", ["truncate", "flip", "empty", "not_zip"])
def test_corrupted_episode_error_names_the_file(tmp_path, damage):
    path = tmp_path / "episode_0.npz"
    demos.save_episode(path, _fake_episode(np.random.default_rng(2)))
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":  # inside the compressed pcd data: the zip CRC catches it
        data[len(data) // 2] ^= 0xFF
    elif damage == "empty":
        data = b""
    else:
        data = b"hello, I am not an episode" * 10
    path.write_bytes(bytes(data))
    with pytest.raises(demos.EpisodeFileError, match=str(path).replace(".", r"\.")):
        demos.load_episode(path)
    if damage != "flip":  # resume's quick check reads the zip directory + meta, not every CRC
        assert not demos._is_complete(path)


def test_kill_during_write_leaves_no_final_file(tmp_path):
    # a process dies (os._exit) after writing the tmp file but before the rename: the final path
    # never exists, only a .tmp that generate() removes on the next run.
    path = tmp_path / "push_buttons" / "0" / "episode_0.npz"
    code = ("import os, numpy as np, demos\n"
            "os.fsync = lambda fd: os._exit(9)\n"
            f"demos.save_episode({str(path)!r}, {{'rgb': np.zeros((2, 1, 4, 4, 3), np.uint8), 'task': 'x'}})\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, timeout=120)
    assert proc.returncode == 9, proc.stderr.decode()
    assert not path.exists()
    assert len(list(path.parent.glob(".episode_0.npz.*.tmp"))) == 1


def test_demo_seeds_disjoint_from_evaluation_and_unique():
    seeds = {demos.demo_seed(v, n, a) for v in (0, 1, 199, 999) for n in (0, 1, 9999) for a in (0, 1, 99)}
    assert len(seeds) == 4 * 3 * 3
    assert all(demos.is_demo_seed(s) for s in seeds)
    assert not any(demos.is_demo_seed(s) for s in (0, 1, 12345, 999_999_999, 2_000_000_000))
    with pytest.raises(ValueError, match="attempt=100"):
        demos.demo_seed(0, 0, 100)


def test_pcd_from_depth_matches_hand_computed_pinhole():
    # one camera at (1, 2, 3) looking down world -z (OpenCV: x right, y down, z forward)
    fx, fy, cx, cy = 100.0, 80.0, 1.5, 0.5
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float32)
    e = np.eye(4, dtype=np.float32)
    e[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
    e[:3, 3] = [1, 2, 3]
    depth = np.array([[2.0, 2.0, 2.0, 4.0], [1.0, 1.0, 1.0, 1.0]], np.float32)  # (H=2, W=4)
    pcd = demos.pcd_from_depth(depth[None], k[None], e[None])[0]  # (H,W,3)
    u, v = 3, 0  # pixel column 3, row 0, depth 4
    cam = np.array([(u - cx) / fx * 4, (v - cy) / fy * 4, 4])
    assert np.allclose(pcd[v, u], [1 + cam[0], 2 - cam[1], 3 - cam[2]], atol=1e-6)


def test_stored_pcd_from_depth_or_explicit_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    ep = _fake_episode(rng, depth=True)
    ep["pcd"] = demos.pcd_from_depth(ep["depth"], ep["intrinsics"], ep["extrinsics"])  # consistent
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    demos.save_episode(a, ep)
    with np.load(a) as z:
        assert "pcd.npy" not in z.zip.namelist()  # recomputed on load
    assert np.array_equal(demos.load_episode(a)["pcd"], ep["pcd"])
    ep["pcd"][0, 0, 0, 0] += 0.01  # no longer the projection of the depth: stored as is
    demos.save_episode(b, ep)
    with np.load(b) as z:
        assert "pcd.npy" in z.zip.namelist()
    assert np.array_equal(demos.load_episode(b)["pcd"], ep["pcd"])


# ----------------------------------------------------------------------------------------------
# With the simulator
# ----------------------------------------------------------------------------------------------
SIZE = 16  # pixels: the experts read privileged state, the images are only stored


def _variation_of_length(task, length, split="train"):
    fams = demos.variation_families(task)
    return [v for v in fams[f"len{length}"] if v in set(sim.variation_ids(task, split))][0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """push_buttons, one variation of each length, 2 episodes each (generated once)."""
    root = tmp_path_factory.mktemp("data")
    variations = [_variation_of_length("push_buttons", n) for n in (1, 2, 3)]
    t0 = time.perf_counter()
    out = demos.generate("push_buttons", variations, 2, root, image_size=SIZE, workers=1, progress=False)
    return {"root": out, "variations": variations, "seconds": time.perf_counter() - t0}


def _families(task):
    return list(demos.variation_families(task).items())


@pytest.mark.slow
@pytest.mark.parametrize("task", ["reach_target", "push_button", "push_buttons", "tower"])
def test_expert_succeeds_on_seeded_episodes_of_every_variation_family(task):
    n = 20 if FULL else 2
    env = sim.make(task, image_size=SIZE)
    for family, ids in _families(task):
        for i in range(n):
            v = ids[(7 * i) % len(ids)]
            r = demos.run_expert(env, task, demos.demo_seed(v, i), v)
            assert r.success, (task, family, v, i, r.failure)
            if family.startswith("len"):
                steps_per_item = {"push_buttons": 3, "tower": 6}[task]
                length = int(family[3:])
                expected = steps_per_item * length - 1  # no retreat after the last item
                assert len(r.actions) == expected  # a fixed, small number of macro-steps


TABLETOP_STEPS = {"pick_and_lift": 3, "pick_up_cup": 3, "slide_block_to_target": 3,
                  "put_knife_on_chopping_board": 5, "put_money_in_safe": 6, "take_money_out_safe": 4,
                  "stack_wine": 5, "take_umbrella_out_of_umbrella_stand": 4, "open_drawer": 4,
                  "close_drawer": 3, "turn_tap": 3}  # macro-steps of each tabletop expert


@pytest.mark.slow
@pytest.mark.parametrize("task", list(TABLETOP_STEPS))
def test_tabletop_expert_succeeds_in_its_fixed_number_of_macro_steps(task):
    """2 demo seeds per task in CI, 20 with HIVEFORMER_FULL=1 (100-seed rates: the expert table)."""
    n = 20 if FULL else 2
    env = sim.make(task, image_size=SIZE)
    for i in range(n):
        r = demos.run_expert(env, task, demos.demo_seed(0, i), 0)
        assert r.success, (task, i, r.failure)
        assert len(r.actions) == TABLETOP_STEPS[task]
    env.close()


def test_every_task_of_the_ten_task_set_has_an_expert():
    assert demos.resolve_tasks(task_set="10tasks") == sim.TASK_SETS["10tasks"]
    assert set(sim.TASKS) <= set(demos.EXPERTS)


def test_generate_writes_layout_metadata_and_seeds(dataset):
    root, variations = dataset["root"], dataset["variations"]
    meta = json.loads((root / "push_buttons" / "metadata.json").read_text())
    assert meta["task"] == "push_buttons" and meta["image_size"] == [SIZE, SIZE]
    assert meta["cameras"] == list(sim.CAMERAS) and meta["max_steps"] == sim.TASKS["push_buttons"].max_steps
    assert sorted(map(int, meta["variations"])) == variations
    for v in variations:
        vm = meta["variations"][str(v)]
        assert vm["spec"] == sim.variation_spec("push_buttons", v)
        assert vm["instructions"] == sim.instructions("push_buttons", vm["spec"])
        for n in range(2):
            path = root / "push_buttons" / str(v) / f"episode_{n}.npz"
            ep = demos.load_episode(path)
            assert ep["seed"] == vm["episodes"][str(n)]["seed"] == demos.demo_seed(v, n, ep["attempt"])
            t = len(vm["spec"]["buttons"]) * 3 - 1
            assert ep["rgb"].shape == (t, 3, SIZE, SIZE, 3) and ep["rgb"].dtype == np.uint8
            assert ep["pcd"].shape == (t, 3, SIZE, SIZE, 3) and ep["action"].shape == (t, 8)
            assert ep["extrinsics"].shape == (t, 3, 4, 4) and ep["intrinsics"].shape == (t, 3, 3, 3)
    assert demos.dataset_seeds(root, {"push_buttons": variations[:1]}) == {
        "push_buttons": {str(variations[0]): [meta["variations"][str(variations[0])]["episodes"][n]["seed"]
                                              for n in ("0", "1")]}}


def test_stored_episode_equals_a_fresh_rollout_and_replays(dataset):
    # the file holds exactly what the env showed before each action, and the action taken
    v = dataset["variations"][2]
    path = dataset["root"] / "push_buttons" / str(v) / "episode_1.npz"
    ep = demos.load_episode(path)
    env = sim.make("push_buttons", image_size=SIZE)
    obs, _ = env.reset(seed=ep["seed"], options={"variation": v})
    for t, action in enumerate(ep["action"]):
        assert np.array_equal(obs["rgb"], ep["rgb"][t]) and np.array_equal(obs["depth"], ep["depth"][t])
        assert np.abs(obs["pcd"] - ep["pcd"][t]).max() < 1e-6  # recomputed from depth
        assert np.array_equal(obs["gripper_pose"], ep["gripper_pose"][t])
        assert np.array_equal(obs["extrinsics"], ep["extrinsics"][t])
        obs, reward, terminated, truncated, info = env.step(action)
    assert info["success"] and terminated
    assert demos.verify_episode(path) == {"success": True, "failure": None, "identical_obs": True}


def test_same_seed_gives_byte_identical_episode_file(dataset, tmp_path):
    v = dataset["variations"][1]
    demos._ENVS.clear()  # a fresh simulator, as in another process
    demos.generate("push_buttons", [v], 1, tmp_path, image_size=SIZE, progress=False)
    a = (dataset["root"] / "push_buttons" / str(v) / "episode_0.npz").read_bytes()
    b = (tmp_path / "push_buttons" / str(v) / "episode_0.npz").read_bytes()
    assert a == b  # bytes, hence also every decoded array


def test_generate_is_idempotent_and_rejects_other_settings(dataset):
    root, variations = dataset["root"], dataset["variations"]
    files = sorted((root / "push_buttons").rglob("*.npz"))
    mtimes = [f.stat().st_mtime_ns for f in files]
    t0 = time.perf_counter()
    assert demos.generate("push_buttons", variations, 2, root, image_size=SIZE, progress=False) == root
    assert time.perf_counter() - t0 < 0.25 * dataset["seconds"] + 1.0
    assert [f.stat().st_mtime_ns for f in files] == mtimes  # nothing rewritten
    with pytest.raises(ValueError, match=r"image_size.*\[16, 16\].*\[32, 32\]"):
        demos.generate("push_buttons", variations, 2, root, image_size=32, progress=False)


def test_a_cache_made_with_other_shoulder_cameras_is_refused_not_reused(dataset, monkeypatch):
    """sim.py's camera poses are part of a dataset's settings: after they move, a cached dataset
    would show other views than the evaluation, so generation stops and names the dataset."""
    monkeypatch.setattr(sim, "SHOULDER_FOVY", sim.SHOULDER_FOVY + 1.0)
    with pytest.raises(ValueError, match=r"shoulder_cameras.*Use another --out or delete"):
        demos.generate("push_buttons", dataset["variations"], 2, dataset["root"], image_size=SIZE, progress=False)


def test_episode_dataset_pads_to_max_steps_with_mask(dataset):
    root, variations = dataset["root"], dataset["variations"]
    ds = demos.EpisodeDataset(root, ["push_buttons"], variations={"push_buttons": variations})
    assert len(ds) == 6 and ds.max_steps == sim.TASKS["push_buttons"].max_steps and ds.longest == 8
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=demos.collate_episodes)
    batch = next(iter(loader))
    T = ds.max_steps
    assert batch["rgb"].shape == (3, T, 3, SIZE, SIZE, 3) and batch["rgb"].dtype == torch.uint8
    assert batch["action"].shape == (3, T, 8) and batch["step_mask"].dtype == torch.bool
    for b in range(3):
        item = ds[b]
        n = item["n_steps"]
        ep = demos.load_episode(ds.items[b][2])
        assert item["step_mask"].tolist() == [True] * n + [False] * (T - n)
        assert np.array_equal(item["action"][:n].numpy(), ep["action"])
        assert np.array_equal(item["rgb"][n:].numpy(), np.repeat(ep["rgb"][-1:], T - n, 0))  # padding
        assert item["instructions"] == sim.instructions("push_buttons", ep["variation_spec"])
        assert batch["instructions"][b] == item["instructions"]
    assert demos.EpisodeDataset(root, "push_buttons", max_steps=8).max_steps == 8
    with pytest.raises(ValueError, match="max_steps=6 but the longest episode has 8 steps"):
        demos.EpisodeDataset(root, "push_buttons", max_steps=6)
    with pytest.raises(ValueError, match=r"unknown task 'tower'.*known tasks there: \['push_buttons'\]"):
        demos.EpisodeDataset(root, ["tower"])


def test_dense_recording_keyframes_recover_expert_macro_steps(tmp_path):
    """Per-tick (20 Hz) recordings of the experts: RLBench's rule finds every macro-step end (a
    keyframe at the same pose and gripper state), and macro_steps() maps them one to one."""
    cases = [("reach_target", 0), ("push_button", 0), ("push_buttons", _variation_of_length("push_buttons", 3)),
             ("tower", _variation_of_length("tower", 2))]
    for task, v in cases:
        root = demos.generate(task, [v], 2 if FULL else 1, tmp_path, image_size=SIZE, dense=True, progress=False)
        for path in sorted((root / task / str(v)).glob("*.npz")):
            ep = demos.load_episode(path)
            g, vel, pose = ep["dense_gripper_open"], ep["dense_joint_velocities"], ep["dense_gripper_pose"]
            ends = ep["dense_step_end"]
            assert len(ends) == len(ep["action"]) and ends[-1] == len(g) - 1
            # the stored observations are the dense frames at the step boundaries
            assert np.allclose(pose[np.r_[0, ends[:-1]]], ep["gripper_pose"], atol=1e-6)

            def same(a, b):
                return np.linalg.norm(pose[a, :3] - pose[b, :3]) < 0.005 and g[a] == g[b]

            keys = demos.keyframes(g, vel)
            for e in ends:  # every macro-step end is found by the raw rule
                assert any(abs(k - e) <= 4 and same(k, e) for k in keys), (task, e, keys)
            merged = demos.macro_steps(g, vel, pose)
            assert len(merged) == len(ends), (task, list(ends), keys, merged)
            for k, e in zip(merged, ends):
                assert abs(k - e) <= 4 and same(k, e), (task, list(ends), merged)
        if task == "push_buttons":  # a dense episode replays too (in a record_dense env)
            assert demos.verify_episode(path)["identical_obs"]


def _children(pid):
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def test_resume_after_worker_killed_and_partial_files(tmp_path):
    out = tmp_path / "data"
    n_episodes = 8
    cmd = [sys.executable, "demos.py", "--task", "push_button", "--episodes-per-variation", str(n_episodes),
           "--workers", "2", "--out", str(out), "--image-size", str(SIZE)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    vdir = out / "push_button" / "0"
    deadline = time.time() + 90
    while not list(vdir.glob("episode_*.npz")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    workers = [c for c in _children(proc.pid)
               if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
    assert workers, "no worker process found"
    os.kill(workers[0], signal.SIGKILL)  # one worker dies mid-episode
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode != 0 and "worker process died" in stderr, stderr[-2000:]
    done = sorted(vdir.glob("episode_*.npz"))
    assert 0 < len(done) < n_episodes, "the kill came too late to test resuming"
    for f in done:  # nothing truncated: every file there is complete
        demos.load_episode(f)
    kept = {f.name: f.read_bytes() for f in done}
    missing = sorted(set(range(n_episodes)) - {int(f.stem.split("_")[1]) for f in done})
    (vdir / f"episode_{missing[0]}.npz").write_bytes(b"PK\x03\x04 truncated")  # a damaged file
    (vdir / f".episode_{missing[-1]}.npz.12345.tmp").write_bytes(b"partial")  # a killed writer's tmp
    demos.generate("push_button", "train", n_episodes, out, image_size=SIZE, workers=1, progress=False)
    files = sorted(vdir.glob("episode_*.npz"))
    assert len(files) == n_episodes and not list(vdir.glob(".*.tmp"))
    assert all(f.read_bytes() == kept[f.name] for f in files if f.name in kept)  # not regenerated
    for f in files:
        assert demos.load_episode(f)["episode"] == int(f.stem.split("_")[1])
    meta = json.loads((out / "push_button" / "metadata.json").read_text())
    assert len(meta["variations"]["0"]["episodes"]) == n_episodes


def test_variation_and_task_arguments():
    assert demos.resolve_variations("push_buttons", "0,3,7") == [0, 3, 7]
    assert demos.resolve_variations("push_buttons", "train") == sim.variation_ids("push_buttons", "train")
    assert demos.resolve_variations("reach_target", "train") == [0]
    with pytest.raises(ValueError, match=r"variation ids \[500\]"):
        demos.resolve_variations("push_buttons", [0, 500])
    with pytest.raises(ValueError, match="use train, test, all"):
        demos.resolve_variations("push_buttons", "seen")
    with pytest.raises(ValueError, match=r"unknown task 'push_buttonz'; known tasks: \["):
        demos.resolve_tasks("push_buttons,push_buttonz")
    assert demos.resolve_tasks(task_set="multivariation") == ["push_buttons", "tower"]
    cfg, _ = demos.parse_args(["--task", "tower", "--variations", "0,3", "--workers", "2", "--dense"])
    assert (cfg.task, cfg.variations, cfg.workers, cfg.dense, cfg.image_size) == ("tower", "0,3", 2, True, 128)
