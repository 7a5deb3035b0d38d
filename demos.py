"""demos.py: scripted macro-step experts, RLBench keyframe discovery, and demonstration datasets.

Hiveformer is trained by behavioural cloning on successful demonstrations (paper Sec. 4.4), each a
short sequence of macro-steps (Sec. 3: "key turning points in action trajectories where the gripper
changes its state or velocities of joints are close to zero"). This module

* drives a scripted expert per task of `sim.TASKS` (registry `EXPERTS`): it reads the privileged
  simulator state (`env.privileged()`) and emits the task's macro-steps through `env.step`, as
  RLBench's waypoint demos do (Sec. 5.1: 100 demos per task; 100 training variations for
  push_buttons and tower). Macro-steps per episode: reach_target 1 (onto the target);
  push_button 2 (above, press); push_buttons 3 per button minus 1 (above, press, back up; 2/5/8);
  tower 6 per cube minus 1 (above at travel height, grasp, up, over the target, place + open,
  up; 5/11/17);
* implements RLBench's keyframe rule, `keyframes(gripper_open, joint_velocities)` (as the
  authors' code applies it to RLBench demos), which turns a dense recording (a 10 Hz real-robot
  trajectory, or the sim's 20 Hz `--dense` recording) into keyframes, and `macro_steps()`, which
  also merges the runs of keyframes a move-then-gripper step leaves at one pose, so that it
  recovers the expert's steps;
* stores one compressed, atomically written `.npz` per episode and loads them back for training
  (`load_episode`, `EpisodeDataset`, `collate_episodes`); `generate()` is the idempotent,
  resumable, parallel producer that train.py calls. It heals a damaged dataset: an episode file
  that fails to decode (or differs from the CRC-32 metadata.json recorded) is regenerated, a
  damaged metadata.json rebuilt from the episodes, each with a `DataRepairWarning` naming the file;
  readers raise `EpisodeFileError` / `DatasetMetadataError` naming the file (and member), never a
  bare zlib / zipfile / JSON / numpy error. Its worker processes die with it (kill -9 included).

Commands
    python demos.py --task push_buttons --variations train --episodes-per-variation 10 --workers 2 --out data/
    python demos.py --task reach_target,push_button --episodes-per-variation 100 --out data/
    python demos.py --task-set 10tasks --episodes-per-variation 100 --out data/   # once sim has all 10
    python demos.py --task tower --variations 0,3,7 --verify          # generate, then replay every episode
    python demos.py --task push_buttons --dense --episodes-per-variation 2  # also store per-tick states
    python demos.py --expert-table --episodes 100                      # success table of every expert

Dataset layout (`out` = the dataset root, e.g. data/)
    <out>/<task>/metadata.json                    task, settings, code version, variation specs,
                                                  instructions, per-episode seeds, discarded attempts
                                                  and file CRC-32s, and a `sha256` of all that
                                                  (damage shows; read_metadata rebuilds it)
    <out>/<task>/<variation id>/episode_<n>.npz   one episode: T macro-steps
An episode file holds, for t = 1..T, the observation o_t seen before the t-th action and that action
(the target a_{t+1} of the paper's notation): `rgb` (T,K,H,W,3) uint8, `depth` (T,K,H,W) float32,
`gripper_pose` (T,7), `gripper_open` (T,), `joint_positions` (T,6), `intrinsics` (T,K,3,3),
`extrinsics` (T,K,4,4), `action` (T,8), and a JSON member `meta` (task, variation id and spec, seed,
attempt, instructions, image size, cameras, code version). load_episode adds `pcd` (T,K,H,W,3)
float32, recomputed from depth + intrinsics + extrinsics (pcd_from_depth; <= 2.4e-7 m from the
sim's own point cloud, tested) unless the file stores it explicitly.
With --dense it also holds `dense_gripper_open` (N,), `dense_joint_velocities` (N,6),
`dense_gripper_pose` (N,7), `dense_joint_positions` (N,6) and `dense_step_end` (T,): frame 0 is the
initial state, then one frame per 20 Hz control tick; `dense_step_end[t]` is the last frame of step t.

Seeds. Episode n of variation v is produced from the seed sequence
    demo_seed(v, n, attempt) = 1_000_000_000 + 1_000_000 * v + 100 * n + attempt,  attempt = 0, 1, ...
(v < 1000, n < 10_000, attempt < 100): an attempt whose expert fails is discarded, counted, and
retried with the next attempt. All demo seeds lie in [1e9, 2e9) (`DEMO_SEEDS`); evaluation must use
seeds outside it (`is_demo_seed` lets evaluate.py assert it). The sequence depends only on (v, n), so
the dataset is identical for any number of workers and across resumed runs (tested).

Deviations from the paper
* RLBench's demos come from its waypoint scripts + motion planner; ours from hand-written experts on
  the MuJoCo analogue tasks of sim.py. Both produce macro-steps directly; keyframes() /
  macro_steps() are for dense recordings (robot.py, `--dense`).
* keyframes(): RLBench's code reads frames i-2, i-1 with Python's negative indexing, so for i < 2 it
  compares against the *end* of the episode; we clamp to frame 0 (frames before the start are the
  start). Gripper values are binarised at 0.5 (RLBench's are already 0/1). macro_steps() is ours.
* The point cloud is stored as the depth it is computed from (6x smaller files); RLBench stores
  depth images too and computes point clouds from them.
* Files: the standard .npz format (np.load reads it), written by our own small zip writer only to
  choose the deflate level (ZLIB_LEVEL) and a sorted member order. Checked: np.savez_compressed does
  not embed the current time (Python's zipfile stamps entries opened by name 1980-01-01), and neither
  does ours, so the same seed gives a byte-identical file (tested).
* A damaged metadata.json is rebuilt from the episode files, which record image size, cameras and
  dense recording but not where sim.py's shoulder cameras stood: the rebuild assumes sim.py's
  current ones (an intact metadata.json is what refuses a cache made with other camera poses).
"""
from __future__ import annotations

import os

# MUJOCO_GL: sim.py sets the platform default (sim.set_default_mujoco_gl) before it imports mujoco
# before torch: idle OpenMP threads sleep, not spin (docs/results.md, "Threads")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import concurrent.futures
import ctypes
import functools
import hashlib
import io
import json
import math
import multiprocessing
import re
import signal
import subprocess
import sys
import threading
import time
import warnings
import zipfile
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

import sim

try:  # advisory locks keep two concurrent generate() calls off the same dataset: POSIX flock ...
    import fcntl
except ImportError:
    fcntl = None
try:  # ... or, on Windows, a byte-range lock on the lock file's first byte
    import msvcrt
except ImportError:
    msvcrt = None

REPO = Path(__file__).resolve().parent
EPISODE_FORMAT = 1  # bump when the episode file layout changes
ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed zip timestamp: identical episodes -> identical bytes
ZLIB_LEVEL = 6  # deflate level (zlib's default): 14% smaller than 1 for +0.06 s per 8-step 128x128 episode


# ----------------------------------------------------------------------------------------------
# Seeds: demos and evaluation never share an episode
# ----------------------------------------------------------------------------------------------
DEMO_SEEDS = (1_000_000_000, 2_000_000_000)  # [lo, hi): every demo seed, all tasks and variations
MAX_ATTEMPTS = 100  # expert attempts per episode before generation gives up


def demo_seed(variation: int, n: int, attempt: int = 0) -> int:
    """Seed of attempt `attempt` of demo episode n of variation id `variation` (module docstring)."""
    if not (0 <= variation < 1000 and 0 <= n < 10_000 and 0 <= attempt < MAX_ATTEMPTS):
        raise ValueError(f"demo_seed: need 0 <= variation < 1000, 0 <= n < 10000, 0 <= attempt < "
                         f"{MAX_ATTEMPTS}; got variation={variation}, n={n}, attempt={attempt}")
    return DEMO_SEEDS[0] + 1_000_000 * variation + 100 * n + attempt


def is_demo_seed(seed: int) -> bool:
    """True when `seed` may be used by a demonstration (evaluation must avoid these)."""
    return DEMO_SEEDS[0] <= int(seed) < DEMO_SEEDS[1]


# ----------------------------------------------------------------------------------------------
# Keyframes: RLBench's macro-step rule (its keypoint discovery, as the authors' code uses it)
# ----------------------------------------------------------------------------------------------
def keyframes(gripper_open: Sequence[float] | np.ndarray, joint_velocities: Sequence | np.ndarray,
              stop_delta: float = 0.1, stop_buffer: int = 4) -> list[int]:
    """Indices of the keyframes (macro-step ends) of a dense trajectory, RLBench's rule.

    gripper_open (N,) 1 = open, 0 = closed (binarised at 0.5); joint_velocities (N, J).
    Frame 0 is the initial observation and never a keyframe. Frame i is a keyframe when
      * the gripper state changes (g_i != g_{i-1}), or
      * the arm stops: every |joint velocity| <= stop_delta, the gripper state is the same over
        frames i-2..i+1 (clamped at 0; this excludes the last two frames), and no stop was
        detected in the previous `stop_buffer` frames (a stop at i blocks stops at i+1..i+4), or
      * i is the last frame.
    Finally, when the last two keyframes are adjacent frames, the second-to-last is dropped.
    """
    g = np.asarray(gripper_open, dtype=np.float64).reshape(-1)  # (N,)
    v = np.asarray(joint_velocities, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] != g.shape[0]:
        raise ValueError(f"keyframes: gripper_open has shape {np.shape(gripper_open)} and "
                         f"joint_velocities {np.shape(joint_velocities)}; need (N,) and (N, J)")
    if not (np.all(np.isfinite(g)) and np.all(np.isfinite(v))):
        raise ValueError("keyframes: gripper_open / joint_velocities contain NaN or inf")
    closed = g <= 0.5  # (N,) binarised gripper state
    n = len(closed)
    keys: list[int] = []
    buffer = 0  # frames left during which a new stop is ignored
    for i in range(n):
        window = closed[max(i - 2, 0): i + 2]  # frames i-2..i+1
        gripper_steady = i <= n - 3 and bool(np.all(window == closed[i]))
        small_velocity = bool(np.all(np.abs(v[i]) <= stop_delta))
        stopped = buffer <= 0 and small_velocity and gripper_steady
        buffer = stop_buffer if stopped else buffer - 1
        changed = i > 0 and closed[i] != closed[i - 1]
        if i > 0 and (changed or stopped or i == n - 1):
            keys.append(i)
    if len(keys) > 1 and keys[-1] - 1 == keys[-2]:
        keys.pop(-2)
    return keys


def macro_steps(gripper_open: np.ndarray, joint_velocities: np.ndarray, gripper_pose: np.ndarray,
                pos_tol: float = 0.005, rot_tol_deg: float = 3.0) -> list[int]:
    """keyframes(), then each run of consecutive keyframes at the same TCP pose (within pos_tol
    metres and rot_tol_deg degrees of the run's previous one) is merged into its last keyframe.

    Why: a move-then-gripper macro-step gives RLBench's rule up to three keyframes at one pose
    (the arm stops with the old gripper state, the gripper state flips, the arm is still stopped
    after the flip); merged, they are the one macro-step "go there, then open/close". This is our
    addition, not RLBench's. gripper_pose (N, 7) xyz + xyzw."""
    pose = np.asarray(gripper_pose, np.float64)
    if pose.ndim != 2 or pose.shape[1] != 7 or len(pose) != len(np.asarray(gripper_open).reshape(-1)):
        raise ValueError(f"macro_steps: gripper_pose has shape {pose.shape}; need (N, 7) with N = len(gripper_open)")
    merged: list[int] = []
    for k in keyframes(gripper_open, joint_velocities):
        if merged and _same_pose(pose[merged[-1]], pose[k], pos_tol, rot_tol_deg):
            merged[-1] = k
        else:
            merged.append(k)
    return merged


def _same_pose(a: np.ndarray, b: np.ndarray, pos_tol: float, rot_tol_deg: float) -> bool:
    cos_half = min(1.0, abs(float(np.dot(a[3:], b[3:]) / (np.linalg.norm(a[3:]) * np.linalg.norm(b[3:])))))
    return bool(np.linalg.norm(a[:3] - b[:3]) <= pos_tol and math.degrees(2 * math.acos(cos_half)) <= rot_tol_deg)


# ----------------------------------------------------------------------------------------------
# Episode files: deterministic .npz, atomic writes, loud errors
# ----------------------------------------------------------------------------------------------
class EpisodeFileError(ValueError):
    """An episode file is truncated, corrupted, misplaced, or not an episode file. The message
    names the file (and the damaged member); `path` and `why` hold its two parts."""

    def __init__(self, message: str, path: str | Path | None = None, why: str | None = None):
        super().__init__(message)
        self.path = None if path is None else Path(path)
        self.why = message if why is None else why


class DatasetMetadataError(ValueError):
    """A dataset's metadata.json is damaged (raised to a caller: and it cannot be rebuilt)."""


class DataRepairWarning(UserWarning):
    """A damaged dataset file was found: the episode is regenerated, or metadata.json rebuilt."""


def _warn(message: str) -> None:
    warnings.warn(message, DataRepairWarning, stacklevel=3)


STEP_KEYS = ("rgb", "pcd", "gripper_pose", "gripper_open", "joint_positions", "intrinsics",
             "extrinsics", "action")  # per-step arrays every episode has, leading dimension T
OPTIONAL_STEP_KEYS = ("depth",)
DENSE_KEYS = ("dense_gripper_open", "dense_joint_velocities", "dense_gripper_pose",
              "dense_joint_positions", "dense_step_end")
EPISODE_FIELDS = ("episode", "seed", "attempt", "n_steps", "discarded")  # JSON fields metadata.json lists
REPAIR_HINT = ("Rerun the demos.py (or train.py) command that made this dataset: it regenerates damaged "
               "episodes and keeps intact ones (a real-robot recording must be recorded again)")


def _write_bytes(path: str | Path, data: bytes) -> None:
    """`data` to `path` with the project's one atomic writer (sim.atomic_write)."""
    sim.atomic_write(path, lambda p: p.write_bytes(data))


def pcd_from_depth(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """World-frame point cloud of planar depth images (Sec. 3: "obtained by projecting a single
    channel depth image ... using known camera intrinsics and extrinsics"), OpenCV pinhole:
    p_cam = z * ((u - cx) / fx, (v - cy) / fy, 1), p_world = R p_cam + t.
    depth (..., H, W), intrinsics (..., 3, 3), extrinsics (..., 4, 4) camera-to-world
    -> (..., H, W, 3) float32 (computed in float64)."""
    z = np.asarray(depth, np.float64)  # (...,H,W)
    k = np.asarray(intrinsics, np.float64)[..., None, None, :, :]  # (...,1,1,3,3)
    e = np.asarray(extrinsics, np.float64)[..., None, None, :, :]  # (...,1,1,4,4)
    h, w = z.shape[-2:]
    u = np.arange(w, dtype=np.float64)  # (W,) pixel column
    v = np.arange(h, dtype=np.float64)[:, None]  # (H,1) pixel row
    x = (u - k[..., 0, 2]) / k[..., 0, 0] * z  # (...,H,W) camera frame
    y = (v - k[..., 1, 2]) / k[..., 1, 1] * z  # (...,H,W)
    world = np.empty(z.shape + (3,), np.float32)  # (...,H,W,3)
    for i in range(3):  # row i of [R | t] applied to (x, y, z, 1)
        world[..., i] = e[..., i, 0] * x + e[..., i, 1] * y + e[..., i, 2] * z + e[..., i, 3]
    return world


PCD_TOL = 1e-5  # metres: a stored pcd this close to pcd_from_depth(depth, ...) is not stored


def episode_bytes(episode: dict[str, Any]) -> bytes:
    """Serialise an episode (arrays + JSON-able fields) to .npz bytes, deterministically.

    Arrays become `<key>.npy` members (sorted by name, fixed timestamp, deflate level ZLIB_LEVEL);
    every non-array field goes into the JSON member `meta.npy` (uint8 bytes). np.load reads it.
    When the episode has `depth` and its `pcd` is pcd_from_depth(depth, intrinsics, extrinsics)
    (within PCD_TOL), the pcd is not stored: load_episode recomputes it (the float point cloud
    compresses badly, 2.6 of the 2.7 MB of a 6-step 128x128 episode; depth compresses ~6x)."""
    arrays = {k: np.ascontiguousarray(v) for k, v in episode.items() if isinstance(v, np.ndarray)}
    meta = {k: v for k, v in episode.items() if not isinstance(v, np.ndarray)}
    meta["pcd_from_depth"] = False
    if "pcd" in arrays and "depth" in arrays:
        derived = pcd_from_depth(arrays["depth"], arrays["intrinsics"], arrays["extrinsics"])
        if np.allclose(derived, arrays["pcd"], rtol=0.0, atol=PCD_TOL):
            del arrays["pcd"]
            meta["pcd_from_depth"] = True
    meta_json = json.dumps(meta, sort_keys=True).encode()
    arrays["meta"] = np.frombuffer(meta_json, dtype=np.uint8)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for key in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, arrays[key], allow_pickle=False)
            info = zipfile.ZipInfo(key + ".npy", date_time=ZIP_DATE)
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue(), compress_type=zipfile.ZIP_DEFLATED,
                        compresslevel=ZLIB_LEVEL)
    return buf.getvalue()


def save_episode(path: str | Path, episode: dict[str, Any]) -> None:
    """Atomically write one episode (see episode_bytes for the format)."""
    _write_bytes(path, episode_bytes(episode))


def _bad_file(path: Path, why: str) -> EpisodeFileError:
    return EpisodeFileError(f"{path}: {why}. {REPAIR_HINT}.", path, why)


def _members(path: Path, f: BinaryIO, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Decode the .npy members `names` (default: every member) of the open episode file `f`.
    zipfile checks each member's CRC-32; any failure (zlib.error, bad CRC, bad header, EOF, a bad
    .npy header, ...) raises EpisodeFileError naming the file and the member."""
    try:
        zf = zipfile.ZipFile(f)
    except Exception as e:  # BadZipFile, or the struct / unicode / value errors of a damaged directory
        raise _bad_file(path, f"unreadable zip directory ({type(e).__name__}: {e})") from e
    out: dict[str, np.ndarray] = {}
    with zf:
        infos = {i.filename: i for i in zf.infolist()}
        for name in (list(infos) if names is None else [n for n in names if n in infos]):
            try:
                arr = np.lib.format.read_array(io.BytesIO(zf.read(infos[name])), allow_pickle=False)
            except Exception as e:  # the file's bytes are all read already: any error is damage
                raise _bad_file(path, f"member {name!r} is damaged ({type(e).__name__}: {e})") from e
            out[name.removesuffix(".npy")] = arr
    return out


def _meta_of(path: Path, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Pop and parse the JSON member `meta` of decoded episode arrays."""
    if "meta" not in arrays:
        raise _bad_file(path, "no 'meta.npy' member")
    try:
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (ValueError, UnicodeDecodeError, RecursionError) as e:
        raise _bad_file(path, f"member 'meta.npy' is not valid JSON ({type(e).__name__}: {e})") from e
    if not isinstance(meta, dict):
        raise _bad_file(path, f"member 'meta.npy' holds a JSON {type(meta).__name__}, not an object")
    return meta


def _check_arrays(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """The per-step arrays an episode needs are there and agree on T (= meta n_steps if given)."""
    needed = [k for k in STEP_KEYS if k != "pcd" or not meta.get("pcd_from_depth")]
    missing = [k for k in needed if k not in arrays]
    if missing:
        raise _bad_file(path, f"missing arrays {missing}")
    if meta.get("pcd_from_depth") and "depth" not in arrays:
        raise _bad_file(path, "its pcd is stored as depth, but the depth array is missing")
    lengths = {k: (np.shape(arrays[k]) or (None,))[0] for k in STEP_KEYS + OPTIONAL_STEP_KEYS if k in arrays}
    if "n_steps" in meta:
        lengths["meta n_steps"] = meta["n_steps"]
    if len(set(lengths.values())) != 1:
        raise _bad_file(path, f"per-step arrays disagree on the number of steps: {lengths}")


def read_episode_meta(path: str | Path) -> dict[str, Any]:
    """Only the JSON fields of an episode file (fast: decompresses the small `meta` member only).
    Raises EpisodeFileError naming the file when that member or the zip directory is damaged."""
    path = Path(path)
    with open(path, "rb") as f:  # OSErrors (missing, permissions) keep their own message
        return _meta_of(path, _members(path, f, ["meta.npy"]))


def check_episode(path: str | Path) -> dict[str, Any]:
    """Decode every member of an episode file (each CRC-checked) and check its arrays; return its
    JSON fields. Raises EpisodeFileError naming the file and the damaged member."""
    path = Path(path)
    with open(path, "rb") as f:
        arrays = _members(path, f)
    meta = _meta_of(path, arrays)
    _check_arrays(path, arrays, meta)
    return meta


def load_episode(path: str | Path) -> dict[str, Any]:
    """Load one episode: per-step arrays of length T (module docstring) + task, variation,
    variation_spec, seed, instructions, ... Raises EpisodeFileError naming the file (and the
    member) when it is truncated, corrupted (zip CRC, deflate stream), or lacks the episode arrays;
    never a bare zlib / zipfile / numpy / JSON error."""
    path = Path(path)
    with open(path, "rb") as f:
        episode: dict[str, Any] = _members(path, f)
    meta = _meta_of(path, episode)
    _check_arrays(path, episode, meta)
    if meta.pop("pcd_from_depth", False):
        episode["pcd"] = pcd_from_depth(episode["depth"], episode["intrinsics"], episode["extrinsics"])
    episode.update(meta)
    return episode


# ----------------------------------------------------------------------------------------------
# Scripted experts
# ----------------------------------------------------------------------------------------------
# An expert is a generator `expert(env, rng)` that yields macro-step actions (8 floats, world frame:
# xyz, quaternion xyzw, gripper_open). run_expert() sends each one to env.step, so the code after a
# `yield` sees the state the action produced (closed loop through env.privileged()). Register one
# with @expert("task_name"). Keep the steps few and the same for every episode of a task: a policy
# imitates them from the observation and history alone.
Expert = Callable[[Any, np.random.Generator], Iterator[np.ndarray]]
EXPERTS: dict[str, Expert] = {}


def expert(task: str) -> Callable[[Expert], Expert]:
    """Decorator registering a scripted expert for `task` in EXPERTS."""
    def register(fn: Expert) -> Expert:
        EXPERTS[task] = fn
        return fn
    return register


def act(xyz: Sequence[float], quat: Sequence[float] | None = None, gripper_open: float = 1.0) -> np.ndarray:
    """One macro-step action: target TCP position xyz, orientation quaternion xyzw (default: the
    gripper pointing down, sim.DOWN_QUAT), gripper state (1 open, 0 closed)."""
    quat = sim.DOWN_QUAT if quat is None else quat
    return np.concatenate([np.asarray(xyz, np.float64), np.asarray(quat, np.float64),
                           [float(gripper_open)]]).astype(np.float32)


OPEN, CLOSED = 1.0, 0.0
FINGER_BELOW_TCP = 0.015  # the fingertips reach this far below the TCP (sim.py's gripper)


def down_yaw(yaw: float) -> np.ndarray:
    """xyzw quaternion of the gripper pointing down, turned by `yaw` about world z:
    q = Rz(yaw) * DOWN_QUAT with DOWN_QUAT = (1, 0, 0, 0)."""
    return np.array([math.cos(yaw / 2), math.sin(yaw / 2), 0.0, 0.0])


def yaw_of(quat_xyzw: Sequence[float]) -> float:
    """Rotation about world z of an (upright) object, reduced modulo 90 degrees to [-45, 45)
    (a cube looks the same every quarter turn)."""
    return (heading(quat_xyzw) + math.pi / 4) % (math.pi / 2) - math.pi / 4


@expert("reach_target")
def reach_target_expert(env, rng):
    """1 step: the TCP onto the red sphere's centre."""
    yield act(env.privileged()["target"]["pos"], gripper_open=OPEN)


def _above(button: dict) -> np.ndarray:
    """Pre-press pose: the closed fingertips 5 cm above the button's cap."""
    return act(np.asarray(button["pos"], np.float64) + [0, 0, FINGER_BELOW_TCP + 0.05], gripper_open=CLOSED)


def _press(button: dict) -> np.ndarray:
    """Press pose: the fingertips 8 mm below the cap top (a press needs > 3 mm of the 12 mm travel)."""
    return act(np.asarray(button["pos"], np.float64) + [0, 0, FINGER_BELOW_TCP - 0.008], gripper_open=CLOSED)


@expert("push_button")
def push_button_expert(env, rng):
    """2 steps: above the button (closing the gripper), press (the episode succeeds there)."""
    button = env.privileged()["buttons"][0]
    yield _above(button)
    yield _press(button)


@expert("push_buttons")
def push_buttons_expert(env, rng):
    """3 steps per target colour in the instructed order, the last one without the retreat:
    above that button, press, back up above it. The straight retreat matters: sliding sideways
    off a pressed cap can press it a second time ("wrong_order")."""
    p = env.privileged()
    by_colour = {b["colour"]: b for b in p["buttons"]}
    for i, colour in enumerate(p["targets"]):
        yield _above(by_colour[colour])
        yield _press(by_colour[colour])
        if i < len(p["targets"]) - 1:
            yield _above(by_colour[colour])


TOWER_TRAVEL_Z = 0.24  # TCP height of every sideways move in tower: a held cube clears a 3-cube tower


@expert("tower")
def tower_expert(env, rng):
    """6 steps per cube, bottom to top (the last cube skips the retreat): above the cube at travel
    height (open, turned to the cube's yaw), down to its centre + close (grasp), back up, over the
    target, down onto the tower + open, back up. Every sideways move happens at TOWER_TRAVEL_Z, so
    the open fingers never sweep the tower or the other cubes."""
    p = env.privileged()
    target = np.asarray(p["target"]["pos"], np.float64)
    edge = p["blocks"][0]["size"]
    for level, colour in enumerate(p["order"]):
        block = next(b for b in env.privileged()["blocks"] if b["colour"] == colour)
        centre, q = np.asarray(block["pos"], np.float64), down_yaw(yaw_of(block["quat"]))
        above_cube = np.array([centre[0], centre[1], TOWER_TRAVEL_Z])
        above_tower = np.array([target[0], target[1], TOWER_TRAVEL_Z])
        place = np.array([target[0], target[1], edge / 2 + edge * level + 0.005])  # 5 mm above rest
        yield act(above_cube, q, OPEN)
        yield act(centre, q, CLOSED)
        yield act(above_cube, q, CLOSED)
        yield act(above_tower, q, CLOSED)
        yield act(place, q, OPEN)
        if level < len(p["order"]) - 1:
            yield act(above_tower, q, OPEN)


# --- the single-variation tabletop tasks (sim.py: pick_and_lift ... turn_tap) --------------------
def heading(quat_xyzw: Sequence[float]) -> float:
    """Rotation about world z of an upright body's x axis, in (-pi, pi]."""
    x, y, z, w = quat_xyzw
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def half_turn(yaw: float) -> float:
    """yaw reduced modulo 180 degrees to [-90, 90): a parallel gripper is the same turned by 180."""
    return (yaw + math.pi / 2) % math.pi - math.pi / 2


def forward_yaw(yaw: float) -> np.ndarray:
    """xyzw quaternion of the gripper pointing horizontally along (cos yaw, sin yaw, 0), fingers
    closing horizontally, tilted up by 90 deg from the down pose: q = Rz(yaw) * Ry(-90 deg) * DOWN.
    (The same pose rolled by 180 deg is 180 deg away from DOWN_QUAT: the IK's rotation error is then
    ill-defined and its solutions erratic.)"""
    c, s, r = math.cos(yaw / 2), math.sin(yaw / 2), math.sqrt(0.5)
    # wxyz: (c, 0, 0, s) * (0, r, 0, r) = (-s r, c r, s r, c r)
    return np.array([c * r, s * r, c * r, -s * r])


@expert("pick_and_lift")
def pick_and_lift_expert(env, rng):
    """3 steps, the gripper pointing down with no turn (rotation-invariant): above the red cube,
    down to its centre + close, up into the target sphere."""
    p = env.privileged()
    cube = np.asarray(p["cubes"][0]["pos"], np.float64)
    yield act(cube + [0, 0, 0.1], gripper_open=OPEN)
    yield act(cube, gripper_open=CLOSED)
    yield act(p["target"]["pos"], gripper_open=CLOSED)


@expert("pick_up_cup")
def pick_up_cup_expert(env, rng):
    """3 steps, a body grasp: above the red cup, fingers around its body at half height + close,
    lift by 15 cm."""
    cup = env.privileged()["cups"][0]
    grasp = np.asarray(cup["pos"], np.float64) + [0, 0, cup["height"] / 2]
    yield act(grasp + [0, 0, 0.1], gripper_open=OPEN)
    yield act(grasp, gripper_open=CLOSED)
    yield act(grasp + [0, 0, 0.15], gripper_open=CLOSED)


@expert("slide_block_to_target")
def slide_block_to_target_expert(env, rng):
    """3 steps with the closed gripper, its flat finger ends turned to the block face that looks at
    the target: above a point behind the block (on the line target -> block), down to 2 cm above the
    table, push along the line until the block's centre is on the target's."""
    p = env.privileged()
    block, target = np.asarray(p["block"]["pos"], np.float64), np.asarray(p["target"]["pos"], np.float64)
    u = (target - block)[:2] / np.linalg.norm((target - block)[:2])
    face = yaw_of(p["block"]["quat"])  # the block face normal closest to the push direction, mod 90 deg
    face += math.pi / 2 * round((math.atan2(u[1], u[0]) - face) / (math.pi / 2))
    q = down_yaw(face)  # the fingers' flat ends (normal: gripper x) flush with that face
    reach = p["block"]["size"][0] + 0.012  # block half edge + the fingers' half width
    start = np.array([*(block[:2] - u * (reach + 0.01)), 0.02])  # 1 cm behind: no impact when the push starts
    end = np.array([*(target[:2] - u * reach), 0.02])
    yield act(start + [0, 0, 0.06], q, CLOSED)
    yield act(start, q, CLOSED)
    yield act(end, q, CLOSED)


@expert("put_knife_on_chopping_board")
def put_knife_on_chopping_board_expert(env, rng):
    """5 steps: above the handle (turned to the knife), down until the fingertips are 4 mm above the
    table + close, lift, over the board with the knife turned along the board (the turn of at most
    90 deg that aligns it), down until the knife is 5 mm above the board + open."""
    p = env.privileged()
    knife = p["knife"]
    handle = np.asarray(knife["handle"], np.float64)
    q = down_yaw(half_turn(heading(knife["quat"])))
    yield act(handle + [0, 0, 0.08], q, OPEN)
    yield act(handle + [0, 0, 0.008], q, CLOSED)
    yield act(handle + [0, 0, 0.12], q, CLOSED)
    # Where the held knife must go: its extent centre on the board's centre, along the board.
    p = env.privileged()
    knife, board = p["knife"], p["board"]
    yaw_k, yaw_b = heading(knife["quat"]), heading(board["quat"])
    yaw = yaw_b + math.pi * round((yaw_k - yaw_b) / math.pi)  # the board axis direction closest to the knife's
    R_goal = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    mid = 0.5 * (knife["tip"] + knife["end"]) - knife["pos"]  # origin -> extent centre (world)
    origin = np.asarray(board["pos"], np.float64) - R_goal @ (sim.quat_to_matrix(knife["quat"]).T @ mid)
    origin[2] = board["pos"][2] + knife["handle_size"][2] + 0.005
    R_k, R_t = sim.quat_to_matrix(knife["quat"]), sim.quat_to_matrix(p["tcp_pose"][3:])
    tcp = origin + R_goal @ (R_k.T @ (p["tcp_pose"][:3] - knife["pos"]))  # keep the grasp: T_goal T_knife^-1 T_tcp
    q_goal = sim.matrix_to_quat(R_goal @ R_k.T @ R_t)
    yield act(tcp + [0, 0, 0.1], q_goal, CLOSED)
    yield act(tcp, q_goal, OPEN)


@expert("put_money_in_safe")
def put_money_in_safe_expert(env, rng):
    """6 steps, the gripper pointing horizontally: 15 cm above the money's rear end on its stand
    (open, pointing along the money), down until the fingers hold its last 2.5 cm + close, 4 cm up,
    21 cm in front of the safe's upper compartment (pointing into the safe), in until the money's
    rear is 3 cm inside, open (it drops 1 cm onto the shelf)."""
    p = env.privileged()
    money, safe = p["money"], p["safe"]
    yaw = heading(money["quat"])
    u = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    grasp = np.asarray(money["pos"], np.float64) - u * (money["size"][0] - 0.01)
    yield act(grasp + [0, 0, 0.15], forward_yaw(yaw), OPEN)
    yield act(grasp, forward_yaw(yaw), CLOSED)
    yield act(grasp + [0, 0, 0.04], forward_yaw(yaw), CLOSED)
    axis = np.asarray(safe["axis"], np.float64)
    yaw_in = math.atan2(axis[1], axis[0])
    inside = np.asarray(safe["front"], np.float64) + 0.04 * axis + [0, 0, money["size"][2] + 0.01]
    yield act(inside - 0.21 * axis, forward_yaw(yaw_in), CLOSED)
    yield act(inside, forward_yaw(yaw_in), CLOSED)
    yield act(inside, forward_yaw(yaw_in), OPEN)


@expert("take_money_out_safe")
def take_money_out_safe_expert(env, rng):
    """4 steps, the gripper pointing horizontally along the money: 15 cm above a point 14 cm in front
    of its rear end (open; the hand turns horizontal clear of the safe's hood), down there, in until
    the fingers hold the money's last 2.5 cm + close, back out by 19 cm (and 1 cm up) with it."""
    money = env.privileged()["money"]
    yaw = heading(money["quat"])
    u = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    grasp = np.asarray(money["pos"], np.float64) - u * (money["size"][0] - 0.01)
    yield act(grasp - 0.14 * u + [0, 0, 0.15], forward_yaw(yaw), OPEN)
    yield act(grasp - 0.14 * u, forward_yaw(yaw), OPEN)
    yield act(grasp, forward_yaw(yaw), CLOSED)
    yield act(grasp - 0.19 * u + [0, 0, 0.01], forward_yaw(yaw), CLOSED)


@expert("stack_wine")
def stack_wine_expert(env, rng):
    """5 steps: above the bottle's neck, down to the neck + close, up by 10 cm (the bottom clears
    the rack's walls), over the middle slot, down until the bottle is 5 mm above the slot floor + open."""
    p = env.privileged()
    bottle, slot = p["bottle"], np.asarray(p["rack"]["slots"][1], np.float64)
    neck = np.asarray(bottle["neck"], np.float64)
    place = slot + [0, 0, neck[2] - bottle["pos"][2] + 0.005]
    yield act(neck + [0, 0, 0.08], gripper_open=OPEN)
    yield act(neck, gripper_open=CLOSED)
    yield act(neck + [0, 0, 0.1], gripper_open=CLOSED)
    yield act(place + [0, 0, 0.1], gripper_open=CLOSED)
    yield act(place, gripper_open=OPEN)


@expert("take_umbrella_out_of_umbrella_stand")
def take_umbrella_out_expert(env, rng):
    """4 steps: above the handle, down until the fingertips are 1.2 cm above the stand's rim +
    close (on the 4 cm of handle above the rim), straight up by 9 cm, then by 18 cm."""
    p = env.privileged()
    grasp = np.asarray(p["umbrella"]["handle"], np.float64)
    grasp[2] = p["stand"]["rim"] + FINGER_BELOW_TCP + 0.012
    yield act(grasp + [0, 0, 0.08], gripper_open=OPEN)
    yield act(grasp, gripper_open=CLOSED)
    for dz in (0.09, 0.18):
        yield act(grasp + [0, 0, dz], gripper_open=CLOSED)


@expert("open_drawer")
def open_drawer_expert(env, rng):
    """4 steps, turned to the cabinet: above the handle, down to the bar + close (the fingers
    close on its ends), pull along the slide by 8 cm, then by 16 cm."""
    p = env.privileged()
    handle, axis = np.asarray(p["handle"]["pos"], np.float64), np.asarray(p["axis"], np.float64)
    q = down_yaw(half_turn(heading(p["handle"]["quat"])))
    yield act(handle + [0, 0, 0.08], q, OPEN)
    yield act(handle, q, CLOSED)
    yield act(handle + 0.08 * axis, q, CLOSED)
    yield act(handle + 0.16 * axis, q, CLOSED)


@expert("close_drawer")
def close_drawer_expert(env, rng):
    """3 steps with the closed gripper, turned to the cabinet: above a point 3 cm in front of the
    open drawer's face, 7 cm beside the handle, near the top of the face; down there; push along
    the slide until the fingers are 2 mm past the closed face."""
    p = env.privileged()
    axis = np.asarray(p["axis"], np.float64)
    yaw = heading(p["cabinet"]["quat"])
    side = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    face = np.asarray(p["cabinet"]["front"], np.float64) + side * 0.07
    face[2] = 0.115
    q = down_yaw(half_turn(yaw))
    start = face + axis * (p["drawer"]["opening"] + 0.03)
    yield act(start + [0, 0, 0.08], q, CLOSED)
    yield act(start, q, CLOSED)
    yield act(face + axis * 0.01, q, CLOSED)


@expert("turn_tap")
def turn_tap_expert(env, rng):
    """3 steps: above the knob, down + close on it, screw the gripper by +90 deg about its own axis."""
    knob = env.privileged()["knob"]
    pos, yaw = np.asarray(knob["pos"], np.float64), half_turn(heading(knob["quat"]))
    yield act(pos + [0, 0, 0.08], down_yaw(yaw), OPEN)
    yield act(pos, down_yaw(yaw), CLOSED)
    yield act(pos, down_yaw(yaw + math.pi / 2), CLOSED)


# ----------------------------------------------------------------------------------------------
# Running an expert: one episode
# ----------------------------------------------------------------------------------------------
@dataclass
class Rollout:
    """What run_expert returns: the recorded macro-steps and how the episode ended."""
    observations: list[dict]  # o_1..o_T, the observation before each action
    actions: list[np.ndarray]  # a_1..a_T (the paper's targets a_2..a_{T+1}), (8,) float32 each
    info: dict  # the last info returned by the env (success, failure, instructions, variation)
    dense: list[dict] = field(default_factory=list)  # per macro-step info["dense"] (record_dense envs)
    initial_obs: dict | None = None  # the reset observation (starts the dense trajectory)

    @property
    def success(self) -> bool:
        return bool(self.info.get("success", False))

    @property
    def failure(self) -> str:
        if self.success:
            return ""
        return str(self.info.get("failure") or "expert_incomplete")


def run_expert(env, task: str, seed: int, variation: int | dict = 0) -> Rollout:
    """Reset `env` with (seed, variation) and let EXPERTS[task] act until the episode ends."""
    if task not in EXPERTS:
        raise KeyError(f"no expert for task {task!r}; experts exist for {sorted(EXPERTS)}")
    obs, info = env.reset(seed=int(seed), options={"variation": variation})
    rollout = Rollout(observations=[], actions=[], info=info, initial_obs=obs)
    rng = np.random.default_rng(seed)
    for action in EXPERTS[task](env, rng):
        action = np.asarray(action, np.float32).reshape(8)
        rollout.observations.append(obs)
        rollout.actions.append(action)
        obs, reward, terminated, truncated, info = env.step(action)
        rollout.info = info
        if "dense" in info:
            rollout.dense.append(info["dense"])
        if terminated or truncated:
            break
    return rollout


def episode_from_rollout(rollout: Rollout, meta: dict[str, Any]) -> dict[str, Any]:
    """Stack a successful rollout into the episode dict that save_episode writes."""
    obs = rollout.observations
    ep: dict[str, Any] = {
        "rgb": np.stack([o["rgb"] for o in obs]).astype(np.uint8),  # (T,K,H,W,3)
        "pcd": np.stack([o["pcd"] for o in obs]).astype(np.float32),  # (T,K,H,W,3)
        "depth": np.stack([o["depth"] for o in obs]).astype(np.float32),  # (T,K,H,W)
        "gripper_pose": np.stack([o["gripper_pose"] for o in obs]).astype(np.float32),  # (T,7)
        "gripper_open": np.array([o["gripper_open"] for o in obs], np.float32),  # (T,)
        "joint_positions": np.stack([o["joint_positions"] for o in obs]).astype(np.float32),  # (T,6)
        "intrinsics": np.stack([o["intrinsics"] for o in obs]).astype(np.float32),  # (T,K,3,3)
        "extrinsics": np.stack([o["extrinsics"] for o in obs]).astype(np.float32),  # (T,K,4,4)
        "action": np.stack(rollout.actions).astype(np.float32),  # (T,8)
    }
    if rollout.dense:
        ep.update(dense_trajectory(rollout))
    ep.update(meta)
    ep["n_steps"] = len(rollout.actions)
    ep["instructions"] = list(rollout.info["instructions"])
    ep["variation_spec"] = rollout.info["variation"]["spec"]
    return ep


def dense_trajectory(rollout: Rollout) -> dict[str, np.ndarray]:
    """Concatenate the per-tick records of all macro-steps, preceded by the initial state (frame 0,
    at rest). dense_step_end[t] = index of the last frame of macro-step t."""
    o0 = rollout.initial_obs
    frames = {"gripper_open": [np.array([o0["gripper_open"]], np.float32)],
              "joint_velocities": [np.zeros((1, 6), np.float32)],
              "gripper_pose": [np.asarray(o0["gripper_pose"], np.float32)[None]],
              "joint_positions": [np.asarray(o0["joint_positions"], np.float32)[None]]}
    ends, count = [], 1
    for d in rollout.dense:
        n_ticks = len(d["gripper_open"])
        frames["gripper_open"].append(np.asarray(d["gripper_open"], np.float32).reshape(n_ticks))
        for k in ("joint_velocities", "gripper_pose", "joint_positions"):
            frames[k].append(np.asarray(d[k], np.float32).reshape(n_ticks, -1))
        count += n_ticks
        ends.append(count - 1)
    out = {f"dense_{k}": np.concatenate(v) for k, v in frames.items()}  # (N,...) each
    out["dense_step_end"] = np.array(ends, np.int64)  # (T,)
    return out


# ----------------------------------------------------------------------------------------------
# Generation: jobs, workers, resume
# ----------------------------------------------------------------------------------------------
DATA_CODE = ("demos.py", "sim.py")  # the files that make the data (their version stamps every episode)


@functools.lru_cache(maxsize=None)
def code_version(paths: tuple[str, ...] = DATA_CODE) -> str:
    """The project's one code version: the git commit that last changed `paths` (the whole
    repository when empty), plus '+dirty' when a tracked one of them differs from it; 'unknown'
    without git. Episodes carry code_version() (DATA_CODE only: commits to other files do not
    change it, so regenerated episodes stay byte-identical); train.py's checkpoints carry
    code_version(()). Cached per process: a running process keeps the code it imported."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
    try:
        commit = git("log", "-1", "--format=%H", "--", *paths)
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", *paths)
        return (commit or "uncommitted") + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@dataclass(frozen=True)
class Job:
    """One episode to produce (picklable, sent to a worker process)."""
    task: str
    variation: int
    n: int  # episode index within the variation
    path: str  # final .npz path
    image_size: tuple[int, int]
    cameras: tuple[str, ...]
    dense: bool


_ENVS: dict[tuple, Any] = {}  # per-process env cache: one env per (task, image size, cameras, ...)


def _env_for(task: str, image_size: tuple[int, int], cameras: tuple[str, ...], dense: bool):
    key = (task, image_size, cameras, dense)
    if key not in _ENVS:
        _ENVS[key] = sim.make(task, image_size=image_size, cameras=cameras, render_depth=True,
                                 record_dense=dense)
    return _ENVS[key]


def episode_path(out: str | Path, task: str, variation: int, n: int) -> Path:
    return Path(out) / task / str(variation) / f"episode_{n}.npz"


def produce_episode(job: Job) -> dict[str, Any]:
    """Run the expert from the episode's seed sequence until it succeeds; write the episode.
    Returns {"path", "task", "entry": its metadata.json entry, "discarded": failure reasons}."""
    env = _env_for(job.task, job.image_size, job.cameras, job.dense)
    discarded: list[str] = []
    for attempt in range(MAX_ATTEMPTS):
        seed = demo_seed(job.variation, job.n, attempt)
        rollout = run_expert(env, job.task, seed, job.variation)
        if rollout.success:
            meta = {"format": EPISODE_FORMAT, "task": job.task, "variation": job.variation,
                    "episode": job.n, "seed": seed, "attempt": attempt, "discarded": discarded,
                    "image_size": list(job.image_size), "cameras": list(job.cameras),
                    "dense": job.dense, "code_version": code_version()}
            data = episode_bytes(episode_from_rollout(rollout, meta))
            _write_bytes(job.path, data)
            entry = {"file": f"{job.variation}/{Path(job.path).name}", "seed": seed, "attempt": attempt,
                     "n_steps": len(rollout.actions), "discarded": list(discarded),
                     "file_crc32": zlib.crc32(data)}  # what write_metadata lists (_episode_entry)
            return {"path": job.path, "task": job.task, "entry": entry, "discarded": discarded}
        discarded.append(rollout.failure)
    raise RuntimeError(f"{job.task} variation {job.variation} episode {job.n}: the expert failed "
                       f"{MAX_ATTEMPTS} attempts (seeds {demo_seed(job.variation, job.n, 0)}..): "
                       f"{dict(Counter(discarded))}")


def resolve_variations(task: str, variations: str | int | Sequence[int]) -> list[int]:
    """'train' | 'test' | 'all' | '0,3,7' | int | list of ints -> sorted list of variation ids."""
    if isinstance(variations, str) and variations in ("train", "test", "all"):
        return [int(v) for v in sim.variation_ids(task, variations)]
    if isinstance(variations, str):
        try:
            ids = [int(s) for s in variations.split(",") if s.strip()]
        except ValueError:
            raise ValueError(f"--variations {variations!r}: use train, test, all, or comma-separated ids")
    elif isinstance(variations, (int, np.integer)):
        ids = [int(variations)]
    else:
        ids = [int(v) for v in variations]
    valid = set(int(v) for v in sim.variation_ids(task, "all"))
    bad = [v for v in ids if v not in valid]
    if bad or not ids:
        raise ValueError(f"task {task}: variation ids {bad or ids} do not exist (valid: 0..{max(valid)})")
    return sorted(set(ids))


def resolve_tasks(task: str | Sequence[str] = "", task_set: str = "") -> list[str]:
    """A task name, comma list or list of names, or a task set name -> list of known task names."""
    if task_set:
        try:
            tasks = list(sim.TASK_SETS[task_set])
        except KeyError as e:  # sim names the set's missing tasks, or the known sets
            raise ValueError(e.args[0]) from None
    else:
        tasks = [t.strip() for t in task.split(",") if t.strip()] if isinstance(task, str) else list(task)
    for t in tasks:
        if t not in sim.TASKS:
            raise ValueError(f"unknown task {t!r}; known tasks: {sorted(sim.TASKS)}")
        if t not in EXPERTS:
            raise ValueError(f"task {t!r} has no scripted expert yet; experts: {sorted(EXPERTS)}")
    if not tasks:
        raise ValueError("no task given (--task NAME[,NAME] or --task-set NAME)")
    return tasks


def _is_complete(path: Path) -> bool:
    """An episode file that exists and decodes completely (every member CRC-checked). Atomic writes
    make a half-written final file impossible; this catches files damaged afterwards."""
    try:
        check_episode(path)
        return True
    except (FileNotFoundError, EpisodeFileError):
        return False


EPISODE_FILE = re.compile(r"episode_(\d+)\.npz")


def _episode_files(vdir: Path) -> list[tuple[int, Path]]:
    """(n, path) of the episode_<n>.npz files of a variation directory, by n."""
    found = [(int(m.group(1)), p) for p in vdir.iterdir() if (m := EPISODE_FILE.fullmatch(p.name))]
    return sorted(found)


def _variation_dirs(root: Path) -> list[tuple[int, Path]]:
    """(variation id, directory) of <root>/<task>/<id>/, by id."""
    if not root.is_dir():
        return []
    return sorted((int(d.name), d) for d in root.iterdir() if d.is_dir() and d.name.isdigit())


def _episode_entry(path: Path, task: str, variation: int, n: int, settings: dict,
                   expected_crc: int | None = None, strict: bool = False) -> tuple[dict | None, str | None]:
    """The metadata.json entry of one episode file, or (None, why it is unusable); (None, None)
    when it does not exist. A file whose CRC-32 (of all its bytes) is `expected_crc` (what an
    intact metadata.json recorded, or what this run wrote) was fully checked before: only its
    `meta` member is read. Any other file is decoded completely. strict (generate): a file whose
    bytes differ from `expected_crc` is unusable (it is regenerated, byte-identical to the original)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None, None
    crc = zlib.crc32(data)
    try:
        if crc == expected_crc:
            meta = _meta_of(path, _members(path, io.BytesIO(data), ["meta.npy"]))
        else:
            arrays = _members(path, io.BytesIO(data))
            meta = _meta_of(path, arrays)
            _check_arrays(path, arrays, meta)
    except EpisodeFileError as e:
        return None, f"{path}: {e.why}"
    where = (meta.get("task"), meta.get("variation"), meta.get("episode"))
    if where != (task, variation, n):
        return None, f"{path}: it holds task, variation, episode {where}, not {(task, variation, n)}"
    missing = [k for k in EPISODE_FIELDS if k not in meta]
    if missing:
        return None, f"{path}: its meta lacks the fields {missing}"
    other = {k: (meta[k], settings[k]) for k in ("image_size", "cameras", "dense")
             if k in meta and k in settings and meta[k] != settings[k]}
    if other:
        return None, f"{path}: it was made with other settings (file, dataset): {other}"
    if strict and expected_crc is not None and crc != expected_crc:
        return None, (f"{path}: its bytes changed since {METADATA} recorded them (CRC-32 {crc:08x}, "
                      f"recorded {expected_crc:08x})")
    return {"file": f"{variation}/{path.name}", "seed": meta["seed"], "attempt": meta["attempt"],
            "n_steps": meta["n_steps"], "discarded": list(meta["discarded"]), "file_crc32": crc}, None


class _Lock:
    """Exclusive advisory lock on <dataset>/.lock while generating or rebuilding: fcntl.flock on
    POSIX, msvcrt.locking of the file's first byte on Windows. wait=False raises BlockingIOError
    when another process holds it."""

    def __init__(self, path: Path, wait: bool = True):
        self.path, self.wait = path, wait

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = open(self.path, "a")
        try:
            if fcntl is not None:
                fcntl.flock(self.f, fcntl.LOCK_EX | (0 if self.wait else fcntl.LOCK_NB))
            elif msvcrt is not None:
                self._lock_windows()
        except BaseException:
            self.f.close()
            raise
        return self

    def _lock_windows(self) -> None:
        """msvcrt.locking(LK_NBLCK) fails at once when the byte is locked: retry while waiting."""
        while True:
            self.f.seek(0)
            try:
                msvcrt.locking(self.f.fileno(), msvcrt.LK_NBLCK, 1)
                return
            except OSError:
                if not self.wait:
                    raise BlockingIOError(f"{self.path} is locked by another process") from None
                time.sleep(0.2)

    def __exit__(self, *exc):
        if fcntl is not None:
            fcntl.flock(self.f, fcntl.LOCK_UN)
        elif msvcrt is not None:
            self.f.seek(0)
            msvcrt.locking(self.f.fileno(), msvcrt.LK_UNLCK, 1)
        self.f.close()


def _settings(image_size: tuple[int, int], cameras: Sequence[str], dense: bool) -> dict:
    """What makes two generated datasets incompatible: image size, cameras, dense recording, and
    where sim.py's shoulder cameras stand (a cache made before they moved must not be reused)."""
    shoulder = {"pos": [round(float(x), 6) for x in sim.SHOULDER_POS],
                "look": [round(float(x), 6) for x in sim.SHOULDER_LOOK],
                "fovy": float(sim.SHOULDER_FOVY)}
    return {"image_size": list(image_size), "cameras": list(cameras), "dense": bool(dense),
            "shoulder_cameras": shoulder}


METADATA = "metadata.json"


def metadata_bytes(meta: dict) -> bytes:
    """The bytes of a metadata.json: JSON with sorted keys, indent 1, plus a field `sha256`, the
    SHA-256 of the same serialisation without that field. Any damage to the file (a flipped digit
    in a seed that still parses) makes its bytes differ from metadata_bytes(its parsed content)."""
    body = {k: v for k, v in meta.items() if k != "sha256"}
    digest = hashlib.sha256(json.dumps(body, indent=1, sort_keys=True).encode()).hexdigest()
    return json.dumps({**body, "sha256": digest}, indent=1, sort_keys=True).encode()


def _load_metadata(path: Path) -> dict:
    """Parse a metadata.json and prove it intact (metadata_bytes). Raises FileNotFoundError, or
    DatasetMetadataError naming the file and what is wrong with it."""
    data = path.read_bytes()
    try:
        meta = json.loads(data.decode())
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise DatasetMetadataError(f"{path}: not valid JSON ({type(e).__name__}: {e})") from e
    if not isinstance(meta, dict) or not isinstance(meta.get("variations"), dict):
        raise DatasetMetadataError(f"{path}: not a dataset's metadata (no 'variations' object)")
    if "sha256" not in meta:
        raise DatasetMetadataError(f"{path}: no 'sha256' field (written by an older demos.py, or damaged)")
    if metadata_bytes(meta) != data:
        raise DatasetMetadataError(f"{path}: its content does not match its 'sha256' field (damaged)")
    return meta


def _recorded_crcs(meta: dict | None) -> dict[str, int]:
    """'<variation>/<file name>' -> the file CRC-32 an intact metadata.json recorded."""
    if not meta:
        return {}
    return {e["file"]: e["file_crc32"] for v in meta["variations"].values()
            for e in v.get("episodes", {}).values() if "file_crc32" in e}


def write_metadata(out: str | Path, task: str, settings: dict, verified: dict[str, dict] | None = None) -> dict:
    """Rebuild <out>/<task>/metadata.json from the episode files on disk (so it is right after any
    interrupted run or damage) and write it atomically (metadata_bytes). `verified`:
    '<variation>/<file name>' -> entry of the files the caller has just checked or written; the
    others are checked here (cheaply when an intact previous metadata.json recorded their CRC-32).
    A damaged episode file is left out, with a DataRepairWarning naming it."""
    root = Path(out) / task
    try:
        previous = _load_metadata(root / METADATA)
    except (FileNotFoundError, DatasetMetadataError):
        previous = None
    recorded, verified = _recorded_crcs(previous), verified or {}
    variations: dict[str, Any] = {}
    for vid, vdir in _variation_dirs(root):
        spec = sim.variation_spec(task, vid)
        episodes, discarded = {}, Counter()
        for n, f in _episode_files(vdir):
            rel = f"{vid}/{f.name}"
            entry = verified.get(rel)
            if entry is None:
                entry, problem = _episode_entry(f, task, vid, n, settings, recorded.get(rel))
                if entry is None:
                    if problem:
                        _warn(f"{problem}; it is left out of {root / METADATA}. {REPAIR_HINT}.")
                    continue
            episodes[str(n)] = entry
            discarded.update(entry["discarded"])
        variations[str(vid)] = {"spec": spec, "instructions": list(sim.instructions(task, spec)),
                                "episodes": episodes, "discarded": dict(discarded)}
    t = sim.TASKS[task]
    meta = {"format": EPISODE_FORMAT, "task": task, "category": t.category, "max_steps": int(t.max_steps),
            **settings, "code_version": code_version(),
            "seed_scheme": "seed = 1_000_000_000 + 1_000_000 * variation + 100 * episode + attempt",
            "variations": variations}
    data = metadata_bytes(meta)
    _write_bytes(root / METADATA, data)
    return json.loads(data)


def _settings_on_disk(out: Path, task: str) -> dict | None:
    """The settings the readable episode files of <out>/<task> record (image size, cameras, dense;
    plus sim.py's current shoulder cameras for episodes made by demos.py, which does not store them
    per episode), or None when there is no readable episode. Raises DatasetMetadataError when the
    episodes disagree."""
    found: dict[str, Path] = {}
    for vid, vdir in _variation_dirs(out / task):
        for n, f in _episode_files(vdir):
            try:
                m = read_episode_meta(f)
            except EpisodeFileError:
                continue
            if not all(k in m for k in ("image_size", "cameras", "dense")):
                continue
            key = json.dumps([m["image_size"], m["cameras"], bool(m["dense"]), "source" in m])
            found.setdefault(key, f)
    if len(found) > 1:
        raise DatasetMetadataError(f"{out / task}: its episodes were made with different settings "
                                   f"(image size, cameras, dense, recorded by robot.py): "
                                   f"{ {k: str(f) for k, f in found.items()} }")
    if not found:
        return None
    image_size, cameras, dense, recorded = json.loads(next(iter(found)))
    if recorded:
        return {"image_size": image_size, "cameras": cameras, "dense": dense}
    return _settings(tuple(image_size), cameras, dense)


def _metadata_for_update(out: Path, task: str) -> dict | None:
    """generate's view of an existing metadata.json: the parsed file, or None when there is none
    or it is damaged (then a DataRepairWarning: it is rebuilt from the episodes at the end)."""
    try:
        return _load_metadata(out / task / METADATA)
    except FileNotFoundError:
        return None
    except DatasetMetadataError as e:
        _warn(f"{e}; rebuilding it from the episode files")
        return None


def read_metadata(root: str | Path, task: str) -> dict:
    """<root>/<task>/metadata.json, proven intact (metadata_bytes). A damaged one is rebuilt from
    the episode files, atomically and under the dataset lock, with a DataRepairWarning naming it.
    Raises FileNotFoundError when there is none; DatasetMetadataError naming the file and the fix
    when it cannot be rebuilt (no readable episode, a generator holds the lock, read-only)."""
    root = Path(root)
    path = root / task / METADATA
    try:
        return _load_metadata(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such dataset metadata (generate it with "
                                f"`python demos.py --task {task} --out {root}`)") from None
    except DatasetMetadataError as e:
        damage = e
    _warn(f"{damage}; rebuilding it from the episode files")
    fix = (f"rerun the demos.py (or train.py) command that made it (`python demos.py --task {task} "
           f"--out {root} ...` rebuilds it), or delete {root / task} and generate it again")
    try:
        with _Lock(root / ".lock", wait=False):
            try:
                return _load_metadata(path)  # rebuilt by another process meanwhile
            except (FileNotFoundError, DatasetMetadataError):
                pass
            settings = _settings_on_disk(root, task)
            if settings is None:
                raise DatasetMetadataError(f"{damage}; it cannot be rebuilt: no readable episode file "
                                           f"under {root / task}. Regenerate the dataset: {fix}")
            return write_metadata(root, task, settings)
    except BlockingIOError:
        raise DatasetMetadataError(f"{damage}; another process (a demos.py generating this dataset?) "
                                   f"holds {root / '.lock'}: it rewrites metadata.json when it ends. "
                                   f"Rerun after it, or {fix}") from None
    except OSError as e:
        raise DatasetMetadataError(f"{damage}; it cannot be rebuilt here ({e}): {fix}") from e


def _check_settings(out: Path, task: str, settings: dict, old: dict | None) -> None:
    """Refuse to add to a dataset made with other settings (its metadata.json's, or, when that is
    missing or damaged, the ones its episode files record)."""
    meta_path = out / task / METADATA
    where = meta_path
    if old is None:
        old, where = _settings_on_disk(out, task), out / task
        if old is None:
            return
    diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
    if diff:
        raise ValueError(f"{where}: this dataset was generated with other settings "
                         f"(existing, requested): {diff}. Use another --out or delete {out / task}.")


def generate(task: str | Sequence[str], variations: str | int | Sequence[int] = "train",
             episodes_per_variation: int = 10, out: str | Path = "data",
             image_size: int | Sequence[int] = 128, cameras: Sequence[str] | None = None,
             workers: int = 1, dense: bool = False, progress: bool = True) -> Path:
    """Make sure <out>/<task>/<v>/episode_<n>.npz exists for every task, variation v and
    n < episodes_per_variation; generate only the missing ones (idempotent, resumable). Returns the
    dataset root `out` (what EpisodeDataset takes).

    Healing: an episode file that is damaged (any member fails to decode or its CRC), misplaced,
    or whose bytes differ from the CRC-32 metadata.json recorded is regenerated (the same seed
    gives the same bytes), and a damaged metadata.json is rebuilt from the episodes, each with a
    DataRepairWarning naming the file."""
    out = Path(out)
    cameras = tuple(sim.CAMERAS if cameras is None else
                    ([c.strip() for c in cameras.split(",")] if isinstance(cameras, str) else cameras))
    hw = sim.image_hw(image_size)
    settings = _settings(hw, cameras, dense)
    tasks = resolve_tasks(task)
    if episodes_per_variation < 1:
        raise ValueError(f"episodes_per_variation must be >= 1, got {episodes_per_variation}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    with _Lock(out / ".lock"):
        previous = {t: _metadata_for_update(out, t) for t in tasks}
        for t in tasks:
            _check_settings(out, t, settings, previous[t])
        jobs = []
        verified: dict[str, dict[str, dict]] = {t: {} for t in tasks}
        for t in tasks:
            recorded = _recorded_crcs(previous[t])
            for stale in (out / t).glob(".*.tmp"):  # a metadata.json write killed midway
                stale.unlink(missing_ok=True)
            for v in resolve_variations(t, variations):
                vdir = out / t / str(v)
                for stale in vdir.glob(".*.tmp"):  # left by a process killed mid-write
                    stale.unlink(missing_ok=True)
                for n in range(episodes_per_variation):
                    path = episode_path(out, t, v, n)
                    entry, problem = _episode_entry(path, t, v, n, settings, recorded.get(f"{v}/{path.name}"),
                                                    strict=True)
                    if entry is not None:
                        verified[t][entry["file"]] = entry
                        continue
                    if problem:
                        _warn(f"{problem}; regenerating it")
                    jobs.append(Job(t, v, n, str(path), hw, cameras, dense))
        for result in _run_jobs(jobs, workers, progress):
            verified[result["task"]][result["entry"]["file"]] = result["entry"]
        for t in tasks:
            write_metadata(out, t, settings, verified[t])
    return out


PARENT_POLL_S = 0.5  # how often a demo worker checks that its parent process is alive
PR_SET_PDEATHSIG = 1  # prctl(2) option: signal this process when its parent dies (Linux)


def _worker_init(parent_pid: int) -> None:
    """Initializer of every demo worker process: it dies with the process that started it, so a
    kill -9 of demos.py / train.py leaves no worker behind writing episodes. Linux: the kernel
    sends SIGKILL when the parent dies (prctl PR_SET_PDEATHSIG; the parent's thread that started
    the pool lives as long as the pool does). Everywhere else, and as a fallback: a daemon thread
    exits the worker within PARENT_POLL_S once its parent pid changes (POSIX reparents orphans)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # no prctl: the watchdog below still ends the worker
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(1)  # a half-written episode stays a .tmp file, removed by the next run

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _run_jobs(jobs: list[Job], workers: int, progress: bool) -> list[dict]:
    """Run produce_episode on every job (in `workers` spawned processes when > 1); return the
    results. A dead worker ends the run with a RuntimeError (the finished episodes are kept)."""
    if not jobs:
        return []
    bar = tqdm(total=len(jobs), desc="demos", unit="ep", disable=not progress, dynamic_ncols=True)
    results: list[dict] = []

    def done(result: dict) -> None:
        results.append(result)
        bar.set_postfix(discarded=sum(len(r["discarded"]) for r in results))
        bar.update(1)

    try:
        if workers == 1:
            for job in jobs:
                done(produce_episode(job))
            return results
        ctx = multiprocessing.get_context("spawn")  # each worker: fresh interpreter, its own env/GL
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                                    initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(produce_episode, job) for job in jobs]
            try:
                for fut in concurrent.futures.as_completed(futures):
                    done(fut.result())
            except concurrent.futures.process.BrokenProcessPool as e:
                raise RuntimeError("a demo worker process died (killed, or out of memory); complete "
                                   "episodes are kept: rerun the same command to resume") from e
            finally:
                for fut in futures:
                    fut.cancel()
        return results
    finally:
        bar.close()


# ----------------------------------------------------------------------------------------------
# Verification: replay the stored actions from the stored seed
# ----------------------------------------------------------------------------------------------
def verify_episode(path: str | Path) -> dict[str, Any]:
    """Replay an episode's actions in a fresh env built from its stored settings and seed.
    Returns {"success": bool, "failure": str|None, "identical_obs": bool (every stored rgb and
    depth image equals the replayed one bit for bit)}."""
    ep = load_episode(path)
    # same record_dense as the recording: sim.py renders kinematics one physics step stale unless
    # record_dense refreshed them (a ~1e-7 m difference, but not bit-identical images)
    env = sim.make(ep["task"], image_size=tuple(ep["image_size"]), cameras=tuple(ep["cameras"]),
                      render_depth=True, record_dense=bool(ep.get("dense", False)))
    obs, info = env.reset(seed=int(ep["seed"]), options={"variation": int(ep["variation"])})
    identical = True
    for t, action in enumerate(ep["action"]):
        identical &= bool(np.array_equal(obs["rgb"], ep["rgb"][t]) and np.array_equal(obs["depth"], ep["depth"][t]))
        obs, reward, terminated, truncated, info = env.step(action)
        if (terminated or truncated) and t < len(ep["action"]) - 1:
            break
    if hasattr(env, "close"):
        env.close()
    return {"success": bool(info["success"]), "failure": info.get("failure"), "identical_obs": identical}


# ----------------------------------------------------------------------------------------------
# Training data: a torch Dataset of whole episodes
# ----------------------------------------------------------------------------------------------
class EpisodeDataset(Dataset):
    """Whole episodes of one or more tasks, padded to T = max_steps with `step_mask`.

    root: the dataset root (<root>/<task>/metadata.json). tasks: names (task_id = index in this list).
    variations: "train" | "test" | "all" | list of ids | dict task -> list of ids | None = every
    variation on disk. Item: dict of torch tensors `rgb` (T,K,H,W,3) uint8, `pcd` (T,K,H,W,3),
    `gripper_pose` (T,7), `gripper_open` (T,), `joint_positions` (T,6), `intrinsics` (T,K,3,3),
    `extrinsics` (T,K,4,4), `action` (T,8), `step_mask` (T,) bool, `task_id` () long, (`depth`
    (T,K,H,W) with with_depth=True), plus `task`,
    `variation`, `seed`, `instructions` (all synthetic instructions of the variation), `n_steps`.
    Padded steps repeat the last real step (finite values everywhere) and have step_mask False.
    Decoded episodes are kept in memory up to `cache_bytes` (training reads each one many times).
    Batch with `collate_episodes`.
    """

    def __init__(self, root: str | Path, tasks: str | Sequence[str], variations: Any = None,
                 max_steps: int | None = None, episodes_per_variation: int | None = None,
                 cache_bytes: int = 2 << 30, with_depth: bool = False):
        self.root = Path(root)
        self.tasks = [tasks] if isinstance(tasks, str) else list(tasks)
        known = sorted(p.parent.name for p in self.root.glob("*/metadata.json"))
        self.meta: dict[str, dict] = {}
        for t in self.tasks:
            if t not in known:
                raise ValueError(f"unknown task {t!r} in dataset {self.root}; known tasks there: {known}. "
                                 f"Generate it with `python demos.py --task {t} --out {self.root}`.")
            self.meta[t] = read_metadata(self.root, t)  # a damaged one is rebuilt (or named)
        self.items: list[tuple[str, int, Path]] = []  # (task, variation id, file)
        self.longest = 0  # most macro-steps of any selected episode (max_steps=ds.longest pads least)
        for t in self.tasks:
            on_disk = sorted(int(v) for v in self.meta[t]["variations"])
            if variations is None:
                wanted = on_disk
            elif isinstance(variations, dict):
                wanted = [int(v) for v in variations.get(t, on_disk)]
            else:
                wanted = resolve_variations(t, variations)
            for v in wanted:
                eps = self.meta[t]["variations"].get(str(v), {}).get("episodes", {})
                if not eps:
                    raise ValueError(f"{self.root / t}: no episodes of variation {v}; on disk: {on_disk}")
                ns = sorted(int(n) for n in eps)[:episodes_per_variation]
                self.items += [(t, v, self.root / t / eps[str(n)]["file"]) for n in ns]
                self.longest = max([self.longest] + [int(eps[str(n)]["n_steps"]) for n in ns])
        self.max_steps = int(max_steps or max(int(self.meta[t]["max_steps"]) for t in self.tasks))
        if self.longest > self.max_steps:
            raise ValueError(f"max_steps={self.max_steps} but the longest episode has {self.longest} steps")
        self.with_depth = with_depth
        self.cache_bytes = cache_bytes
        self._cache: dict[int, dict] = {}
        self._cached_bytes = 0

    def __len__(self) -> int:
        return len(self.items)

    def instructions(self, task: str, variation: int) -> list[str]:
        return list(self.meta[task]["variations"][str(variation)]["instructions"])

    def _episode(self, i: int) -> dict:
        if i in self._cache:
            return self._cache[i]
        full = load_episode(self.items[i][2])
        keys = STEP_KEYS + (("depth",) if self.with_depth else ())
        ep = {k: full[k] for k in keys} | {"n_steps": full["n_steps"], "seed": full["seed"]}  # what items need
        size = sum(v.nbytes for v in ep.values() if isinstance(v, np.ndarray))
        if self._cached_bytes + size <= self.cache_bytes:
            self._cache[i] = ep
            self._cached_bytes += size
        return ep

    def __getitem__(self, i: int) -> dict[str, Any]:
        task, variation, path = self.items[i]
        ep = self._episode(i)
        n = int(ep["n_steps"])
        if n > self.max_steps:
            raise ValueError(f"{path}: {n} steps > max_steps {self.max_steps}")
        idx = np.minimum(np.arange(self.max_steps), n - 1)  # (T,) pad by repeating the last step
        item: dict[str, Any] = {k: torch.from_numpy(np.ascontiguousarray(v[idx]))
                                for k, v in ep.items() if isinstance(v, np.ndarray)}
        item["step_mask"] = torch.arange(self.max_steps) < n  # (T,) bool
        item["task_id"] = torch.tensor(self.tasks.index(task), dtype=torch.long)
        item.update(task=task, variation=variation, seed=int(ep["seed"]), n_steps=n,
                    instructions=self.instructions(task, variation))
        return item


def dataset_seeds(root: str | Path,
                  variations: dict[str, Sequence[int]] | None = None) -> dict[str, dict[str, list[int]]]:
    """Seeds of the stored episodes, {task: {variation id: [seed of episode 0, 1, ...]}}, read from
    <root>/<task>/metadata.json (for a run's config, and for evaluate.py to prove disjointness)."""
    root = Path(root)
    tasks = list(variations) if variations else sorted(p.parent.name for p in root.glob("*/metadata.json"))
    out: dict[str, dict[str, list[int]]] = {}
    for t in tasks:
        meta = read_metadata(root, t)
        wanted = [str(v) for v in variations[t]] if variations else sorted(meta["variations"], key=int)
        out[t] = {v: [e["seed"] for _, e in sorted(meta["variations"].get(v, {}).get("episodes", {}).items(),
                                                   key=lambda kv: int(kv[0]))] for v in wanted}
    return out


def collate_episodes(batch: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors along a new batch dimension B; keep non-tensor fields as lists of length B."""
    return {k: torch.stack([b[k] for b in batch]) if isinstance(batch[0][k], torch.Tensor)
            else [b[k] for b in batch] for k in batch[0]}


# ----------------------------------------------------------------------------------------------
# Expert table
# ----------------------------------------------------------------------------------------------
def variation_families(task: str) -> dict[str, list[int]]:
    """push_buttons / tower: variation ids grouped by sequence length (1, 2, 3); others: {"all": [0]}."""
    ids = [int(v) for v in sim.variation_ids(task, "all")]
    if len(ids) == 1:
        return {"all": ids}
    groups: dict[str, list[int]] = {}
    for v in ids:
        spec = sim.variation_spec(task, v)
        (seq,) = [x for x in spec.values() if isinstance(x, (list, tuple))]
        groups.setdefault(f"len{len(seq)}", []).append(v)
    return dict(sorted(groups.items()))


def expert_table(tasks: Sequence[str], episodes: int = 100, image_size: int = 32,
                 progress: bool = True) -> list[dict[str, Any]]:
    """Success rate and mean macro-steps of every expert, first attempt of each demo seed, over
    `episodes` episodes per task and variation family (variations cycled within the family)."""
    rows = []
    for task in tasks:
        env = sim.make(task, image_size=image_size, cameras=sim.CAMERAS, render_depth=True)
        for family, ids in variation_families(task).items():
            succ, steps, failures, t0 = 0, [], Counter(), time.perf_counter()
            for n in tqdm(range(episodes), desc=f"{task}/{family}", disable=not progress, leave=False):
                v = ids[n % len(ids)]
                r = run_expert(env, task, demo_seed(v, n // len(ids) % 10_000), v)
                succ += r.success
                steps.append(len(r.actions))
                if not r.success:
                    failures[r.failure] += 1
            rows.append({"task": task, "family": family, "episodes": episodes, "success": succ / episodes,
                         "mean_steps": float(np.mean(steps)), "failures": dict(failures),
                         "seconds": time.perf_counter() - t0})
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| task | variations | episodes | success | mean macro-steps | s / episode | failures |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['family']} | {r['episodes']} | {100 * r['success']:.0f}% | "
                     f"{r['mean_steps']:.2f} | {r['seconds'] / r['episodes']:.2f} | {r['failures'] or ''} |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------
@dataclass
class DemoConfig:
    """Command-line options of demos.py (one flag per field, its comment the help)."""
    # task name or comma-separated names (default: push_buttons; for --expert-table: every task with
    # an expert)
    task: str = ""
    task_set: str = ""  # a task set of sim.TASK_SETS (e.g. 10tasks); overrides --task
    variations: str = "train"  # train | test | all | comma-separated variation ids
    episodes_per_variation: int = 10  # successful episodes to store per variation
    workers: int = 1  # parallel worker processes (each with its own simulator)
    out: str = "data"  # dataset root: <out>/<task>/<variation>/episode_<n>.npz
    image_size: int = 128  # square camera image size in pixels (--expert-table: at most 32)
    cameras: str = "left_shoulder,right_shoulder,wrist"  # comma-separated camera names
    dense: bool = False  # also store the per-tick trajectory (for keyframe discovery)
    verify: bool = False  # after generating, replay every requested episode and check success
    expert_table: bool = False  # print the experts' success table instead of generating
    episodes: int = 100  # episodes per task and variation family for --expert-table


def parse_args(argv: Sequence[str] | None = None) -> tuple[DemoConfig, bool]:
    """demos.py's command line (sim.parse_cli): the config and --debug."""
    return sim.parse_cli(DemoConfig, argv, "demos.py", __doc__.split("\n")[0])


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """warnings.formatwarning for the CLI: a repair is one `warning:` line, no source line."""
    if issubclass(category, DataRepairWarning):
        return f"demos.py: warning: {message}\n"
    return _default_formatwarning(message, category, filename, lineno, line)


_default_formatwarning = warnings.formatwarning


def main(argv: Sequence[str] | None = None) -> None:
    cfg, debug = parse_args(argv)
    warnings.formatwarning = _one_line_warning
    try:
        run(cfg)
    except sim.USER_ERRORS as e:  # bad input, a missing file, a dead worker: one clear line
        if debug:
            raise
        sim.fail("demos.py", e)


def run(cfg: DemoConfig) -> None:
    if cfg.expert_table:
        tasks = (resolve_tasks(cfg.task, cfg.task_set) if (cfg.task or cfg.task_set)
                 else [t for t in sim.TASKS if t in EXPERTS])
        rows = expert_table(tasks, cfg.episodes, image_size=min(cfg.image_size, 32))
        print(format_table(rows))
        return
    cfg.task = cfg.task or "push_buttons"
    tasks = resolve_tasks(cfg.task, cfg.task_set)
    t0 = time.perf_counter()
    out = generate(tasks, cfg.variations, cfg.episodes_per_variation, cfg.out, cfg.image_size,
                   cfg.cameras, cfg.workers, dense=cfg.dense)
    print(f"dataset ready under {out} ({time.perf_counter() - t0:.1f} s)")
    for t in tasks:
        meta = read_metadata(out, t)
        n_ep = sum(len(v["episodes"]) for v in meta["variations"].values())
        n_disc = sum(sum(v["discarded"].values()) for v in meta["variations"].values())
        print(f"  {t}: {len(meta['variations'])} variations, {n_ep} episodes, {n_disc} expert attempts discarded")
    if cfg.verify:
        bad = []
        paths = [episode_path(out, t, v, n) for t in tasks for v in resolve_variations(t, cfg.variations)
                 for n in range(cfg.episodes_per_variation)]
        for p in tqdm(paths, desc="verify", unit="ep"):
            r = verify_episode(p)
            if not (r["success"] and r["identical_obs"]):
                bad.append((str(p), r))
        print(f"verify: {len(paths) - len(bad)}/{len(paths)} episodes replay to success with identical observations")
        for p, r in bad:
            print(f"  {p}: {r}")
        if bad:
            sys.exit(1)


if __name__ == "__main__":
    main()
