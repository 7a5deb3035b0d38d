"""sim.py: a headless MuJoCo tabletop with a UR5-style arm, three RGB-D cameras and the task suite.

This replaces RLBench/CoppeliaSim for the Hiveformer reference implementation (Guhur et al.,
CoRL 2022). It provides what the paper's Sec. 3 "Problem Definition" assumes of the simulator:
observations o_t = RGB images I_t^k and world-frame point clouds P_t^k aligned pixel for pixel
(K = 3 cameras: left_shoulder, right_shoulder, wrist), macro-step actions a_t = gripper pose
(xyz + quaternion, world frame) + open/closed state executed by an IK-based controller, the grasp
rule ("an object is grasped when it is located between the gripper's two fingers and the gripper
is closing"), the planner retries of appendix C (up to 10 IK restarts), the task categories of
appendix B and the multi-variation tasks push_buttons / tower of appendix C (100 train / 100
unseen variations, synthetic and corrupted instructions of Table 7).

Commands
    python sim.py --task push_buttons --seed 0 --save scene.png   # camera views + depth, side by side
    python sim.py --bench                                          # median observation / macro-step time
    python -m pytest tests/test_sim.py

API (what demos.py, train.py, evaluate.py and robot.py rely on):
    env = sim.make("push_buttons", image_size=128, cameras=sim.CAMERAS, render_depth=True,
                   record_dense=False)
    obs, info = env.reset(seed=0, options={"variation": 3})     # id, or {"buttons": ["red", "azure"]}
    obs, reward, terminated, truncated, info = env.step([x, y, z, qx, qy, qz, qw, gripper_open])
    env.privileged()   # ground-truth state for scripted experts (documented on each task class)
    env.close()
The Env is a gymnasium.Env (the field's standard env API: gymnasium's wrappers, vector envs and
other libraries' loops take it as it is). Every task of TASKS is registered as "hiveformer/<task>-v0"
(GYM_IDS) when sim is imported, with make's arguments:
    env = gymnasium.make("hiveformer/push_buttons-v0", image_size=64)   # env.unwrapped: sim.make's Env
    env.observation_space, env.action_space   # gymnasium spaces (Dict, Box) of obs and action
    env.render()                              # the first camera's RGB view, (H, W, 3) uint8
env.spec is gymnasium's EnvSpec (None for sim.make's envs); the episode's variation is
env.variation_spec. reset(seed=...) seeds env.rng, from which the episode is drawn (a seed always
gives the same episode: demos, experts and evaluation rely on it), and gymnasium's env.np_random.
Frames and conventions
    * World frame = the UR controller's "base" frame: origin at the robot base on the table top
      (table surface z = 0), x points away from the robot into the workspace, z up. The DH chain is
      mounted rotated by pi about z (as the real UR "base" frame is relative to the DH base_link).
    * Gripper (TCP) frame: origin on the tool axis TCP_OFFSET (12.5 cm) from the flange, between the
      finger pads and 1.5 cm short of the fingertips' ends, z = approach direction (palm ->
      fingertips), y = direction along which the fingers open/close, x = y cross z. The identity
      quaternion points the gripper straight up; DOWN_QUAT = (1, 0, 0, 0) (xyzw, a rotation of pi
      about world x) points it straight down with its x along world +x and fingers along world y.
    * Cameras: intrinsics/extrinsics in the OpenCV convention (x right, y down, z forward),
      extrinsics camera-to-world; pixel (u, v) = (column, row); principal point ((W-1)/2, (H-1)/2);
      depth = planar z in metres; pcd[k, v, u] = world point of that pixel.
Further details of the API
    * render_depth=False omits "depth" and "pcd" from observations.
    * info["dense"]["gripper_open"] is the *commanded* gripper state at each control tick (20 Hz);
      it changes at the first tick of the gripper phase, while the arm holds still.
    * sim.PALETTE, sim.SYNONYMS, sim.CATEGORIES, sim.HOME_TCP, env.task_state (per-episode task state).
    * Failures: "invalid_action", "unreachable", "ik_failed", "wrong_button", "wrong_order",
      "object_off_table". Failures end the episode (terminated=True, reward 0). "invalid_action":
      the action is not 8 finite real numbers of shape (8,) (a nested [[x], [y], ...] is not
      flattened) or its quaternion is zero; info["failure_detail"] says which. Any non-zero finite
      quaternion is normalised (where its norm would overflow or underflow, as for 1e200, after
      dividing it by its largest |component|).
    * Argument errors raise ValueError naming the value: cameras (a string is one camera's name; an
      empty or repeated list is refused), image_size, unknown env.reset option keys (the known ones:
      Env.RESET_OPTIONS), variations, render_mode (None or "rgb_array").
    * TASK_SETS: "10tasks" (the paper's, Sec. 5.1), "multivariation" (appendix C), "all"; an unknown
      name raises a KeyError listing them. Every one of the nine categories has at least one task.
    * Task.graspables may name articulated bodies (the drawer, the tap knob): the grasp rule welds
      them to the hand like free objects, and their joints keep them on their slide / hinge.
    * Env's parts: env.cameras (Cameras: names, image size, intrinsics, render), env.arm (ArmKinematics:
      fk, solve_ik, path_clear, home_q, tcp_pose), env.held; quaternions xyzw (see "Rotation helpers").

Shared plumbing (here because sim.py is the bottom of the dependency order, sim -> demos -> model
-> evaluate -> train): `atomic_write` / `write_text` / `write_json`, the project's one file writer;
`parse_cli`, every program's command line (tyro over the program's config dataclass, user errors
in one line, `fail`).

Deviations from the paper
    * MuJoCo instead of CoppeliaSim/PyRep/RLBench; all geometry is primitive (boxes, capsules,
      cylinders, spheres), no meshes; tasks are tabletop analogues of the RLBench ones.
    * A UR5 kinematic chain (Universal Robots' published DH parameters) with an RG2-like parallel gripper, not a
      Franka Panda; joint position actuators with gravity compensation.
    * The OMPL planner is replaced by damped-least-squares IK (up to 10 random restarts, seeded from
      the env rng) and a minimum-jerk joint-space path simulated with physics: no collision
      avoidance, so the arm pushes whatever is in the way (and can therefore push objects on
      purpose). Arm links collide with task objects only (not with the table or themselves).
    * Grasping uses the paper's rule literally: an object touching both fingers when the gripper
      has closed is welded to the hand (an equality constraint) until the gripper opens.
    * Success is checked at the end of each macro-step on the physics state (RLBench checks every
      simulation step); button presses are detected on every physics tick.
    * The paper's ten tasks and open_drawer / close_drawer / turn_tap are single-variation tabletop
      analogues (the paper's multi-task setting uses one variation per task): no RLBench colour,
      shelf, drawer or left/right-tap variations. Where the UR5-like gripper or our IK needed it
      they differ in layout, not in the challenge: the money goes into the safe with the gripper
      pointing horizontally (a down-pointing hand cannot get under the roof) and starts on a stand
      level with the shelf; the safe stands turned so that it hides its inside from the right
      shoulder camera; the knife lies flat on the table; the wine bottle goes upright into a slot.
    * turn_tap is in the "screw" category here (a round knob grasped and screwed by turning the
      gripper about its own axis); the paper lists turn tap under "multimodal", and its screw tasks
      (turn oven on, change clock, open window, open wine bottle) are not modelled.
"""
from __future__ import annotations

import os
import sys


def set_default_mujoco_gl(platform: str | None = None, environ: "os._Environ[str] | dict[str, str] | None" = None
                          ) -> str | None:
    """Set MUJOCO_GL to the platform's default OpenGL backend unless the user set it (any value,
    even ""); return the value in effect (None: unset). Must run before `import mujoco` (below).

    MuJoCo (mujoco/rendering/classic/gl_context.py) accepts "egl", "osmesa", "glx" on Linux only,
    "cgl" on macOS only, "wgl" on Windows only, and "glfw" everywhere; unset = its native backend.
    - Linux ("linux"): "egl", headless (no display needed; GPU driver or Mesa). Fallback where
      libEGL is missing: MUJOCO_GL=osmesa (software; apt-get install libosmesa6), set by the user.
    - macOS ("darwin"), Windows ("win32") and anything else: left unset, so MuJoCo uses its native
      backend (macOS: cgl, else glfw; Windows: glfw/WGL). "egl" there makes `import mujoco` raise
      "invalid value for environment variable MUJOCO_GL: egl".
    platform defaults to sys.platform, environ to os.environ (tests pass their own)."""
    platform = sys.platform if platform is None else platform
    environ = os.environ if environ is None else environ
    if "MUJOCO_GL" not in environ and platform.startswith("linux"):
        environ["MUJOCO_GL"] = "egl"
    return environ.get("MUJOCO_GL")


set_default_mujoco_gl()  # before `import mujoco`: MuJoCo reads MUJOCO_GL once, at import

import abc
import contextlib
import difflib
import io
import json
import math
import re
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, NoReturn, Sequence, TypeVar

import gymnasium
import mujoco
import numpy as np
import tyro
from gymnasium import spaces

_C = TypeVar("_C")  # a config dataclass (parse_cli)

# ----------------------------------------------------------------------------------------------
# Constants
# ----------------------------------------------------------------------------------------------
CAMERAS = ("left_shoulder", "right_shoulder", "wrist")
CATEGORIES = ("planning", "tools", "long_term", "rotation_invariant", "motion_planner",
              "multimodal", "precision", "screw", "visual_occlusion")  # appendix B
PALETTE: dict[str, tuple[float, float, float]] = {  # RLBench's 20 colours (its colour list for variations)
    "red": (1, 0, 0), "maroon": (.5, 0, 0), "lime": (0, 1, 0), "green": (0, .5, 0),
    "blue": (0, 0, 1), "navy": (0, 0, .5), "yellow": (1, 1, 0), "cyan": (0, 1, 1),
    "magenta": (1, 0, 1), "silver": (.75, .75, .75), "gray": (.5, .5, .5), "orange": (1, .5, 0),
    "olive": (.5, .5, 0), "purple": (.5, 0, .5), "teal": (0, .5, .5), "azure": (0, .5, 1),
    "violet": (.5, 0, 1), "rose": (1, 0, .5), "black": (0, 0, 0), "white": (1, 1, 1)}
SYNONYMS: dict[str, str] = {  # "corrupted" colour words, never used by the synthetic templates
    "red": "crimson", "maroon": "dark red", "lime": "bright green", "green": "dark green",
    "blue": "bright blue", "navy": "dark blue", "yellow": "lemon", "cyan": "aqua",
    "magenta": "fuchsia", "silver": "light gray", "gray": "medium gray", "orange": "tangerine",
    "olive": "dark yellow", "purple": "plum", "teal": "dark cyan", "azure": "light blue",
    "violet": "indigo", "rose": "hot pink", "black": "jet black", "white": "snow white"}
COLOURS = tuple(PALETTE)

WORKSPACE = (np.array([0.15, -0.55, 0.0]), np.array([0.85, 0.55, 0.65]))  # TCP position box (m)
DOWN_QUAT = np.array([1.0, 0.0, 0.0, 0.0])  # xyzw: gripper z pointing to world -z
HOME_TCP = np.array([0.35, 0.0, 0.35])  # TCP position of the home pose (gripper down)
# UR5 DH parameters (Universal Robots' published values): T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)
UR5_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
UR5_A = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
UR5_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
JOINT_RANGE = ((-math.pi, math.pi), (-math.pi, 0.0), (-2.8, 2.8),
               (-2 * math.pi, 2 * math.pi), (-2 * math.pi, 2 * math.pi), (-2 * math.pi, 2 * math.pi))
TCP_OFFSET = 0.125  # flange -> TCP along the tool z axis (m)
# The farthest the TCP (or the wrist camera) gets from the base: the links' lengths plus the tool
# offset (triangle inequality), about 1.32 m. It bounds the poses in Env.observation_space.
ARM_REACH = sum(math.hypot(a, d) for a, d in zip(UR5_A, UR5_D)) + TCP_OFFSET
FINGER_TRAVEL = 0.055  # each finger; opening = 2 * travel in [0, 0.11] m like the RG2
TIMESTEP = 0.002  # physics step (s)
TICK_STEPS = 25  # physics steps per control tick: 0.05 s, RLBench's 20 Hz
IK_TOL_POS, IK_TOL_ROT = 1e-3, math.radians(0.5)
IK_RESTARTS = 10
TABLE_X, TABLE_Y = (-0.3, 1.0), (-0.75, 0.75)
# Collision bits: contact if (contype_a & conaffinity_b) or (contype_b & conaffinity_a)
TABLE_BITS = 'contype="1" conaffinity="10"'   # table: objects, gripper
OBJ_BITS = 'contype="2" conaffinity="15"'     # objects: everything
ARM_BITS = 'contype="4" conaffinity="2"'      # arm links: objects only
GRIP_BITS = 'contype="8" conaffinity="3"'     # gripper: table, objects
VISUAL = 'contype="0" conaffinity="0"'


# ----------------------------------------------------------------------------------------------
# Rotation helpers. One convention: quaternions are xyzw = (x, y, z, w), the order of the actions,
# of gripper_pose in observations, of privileged() poses and of robot.py (RLBench's gripper_pose
# order). MuJoCo stores them wxyz (body quat / xquat, free-joint qpos, weld eq_data):
# xyzw_to_wxyz / wxyz_to_xyzw convert at that boundary, and the two helpers that only ever fill
# MuJoCo's own arrays, yaw_quat (body orientations) and quat_mul (mju_mulQuat: weld offsets, the
# IK's error), take and return wxyz like MuJoCo.
# ----------------------------------------------------------------------------------------------
def xyzw_to_wxyz(q: Sequence[float]) -> np.ndarray:
    """xyzw -> MuJoCo's wxyz."""
    return np.array([q[3], q[0], q[1], q[2]], dtype=np.float64)


def wxyz_to_xyzw(q: Sequence[float]) -> np.ndarray:
    """MuJoCo's wxyz -> xyzw."""
    return np.array([q[1], q[2], q[3], q[0]], dtype=np.float64)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a b of wxyz quaternions (MuJoCo's order; see above)."""
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def yaw_quat(yaw: float) -> np.ndarray:
    """wxyz quaternion (MuJoCo's order; see above) of a rotation by yaw (rad) about world z."""
    return np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])


def quat_normalize(q: Sequence[float]) -> np.ndarray:
    """q / |q|; ValueError naming q when it has no direction (zero, inf or nan)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-8:
        raise ValueError(f"quaternion {q.tolist()} has no direction (norm {n})")
    return q / n


def quat_to_matrix(q_xyzw: Sequence[float]) -> np.ndarray:
    """xyzw quaternion (any norm > 0) -> 3x3 rotation matrix (MuJoCo's mju_quat2Mat)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    if not abs(1.0 - np.linalg.norm(q)) <= 1e-12:  # (also nan) MuJoCo's unit quaternions go in as they are,
        q = quat_normalize(q)                      # so their matrices stay MuJoCo's own, bit for bit
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, xyzw_to_wxyz(q))
    return out.reshape(3, 3)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix (or its 9 entries, row-major) -> unit xyzw quaternion (MuJoCo's
    mju_mat2Quat). The sign is MuJoCo's, w may be negative: q and -q are the same rotation, so
    compare orientations with rotation_angle_deg. (A canonical sign would change the gripper_pose
    the simulator reports, and with it the recorded demonstrations.)"""
    out = np.zeros(4)
    mujoco.mju_mat2Quat(out, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return wxyz_to_xyzw(out)


def quat_to_axis_angle(q_xyzw: Sequence[float]) -> np.ndarray:
    """xyzw quaternion -> rotation vector (axis * angle, angle in [0, pi]), as UR's moveL expects.

    The angle is 2 atan2(|v|, w) after choosing w >= 0 (q and -q are the same rotation): unlike
    2 acos(w) it stays accurate near 0 and near 180 degrees, where |v| -> 1 and w -> 0.
    """
    q = quat_normalize(q_xyzw)
    if q[3] < 0:
        q = -q
    s = np.linalg.norm(q[:3])  # sin(angle / 2)
    if s < 1e-12:
        return 2.0 * q[:3] / q[3]  # first order: angle ~ 2 s / w
    angle = 2.0 * math.atan2(s, q[3])
    return q[:3] * (angle / s)


def axis_angle_to_quat(rv: Sequence[float]) -> np.ndarray:
    """Rotation vector (UR TCP pose rx, ry, rz) -> unit xyzw quaternion with w >= 0."""
    rv = np.asarray(rv, dtype=np.float64)
    angle = np.linalg.norm(rv)
    if angle < 1e-12:
        return quat_normalize(np.array([rv[0] / 2, rv[1] / 2, rv[2] / 2, 1.0]))
    q = np.concatenate([rv / angle * math.sin(angle / 2), [math.cos(angle / 2)]])
    return -q if q[3] < 0 else q


def rotation_angle_deg(q1_xyzw: Sequence[float], q2_xyzw: Sequence[float]) -> float:
    """Angle (degrees) of the rotation between two xyzw orientations, sign-invariant."""
    d = abs(float(np.dot(quat_normalize(q1_xyzw), quat_normalize(q2_xyzw))))
    return math.degrees(2 * math.acos(min(1.0, d)))


def _look_at_xyaxes(pos: Sequence[float], target: Sequence[float], up=(0, 0, 1)) -> str:
    """MJCF xyaxes for a camera at pos looking at target (MuJoCo cameras look along -z)."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return " ".join(f"{v:.6f}" for v in (*x, *y))


def _fmt(v: Sequence[float]) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _rgba(colour: str, alpha: float = 1.0) -> np.ndarray:
    return np.array([*PALETTE[colour], alpha])


# ----------------------------------------------------------------------------------------------
# MJCF: table, UR5 chain, RG2-like gripper, cameras
# ----------------------------------------------------------------------------------------------
def _arm_xml() -> str:
    """Nested UR5 links. Body link_i sits at DH frame i-1 and its hinge turns about its own z (DH
    theta_i); its child sits at Tz(d_i) Tx(a_i) Rx(alpha_i), i.e. pos (a_i, 0, d_i), quat Rx(alpha_i).
    "hand" is DH frame 6 (the flange), z along the tool axis."""
    radius = (0.06, 0.055, 0.045, 0.04, 0.04, 0.04)
    body, pose = "", 'pos="0 0 0"'
    for i in range(6):
        a, d, al = UR5_A[i], UR5_D[i], UR5_ALPHA[i]
        lo, hi = JOINT_RANGE[i]
        r = radius[i]
        body += (f'<body name="link{i + 1}" {pose} gravcomp="1">'
                 f'<joint name="{JOINT_NAMES[i]}" axis="0 0 1" range="{lo:.6f} {hi:.6f}" armature="0.1"/>'
                 f'<geom type="cylinder" size="{r * 1.15:.4f} {r:.4f}" material="joint" {ARM_BITS}/>'
                 f'<geom type="capsule" fromto="0 0 0 {a} 0 {d}" size="{r * 0.85:.4f}" material="link" {ARM_BITS}/>')
        pose = f'pos="{a} 0 {d}" quat="{math.cos(al / 2):.12f} {math.sin(al / 2):.12f} 0 0"'
    closing = "</body>" * 6
    wrist_cam = _look_at_xyaxes((0.05, 0, 0.065), (0, 0, 0.3), up=(1, 0, 0))
    gripper = f"""
      <body name="hand" {pose} gravcomp="1">
        <geom type="cylinder" size="0.035 0.015" pos="0 0 0.015" material="joint" {GRIP_BITS}/>
        <geom type="box" size="0.03 0.07 0.02" pos="0 0 0.05" material="gripper" {GRIP_BITS}/>
        <camera name="wrist" pos="0.05 0 0.065" xyaxes="{wrist_cam}" fovy="70"/>
        <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.004" rgba="1 0 0 0"/>
        <body name="finger_left" pos="0 0 0.07" gravcomp="1">
          <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_TRAVEL}" armature="0.01" damping="2"/>
          <geom name="finger_left" type="box" size="0.012 0.005 0.035" pos="0 0.005 0.035" material="finger"
                friction="1.5" {GRIP_BITS}/>
        </body>
        <body name="finger_right" pos="0 0 0.07" gravcomp="1">
          <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_TRAVEL}" armature="0.01" damping="2"/>
          <geom name="finger_right" type="box" size="0.012 0.005 0.035" pos="0 -0.005 0.035" material="finger"
                friction="1.5" {GRIP_BITS}/>
        </body>
      </body>"""
    base = (f'<body name="base" quat="0 0 0 1"><geom type="cylinder" size="0.075 0.01" pos="0 0 0.01" '
            f'material="joint" {VISUAL}/>')
    return base + body + gripper + closing + "</body>"


# The shoulder cameras frame the object region (OBJECT_REGION) with the gripper above it, as
# RLBench's shoulder cameras frame its workspace: a 4 cm button is ~5 px wide at 64 px.
SHOULDER_POS = np.array([0.2, 0.5, 0.7])  # left shoulder camera (robot's left = +y); the right one mirrors y
SHOULDER_LOOK = (0.52, 0.0, 0.0)  # the point both shoulder cameras look at
SHOULDER_FOVY = 42.0  # their vertical field of view (deg)
assert np.linalg.norm(SHOULDER_POS) < ARM_REACH  # every camera is within ARM_REACH (Cameras.observation_spaces)


def _scene_xml(task: "Task", height: int, width: int) -> str:
    lo_s, look = SHOULDER_POS, SHOULDER_LOOK
    cams = "".join(
        f'<camera name="{n}" pos="{_fmt(p)}" xyaxes="{_look_at_xyaxes(p, look)}" fovy="{SHOULDER_FOVY:g}"/>'
        for n, p in (("left_shoulder", lo_s), ("right_shoulder", lo_s * [1, -1, 1])))
    tx, ty = TABLE_X, TABLE_Y
    table = (f'<geom name="table" type="box" size="{(tx[1] - tx[0]) / 2} {(ty[1] - ty[0]) / 2} 0.02" '
             f'pos="{(tx[0] + tx[1]) / 2} 0 -0.02" material="table" {TABLE_BITS}/>')
    legs = "".join(f'<geom type="box" size="0.03 0.03 0.365" pos="{x} {y} -0.405" material="leg" {VISUAL}/>'
                   for x in (tx[0] + 0.05, tx[1] - 0.05) for y in (ty[0] + 0.05, ty[1] - 0.05))
    act = "".join(f'<position joint="{j}" kp="4000" kv="250" forcerange="-400 400" ctrlrange="{lo} {hi}"/>'
                  for j, (lo, hi) in zip(JOINT_NAMES, JOINT_RANGE))
    act += "".join(f'<position joint="{f}" kp="400" kv="10" forcerange="-25 25" ctrlrange="0 {FINGER_TRAVEL}"/>'
                   for f in ("finger_left", "finger_right"))
    welds = "".join(f'<weld name="grasp_{b}" body1="hand" body2="{b}" active="false"/>' for b in task.graspables)
    return f"""<mujoco model="hiveformer_{task.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <statistic extent="1" center="0.4 0 0.2"/>
  <visual><global offwidth="{width}" offheight="{height}"/><quality offsamples="0" shadowsize="1024"/>
    <map znear="0.01" zfar="4"/><headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/></visual>
  <default><geom density="800" solref="0.004 1"/></default>
  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.25 0.27 0.3" rgb2="0.3 0.32 0.35"
             width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="8 8"/>
    <material name="table" rgba="0.72 0.6 0.45 1"/><material name="leg" rgba="0.3 0.25 0.2 1"/>
    <material name="link" rgba="0.7 0.78 0.85 1"/><material name="joint" rgba="0.25 0.3 0.38 1"/>
    <material name="gripper" rgba="0.15 0.15 0.17 1"/><material name="finger" rgba="0.55 0.55 0.6 1"/>
  </asset>
  <worldbody>
    <light pos="0.4 0 2.2" dir="0 0 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="floor" type="plane" size="4 4 0.1" pos="0 0 -0.77" material="floor" {VISUAL}/>
    {table}{legs}{cams}
    {_arm_xml()}
    {task.xml()}
  </worldbody>
  <actuator>{act}</actuator>
  <equality>{welds}</equality>
  {task.extra_xml()}
</mujoco>"""


def image_hw(image_size: int | Sequence[int]) -> tuple[int, int]:
    """The project's one image-size parser: 128 or (H, W) -> (H, W), checked (ValueError naming it)."""
    hw = (image_size, image_size) if isinstance(image_size, (int, np.integer)) else tuple(image_size)
    if len(hw) != 2 or not all(isinstance(v, (int, np.integer)) and 1 <= v for v in hw) \
            or hw[0] > 720 or hw[1] > 1280:
        raise ValueError(f"image_size must be an int or (H, W) with H <= 720, W <= 1280, got {image_size!r}")
    return int(hw[0]), int(hw[1])


# ----------------------------------------------------------------------------------------------
# Cameras: the observation images and point clouds
# ----------------------------------------------------------------------------------------------
class Cameras:
    """The scene's RGB-D cameras and their renderer: what the paper's Sec. 3 ("Problem Definition")
    calls the observation o_t, RGB images I_t^k and point clouds P_t^k aligned with them pixel for
    pixel, "obtained by projecting a single channel depth image ... in world coordinates using known
    camera intrinsics and extrinsics" (K = 3 cameras: left shoulder, right shoulder, wrist).

    It stands for RLBench's observation config (rlbench/observation_config.py: an ObservationConfig
    with one CameraConfig per camera, each with its rgb / depth / point_cloud switches and
    image_size, 128 x 128 by default as in the paper): here `names` (a tuple of CAMERAS), `height`,
    `width` and `render_depth` (False: no depth and no point cloud). Conventions (OpenCV pinhole,
    extrinsics camera-to-world, planar depth in metres): see the module docstring.

    One GL context and one MjrContext serve every camera; render(data) reads colour and depth in one
    pass per camera. `intrinsics` (K,3,3) float32 are fixed; extrinsics are read from `data` at
    every render (the wrist camera moves with the hand)."""

    def __init__(self, model: mujoco.MjModel, names: tuple[str, ...], height: int, width: int,
                 render_depth: bool = True):
        self.model, self.names = model, names
        self.height, self.width, self.render_depth = height, width, render_depth
        self.cam_ids = [model.camera(c).id for c in names]
        self._gl: mujoco.GLContext | None = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # 0 = far plane
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._vopt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._znear = model.vis.map.znear * model.stat.extent
        self._zfar = model.vis.map.zfar * model.stat.extent
        f = [0.5 * height / math.tan(math.radians(model.cam_fovy[c]) / 2) for c in self.cam_ids]
        self.intrinsics = np.stack([np.array([[fk, 0, (width - 1) / 2], [0, fk, (height - 1) / 2],
                                              [0, 0, 1]]) for fk in f]).astype(np.float32)  # (K,3,3)
        u, v = np.meshgrid(np.arange(width), np.arange(height))  # (H,W) each
        self._rays = np.stack([np.stack([(u - (width - 1) / 2) / fk, (v - (height - 1) / 2) / fk,
                                         np.ones_like(u, float)], -1) for fk in f])  # (K,H,W,3)
        self._rgb_buf = np.empty((height, width, 3), np.uint8)
        self._depth_buf = np.empty((height, width), np.float32)

    @staticmethod
    def parse_names(cameras: str | Sequence[str]) -> tuple[str, ...]:
        """The camera argument as a tuple of names of CAMERAS: a string is one camera's name."""
        if isinstance(cameras, str):
            if cameras in CAMERAS:
                return (cameras,)
            raise ValueError(f"cameras={cameras!r}: a string must be the name of one camera of {CAMERAS}; "
                             f"for several, pass a sequence such as ('left_shoulder', 'wrist')")
        try:
            names = tuple(cameras)
        except TypeError:
            raise ValueError(f"cameras={cameras!r}: expected a sequence of camera names of {CAMERAS}") from None
        if not names:
            raise ValueError(f"cameras is empty: name at least one camera of {CAMERAS}")
        for c in names:
            if not isinstance(c, str) or c not in CAMERAS:
                raise ValueError(f"unknown camera {c!r} in cameras={names!r}; available: {CAMERAS}")
        twice = sorted({c for c in names if names.count(c) > 1})
        if twice:
            raise ValueError(f"cameras={names!r} names {twice} more than once; name each camera once")
        return names

    def observation_spaces(self) -> dict[str, spaces.Box]:
        """The gymnasium spaces of what render() returns (part of Env.observation_space)."""
        K, H, W = len(self.names), self.height, self.width
        out = {"rgb": spaces.Box(0, 255, (K, H, W, 3), np.uint8),
               # focal lengths, principal point, zeros and a one: all >= 0, no upper bound defined
               "intrinsics": spaces.Box(0.0, np.inf, (K, 3, 3), np.float32),
               # rotation entries in [-1, 1]; the camera positions are within ARM_REACH of the base
               "extrinsics": spaces.Box(-ARM_REACH, ARM_REACH, (K, 4, 4), np.float32)}
        if self.render_depth:
            out["depth"] = spaces.Box(self._znear, self._zfar, (K, H, W), np.float32)  # near to far plane (m)
            # world points up to the far plane along rays through the image's corners: no bound defined
            out["pcd"] = spaces.Box(-np.inf, np.inf, (K, H, W, 3), np.float32)
        return out

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Every camera's view of the state in `data`: rgb (K,H,W,3) uint8, intrinsics (K,3,3) and
        extrinsics (K,4,4) float32 and, with render_depth, depth (K,H,W) and pcd (K,H,W,3) float32
        (world frame). Runs mj_kinematics and mj_camlight on `data` first."""
        if self._gl is None:
            raise RuntimeError("env is closed")
        m, d = self.model, data
        K, H, W = len(self.names), self.height, self.width
        rgb = np.empty((K, H, W, 3), np.uint8)
        depth = np.empty((K, H, W), np.float32)
        extr = np.zeros((K, 4, 4), np.float64)
        # Refresh positions from qpos so that what is rendered does not depend on record_dense.
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        self._gl.make_current()
        # The scene (and so its headlight) is built once, from the first camera: every view is lit
        # as from that camera (a known quirk, kept: changing it would change every rendered image).
        self._cam.fixedcamid = self.cam_ids[0]
        mujoco.mjv_updateScene(m, d, self._vopt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        for k, cid in enumerate(self.cam_ids):
            self._cam.fixedcamid = cid
            mujoco.mjv_updateCamera(m, d, self._cam, self._scene)
            mujoco.mjr_render(self._rect, self._scene, self._ctx)
            mujoco.mjr_readPixels(self._rgb_buf, self._depth_buf if self.render_depth else None,
                                  self._rect, self._ctx)  # one render pass: both buffers
            rgb[k] = self._rgb_buf[::-1]  # OpenGL rows start at the bottom
            depth[k] = self._depth_buf[::-1]
            extr[k, :3, :3] = d.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])  # MuJoCo -> OpenCV axes
            extr[k, :3, 3] = d.cam_xpos[cid]
            extr[k, 3, 3] = 1.0
        views = {"rgb": rgb, "intrinsics": self.intrinsics.copy(), "extrinsics": extr.astype(np.float32)}
        if self.render_depth:
            n, f = self._znear, self._zfar
            z = (n * f) / (depth.astype(np.float64) * (f - n) + n)  # reversed-Z buffer -> metres (K,H,W)
            cam_pts = self._rays * z[..., None]  # (K,H,W,3) camera frame, OpenCV axes
            pcd = np.einsum("kij,khwj->khwi", extr[:, :3, :3], cam_pts) + extr[:, None, None, :3, 3]
            views["depth"] = z.astype(np.float32)
            views["pcd"] = pcd.astype(np.float32)  # (K,H,W,3) world frame
        return views

    def close(self) -> None:
        """Free the GL context; a second call does nothing, and render() raises afterwards."""
        if getattr(self, "_gl", None) is not None:
            self._gl.make_current()
            self._ctx.free()
            self._gl.free()
            self._gl = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


# ----------------------------------------------------------------------------------------------
# Arm kinematics: FK, IK, path check, home configuration
# ----------------------------------------------------------------------------------------------
class ArmKinematics:
    """The UR5 arm's kinematics on the scene's MjModel: the TCP pose of joint angles (fk) and of the
    simulated arm now (tcp_pose), damped-least-squares inverse kinematics with random restarts
    (solve_ik), the only collision check of our "planner" (path_clear) and the home configuration
    (home_q, (6,)). Poses are world frame, quaternions xyzw (see "Rotation helpers").

    It stands for what executes a macro-step's arm pose in RLBench: the paper (Sec. 3) uses "an
    inverse-kinematics based controller to find a trajectory between macro-steps" ("the execution of
    an action is achieved by a motion planner in RLBench"), RLBench's EndEffectorPoseViaPlanning arm
    action mode (rlbench/action_modes/arm_action_modes.py: a gripper pose -> IK -> planned joint
    path), retried with different seeds up to 10 times (appendix C, "Motion Planner"). Here the plan
    is IK only, without collision avoidance (see "Deviations from the paper"); Env._execute follows
    the solution with a minimum-jerk joint path. fk, solve_ik and path_clear work on a private
    MjData (ik_data): the simulation is untouched."""

    _home: dict[str, np.ndarray] = {}  # the home configuration, solved once per process (every scene has the same arm)

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData):
        self.model, self.data = model, data
        self.ik_data = mujoco.MjData(model)
        self.tcp_site = model.site("tcp").id
        self._clear_bodies = [model.body(b).id for b in ("link3", "link4", "link5", "link6", "hand")]
        self.lo = np.array([r[0] for r in JOINT_RANGE])
        self.hi = np.array([r[1] for r in JOINT_RANGE])
        self.home_q = self._home_configuration()

    def tcp_pose(self) -> np.ndarray:
        """(7,) TCP xyz + xyzw quaternion of the simulated arm (data, as of its last kinematics pass)."""
        return np.concatenate([self.data.site_xpos[self.tcp_site], matrix_to_quat(self.data.site_xmat[self.tcp_site])])

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and xyzw quaternion (4,) for arm joints q (6,)."""
        self.ik_data.qpos[:6] = q
        mujoco.mj_kinematics(self.model, self.ik_data)
        return self.ik_data.site_xpos[self.tcp_site].copy(), matrix_to_quat(self.ik_data.site_xmat[self.tcp_site])

    def path_clear(self, q0: np.ndarray, q1: np.ndarray, n: int = 8) -> bool:
        """The straight joint-space path q0 -> q1 keeps the elbow, wrists and hand above the table
        and the TCP at most 1 cm into it (the only collision check of our "planner")."""
        for s in np.linspace(0, 1, n + 1)[1:]:
            p, _ = self.fk(q0 + s * (q1 - q0))
            if p[2] < -0.01 or self.ik_data.xpos[self._clear_bodies, 2].min() < 0.03:
                return False
        return True

    def solve_ik(self, pos: np.ndarray, quat_xyzw: np.ndarray, q_init: np.ndarray,
                 rng: np.random.Generator | None = None, restarts: int = IK_RESTARTS, iters: int = 80,
                 check_path: bool = True) -> np.ndarray | None:
        """Arm joints (6,) putting the TCP at pos with orientation quat_xyzw (unit), or None.
        Damped least squares on the TCP site from q_init, then up to `restarts` random seeds drawn
        from rng (Env passes its episode rng; appendix C: the planner is retried up to 10 times). A
        seed is abandoned when its error stops decreasing; a solution whose path from q_init dips
        into the table (path_clear) is rejected like a failed plan."""
        if restarts > 0 and rng is None:
            raise ValueError("solve_ik: restarts > 0 draw their seeds from rng; pass one")
        target = xyzw_to_wxyz(quat_xyzw)
        d = self.ik_data
        d.qpos[:] = self.data.qpos
        A, x = np.zeros((6, 6)), np.zeros(6)
        for attempt in range(restarts + 1):
            q = q_init.copy() if attempt == 0 else rng.uniform(self.lo, self.hi)
            best, since_best = np.inf, 0
            for _ in range(iters):
                p, quat = self.fk(q)
                err = np.concatenate([pos - p, self._rotation_error(target, xyzw_to_wxyz(quat))])  # (6,) [pos; rot]
                e_pos, e_rot = math.sqrt(err[:3] @ err[:3]), math.sqrt(err[3:] @ err[3:])
                if e_pos < IK_TOL_POS and e_rot < IK_TOL_ROT:
                    if not check_path or self.path_clear(q_init, q):
                        return q
                    break
                total = e_pos + 0.1 * e_rot
                best, since_best = (total, 0) if total < 0.99 * best else (best, since_best + 1)
                if since_best > 8:
                    break  # stalled (unreachable from this seed)
                axes, r = d.xaxis[:6], p - d.xanchor[:6]  # (6,3) world joint axes, anchor -> TCP
                cross = axes[:, [1, 2, 0]] * r[:, [2, 0, 1]] - axes[:, [2, 0, 1]] * r[:, [1, 2, 0]]  # (6,3)
                jac = np.concatenate([cross.T, axes.T])  # (6,6) [J_pos; J_rot]
                A[:] = jac @ jac.T + 0.05 ** 2 * np.eye(6)
                mujoco.mju_cholFactor(A, 0.0)
                mujoco.mju_cholSolve(x, A, err)
                q = np.clip(q + np.clip(jac.T @ x, -0.5, 0.5), self.lo, self.hi)
        return None

    @staticmethod
    def _rotation_error(q_target: np.ndarray, q_current: np.ndarray) -> np.ndarray:
        """World-frame rotation vector taking q_current to q_target (both wxyz, as quat_mul takes
        them); the same for q and -q."""
        conj = q_current * np.array([1, -1, -1, -1])
        e = quat_mul(q_target, conj)
        if e[0] < 0:
            e = -e
        s = np.linalg.norm(e[1:])
        return np.zeros(3) if s < 1e-12 else e[1:] * (2 * math.atan2(s, e[0]) / s)

    def _home_configuration(self) -> np.ndarray:
        """Joint configuration with the TCP at HOME_TCP pointing down (elbow up), solved once."""
        if "q" not in self._home:
            seed = np.array([0.0, -1.3, 1.6, -1.87, -1.57, 0.0])
            q = self.solve_ik(HOME_TCP, DOWN_QUAT, seed, restarts=0, iters=200, check_path=False)
            if q is None:
                raise RuntimeError("home pose IK did not converge")
            self._home["q"] = q
        return self._home["q"].copy()


# ----------------------------------------------------------------------------------------------
# Environment: the episode loop
# ----------------------------------------------------------------------------------------------
class Env(gymnasium.Env):
    """One task scene (its own MjModel, MjData and GL context) and its episode loop, a gymnasium.Env:
    reset(seed, options) -> (obs, info); step(action) -> (obs, reward, terminated, truncated, info);
    render() -> the first camera's RGB view; observation_space / action_space describe obs and action;
    privileged() -> ground truth for scripted experts. See the module docstring for the contract.
    Build one with make(task, ...) or gymnasium.make("hiveformer/<task>-v0", ...) (the same Env).

    It stands for RLBench's Environment / TaskEnvironment (rlbench/environment.py,
    rlbench/task_environment.py: reset() -> descriptions, obs; step(action) -> obs, reward,
    terminate) with the action mode MoveArmThenGripper(EndEffectorPoseViaPlanning(), Discrete())
    (rlbench/action_modes/action_mode.py): the paper's macro-step action (Sec. 3: gripper pose + open
    or closed) first moves the arm (`arm`, ArmKinematics), then the gripper, with the grasp rule of
    Sec. 3; the observation comes from `cameras` (Cameras) plus the robot's state.

    Public parts: model, data (MuJoCo), task (Task), cameras (Cameras: names, intrinsics, ...), arm
    (ArmKinematics: fk, solve_ik, path_clear, home_q, tcp_pose), rng (the episode rng, reseeded by
    reset(seed=...)), task_state, variation_spec (the episode's variation, e.g. {"buttons": [...]}),
    variation_id, held. From gymnasium.Env: spec (gymnasium's EnvSpec, set by gymnasium.make, else
    None), np_random (seeded by reset(seed=...) like rng, but the env draws from rng only), unwrapped."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}  # a frame per macro-step, about evaluate.py's GIFs
    RESET_OPTIONS = ("variation",)  # the keys env.reset(options=...) understands

    def __init__(self, task: "Task", image_size: int | Sequence[int] = 128,
                 cameras: str | Sequence[str] = CAMERAS, render_depth: bool = True, record_dense: bool = False,
                 render_mode: str | None = None):
        names = Cameras.parse_names(cameras)  # argument errors before any GL context
        height, width = image_hw(image_size)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        self.render_mode = render_mode  # render() returns the rgb_array either way
        self.task, self.record_dense = task, record_dense
        self.model = mujoco.MjModel.from_xml_string(_scene_xml(task, height, width))
        self.data = mujoco.MjData(self.model)
        m = self.model
        assert [m.joint(i).name for i in range(8)] == [*JOINT_NAMES, "finger_left", "finger_right"]
        self.hand_body = m.body("hand").id
        self.finger_geoms = (m.geom("finger_left").id, m.geom("finger_right").id)
        self.weld_ids = {b: m.equality(f"grasp_{b}").id for b in task.graspables}
        self.arm = ArmKinematics(m, self.data)
        self.cameras = Cameras(m, names, height, width, render_depth)
        self.observation_space = self._observation_space()
        self.action_space = self._action_space()
        self.rng = np.random.default_rng()
        self.task_state: dict[str, Any] = {}
        self.variation_spec: dict = {}
        self.variation_id: int | None = None
        self._steps, self._done, self._gripper_cmd = 0, True, 1.0
        self._held: str | None = None
        self._dense: dict[str, list] | None = None

    def _observation_space(self) -> spaces.Dict:
        """The space of _observe()'s dict: the cameras' arrays and the robot's state."""
        pose = np.array([ARM_REACH] * 3 + [1.0] * 4, np.float32)  # xyz within the arm's reach, unit quaternion xyzw
        return spaces.Dict({
            **self.cameras.observation_spaces(),
            "gripper_pose": spaces.Box(-pose, pose, dtype=np.float32),
            "gripper_open": spaces.Box(0.0, 1.0, (), np.float32),  # the commanded state: 1 open, 0 closed
            # MuJoCo's joint limits (JOINT_RANGE) are soft, a joint can pass them by a little: no bound
            "joint_positions": spaces.Box(-np.inf, np.inf, (6,), np.float32)})

    @staticmethod
    def _action_space() -> spaces.Box:
        """[x, y, z, qx, qy, qz, qw, gripper_open]: the TCP position inside WORKSPACE (outside it the step
        fails "unreachable"), the quaternion's entries in [-1, 1] (step normalises any non-zero one),
        gripper_open in [0, 1] (> 0.5 opens). step() accepts any 8 real numbers (see _parse_action)."""
        low = np.array([*WORKSPACE[0], -1, -1, -1, -1, 0], np.float32)
        high = np.array([*WORKSPACE[1], 1, 1, 1, 1, 1], np.float32)
        return spaces.Box(low, high, dtype=np.float32)

    @staticmethod
    def _parse_action(action: Any) -> tuple[np.ndarray | None, str]:
        """(8,) float64 action with a unit quaternion, or (None, why it is not a valid action).
        The quaternion is divided by its norm; where the norm would overflow or underflow (1e200,
        1e-300) by its largest |component| first, so every finite non-zero quaternion is a rotation;
        only the zero quaternion is rejected."""
        try:
            a = np.asarray(action)
        except Exception as e:  # ragged nesting, tensors that refuse conversion, ...
            return None, f"cannot be read as an array of 8 numbers ({type(e).__name__}: {e})"
        if a.dtype.kind not in "iuf":
            return None, (f"has dtype {a.dtype} ({type(action).__name__}); expected 8 real numbers "
                          "[x, y, z, qx, qy, qz, qw, gripper_open]")
        if a.shape != (8,):
            return None, f"has shape {a.shape}; expected (8,) = [x, y, z, qx, qy, qz, qw, gripper_open]"
        a = a.astype(np.float64)
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            return None, f"entries {bad.tolist()} are not finite: {a.tolist()}"
        q = a[3:7]
        scale = float(np.max(np.abs(q)))
        if scale == 0.0:
            return None, "has the zero quaternion (entries 3..6): no orientation"
        if not 1e-150 < scale < 1e150:  # |q|^2 would overflow or underflow: scale first
            q = q / scale
        a[3:7] = q / np.linalg.norm(q)  # in range: the same arithmetic as ever (replayed demos stay bit-identical)
        return a, ""

    # --- lookups used by tasks -------------------------------------------------------------
    def qpos(self, joint: str) -> np.ndarray:
        j = self.model.joint(joint)
        n = {0: 7, 1: 4, 2: 1, 3: 1}[int(j.type[0])]
        return self.data.qpos[j.qposadr[0]:j.qposadr[0] + n]

    def set_free_pose(self, body: str, pos: Sequence[float], quat_wxyz: Sequence[float] = (1, 0, 0, 0)) -> None:
        self.qpos(body)[:] = [*pos, *quat_wxyz]  # free joints are named after their body

    def set_colour(self, geoms: Sequence[str], colour: str) -> None:
        for g in geoms:
            self.model.geom(g).rgba[:] = _rgba(colour)

    def body_pose(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and wxyz quaternion of a body."""
        b = self.data.body(body)
        return b.xpos.copy(), b.xquat.copy()

    @property
    def held(self) -> str | None:
        return self._held
    # --- episode API -----------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """New episode. seed: reseeds rng, from which the episode is drawn, and gymnasium's np_random
        (which the env does not draw from); None goes on with the current rng. options: {"variation":
        id or spec dict} (RESET_OPTIONS); an unknown key or a bad variation raises ValueError before
        anything changes (the env keeps its episode)."""
        if options is None:
            options = {}
        if not isinstance(options, dict):
            raise ValueError(f"reset options must be a dict such as {{'variation': 3}}, got {options!r}")
        unknown = [k for k in options if k not in self.RESET_OPTIONS]
        if unknown:
            hints = [f"{k!r} (did you mean {close[0]!r}?)" if (close := difflib.get_close_matches(
                str(k), self.RESET_OPTIONS, n=1)) else repr(k) for k in unknown]
            raise ValueError(f"unknown reset option {', '.join(hints)}; known options: {list(self.RESET_OPTIONS)}")
        variation_id, spec = self.task.resolve_variation(options.get("variation", 0))
        if seed is not None:
            self.rng = np.random.default_rng(seed)  # the episode's rng: a seed gives the same episode as ever
        super().reset(seed=None if seed is None else int(seed))  # gymnasium's np_random; it takes Python ints only
        self.variation_id, self.variation_spec = variation_id, spec
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.eq_active[:] = 0
        self._held, self._gripper_cmd, self._dense = None, 1.0, None
        d.qpos[:6] = d.ctrl[:6] = self.arm.home_q
        d.qpos[6:8] = d.ctrl[6:8] = FINGER_TRAVEL
        self.task_state = {}
        self.task.reset(self, self.rng, self.variation_spec)
        mujoco.mj_forward(m, d)
        for _ in range(50):  # let objects settle on the table
            mujoco.mj_step(m, d)
        self._steps, self._done = 0, False
        return self._observe(), self._info(success=False, failure=None)

    def step(self, action: Sequence[float]) -> tuple[dict, float, bool, bool, dict]:
        """One macro-step. An action that is not 8 finite real numbers with a non-zero quaternion
        ends the episode with failure "invalid_action" (info["failure_detail"] says why); an
        exception raised while executing (a task hook) propagates without counting the step."""
        if self._done:
            raise RuntimeError("episode has ended: call env.reset() before env.step()")
        a, problem = self._parse_action(action)
        failure = self._execute(a)
        success = failure is None and self.task.success(self)
        self._steps += 1
        terminated = success or failure is not None
        truncated = not terminated and self._steps >= self.task.max_steps
        self._done = terminated or truncated
        info = self._info(success=success, failure=failure)
        if problem:
            info["failure_detail"] = f"action {problem}"
        return self._observe(), float(success), terminated, truncated, info

    def privileged(self) -> dict:
        """Ground truth for scripted experts: the task's dict (see each Task.privileged) plus
        tcp_pose (7,), gripper_open, joint_positions (6,), held (body name or None)."""
        out = self.task.privileged(self)
        out.update(tcp_pose=self.arm.tcp_pose(), gripper_open=self._gripper_cmd,
                   joint_positions=self.data.qpos[:6].copy(), held=self._held)
        return out

    def render(self) -> np.ndarray:
        """The first camera's RGB view of the current state, (H, W, 3) uint8: gymnasium's "rgb_array"."""
        return self.cameras.render(self.data)["rgb"][0]

    def close(self) -> None:
        """Free the cameras' GL context (idempotent); the env cannot observe afterwards."""
        if getattr(self, "cameras", None) is not None:
            self.cameras.close()

    def _info(self, success: bool, failure: str | None) -> dict:
        spec = self.variation_spec
        info = {"instructions": self.task.instructions(spec), "success": bool(success), "failure": failure,
                "variation": {"id": self.variation_id, "spec": {k: list(v) for k, v in spec.items()}},
                "step": self._steps}
        if self.record_dense and self._dense is not None:
            info["dense"] = {k: np.asarray(v, np.float32) for k, v in self._dense.items()}
        return info

    # --- observation -----------------------------------------------------------------------
    def _observe(self) -> dict:
        """The observation: the cameras' views (Cameras.render) and the robot's state, in the
        order of the module docstring's API."""
        views = self.cameras.render(self.data)  # refreshes the kinematics that tcp_pose reads
        obs = {"rgb": views["rgb"], "gripper_pose": self.arm.tcp_pose().astype(np.float32),
               "gripper_open": np.float32(self._gripper_cmd), "intrinsics": views["intrinsics"],
               "extrinsics": views["extrinsics"], "joint_positions": self.data.qpos[:6].astype(np.float32)}
        if "depth" in views:
            obs["depth"], obs["pcd"] = views["depth"], views["pcd"]
        return obs

    # --- macro-step execution (move arm, then gripper) -------------------------------------
    def _execute(self, a: np.ndarray | None) -> str | None:
        """Runs one macro-step of an action checked by _parse_action (None: it was invalid);
        returns a failure name or None. Task on_tick hooks run every physics step."""
        self._dense = {k: [] for k in ("joint_velocities", "gripper_open", "gripper_pose", "joint_positions")} \
            if self.record_dense else None
        if a is None:
            return "invalid_action"
        pos = a[:3]  # a[3:7]: a unit quaternion already
        if np.any(pos < WORKSPACE[0]) or np.any(pos > WORKSPACE[1]):
            return "unreachable"
        q_goal = self.arm.solve_ik(pos, a[3:7], self.data.ctrl[:6].copy(), self.rng)
        if q_goal is None:
            return "ik_failed"
        # Joint-space minimum-jerk path, simulated tick by tick (the arm can push objects).
        q0 = self.data.ctrl[:6].copy()
        dist = float(np.max(np.abs(q_goal - q0)))
        n_ticks = int(np.clip(math.ceil(dist / 1.0 / (TICK_STEPS * TIMESTEP)), 6, 60))
        s = np.arange(1, n_ticks * TICK_STEPS + 1) / (n_ticks * TICK_STEPS)
        profile = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5  # minimum-jerk
        path = q0 + profile[:, None] * (q_goal - q0)  # (n_ticks*TICK_STEPS, 6)
        failure = self._simulate(path)
        for _ in range(10):  # come to rest at the target
            if failure is not None or np.max(np.abs(self.data.qvel[:6])) < 0.02:
                break
            failure = self._simulate(np.repeat(q_goal[None], TICK_STEPS, 0))
        # Gripper phase (only when the state changes), the arm holding still.
        want = 1.0 if a[7] > 0.5 else 0.0
        if failure is None and want != self._gripper_cmd:
            self._gripper_cmd = want
            if want == 1.0 and self._held is not None:
                self.data.eq_active[self.weld_ids[self._held]] = 0
                self._held = None
            self.data.ctrl[6:8] = FINGER_TRAVEL * want
            failure = self._simulate(np.repeat(q_goal[None], 6 * TICK_STEPS, 0))
            if want == 0.0:
                self._grasp()
        return failure or self.task.failure(self)

    def _simulate(self, path: np.ndarray) -> str | None:
        """One physics step per row of path (arm joint references); records dense ticks."""
        m, d, task = self.model, self.data, self.task
        for i in range(len(path)):
            d.ctrl[:6] = path[i]
            mujoco.mj_step(m, d)
            task.on_tick(self)
            if "failure" in self.task_state:
                break
            if self._dense is not None and (i + 1) % TICK_STEPS == 0:
                mujoco.mj_kinematics(m, d)
                self._dense["joint_velocities"].append(d.qvel[:6].copy())
                self._dense["joint_positions"].append(d.qpos[:6].copy())
                self._dense["gripper_open"].append(self._gripper_cmd)
                self._dense["gripper_pose"].append(self.arm.tcp_pose())
        return self.task_state.get("failure")

    def _grasp(self) -> None:
        """Grasp rule (Sec. 3): an object touching both fingers after closing gets welded to the hand."""
        m, d = self.model, self.data
        if not self.weld_ids or np.sum(d.qpos[6:8]) < 0.004:
            return
        n = d.ncon
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        b1, b2 = m.geom_bodyid[g1], m.geom_bodyid[g2]
        for name, eq in self.weld_ids.items():
            body = m.body(name).id
            touching = [np.any(((g1 == f) & (b2 == body)) | ((g2 == f) & (b1 == body))) for f in self.finger_geoms]
            if all(touching):
                p1, q1 = d.xpos[self.hand_body], d.xquat[self.hand_body]
                R1 = d.xmat[self.hand_body].reshape(3, 3)
                m.eq_data[eq, 3:6] = R1.T @ (d.xpos[body] - p1)  # pose of the object in the hand frame
                m.eq_data[eq, 6:10] = quat_mul(q1 * np.array([1, -1, -1, -1]), d.xquat[body])
                d.eq_active[eq] = 1
                self._held = name
                return


# ----------------------------------------------------------------------------------------------
# Tasks
# ----------------------------------------------------------------------------------------------
OBJECT_REGION = (np.array([0.38, -0.25]), np.array([0.66, 0.25]))  # xy where objects are placed


def _sample_xy(rng: np.random.Generator, n: int, min_dist: float, lo=OBJECT_REGION[0],
               hi=OBJECT_REGION[1]) -> np.ndarray:
    """n positions (n,2) uniformly in [lo, hi], pairwise >= min_dist apart (rejection sampling)."""
    for _ in range(1000):
        xy = rng.uniform(lo, hi, size=(n, 2))
        dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(n) * 1e9
        if dist.min() >= min_dist:
            return xy
    raise RuntimeError(f"could not place {n} objects {min_dist} m apart in {lo}..{hi}")


def _other_colours(rng: np.random.Generator, exclude: Sequence[str], n: int) -> list[str]:
    pool = [c for c in COLOURS if c not in exclude]
    return [pool[i] for i in rng.choice(len(pool), size=n, replace=False)]


class Task(abc.ABC):
    """Base class. A task object is a stateless description shared by all envs; per-episode state
    lives in env.task_state (a dict reset to {} before Task.reset).

    To add a task: subclass, set name / category (one of CATEGORIES) / max_steps (macro-steps) /
    graspables (bodies with a free joint named like the body, which the grasp rule may weld), and
    implement
      xml()                    MJCF <worldbody> fragment from primitives, using OBJ_BITS (collides)
                               or VISUAL; unique names; geoms named so reset() can colour them
      reset(env, rng, spec)    per-seed placement/colours via env.model.body(..).pos (static bodies),
                               env.set_free_pose (free bodies), env.set_colour; use rng only
      success(env) -> bool     goal test on the physics state, after every macro-step
      privileged(env) -> dict  the ground truth a scripted expert needs (document it in the docstring)
      templates(colours)       >= 3 instruction strings for the spec's colours ([] if none)
    and optionally extra_xml() (top-level MJCF: contact excludes, tendons), on_tick(env) (every
    physics step; set env.task_state["failure"] = "..." to end the episode there) and failure(env)
    (after every macro-step). Register the instance in TASKS. Example:

        class PickAndLift(Task):
            name, category, max_steps, graspables = "pick_and_lift", "rotation_invariant", 6, ("cube",)
            def xml(self):
                return ('<body name="cube"><joint name="cube" type="free"/>'
                        f'<geom name="cube" type="box" size=".025 .025 .025" {OBJ_BITS}/></body>')
            def reset(self, env, rng, spec):
                env.set_free_pose("cube", [*_sample_xy(rng, 1, 0)[0], .025])
                env.set_colour(["cube"], "red")
            def success(self, env): return env.held == "cube" and env.body_pose("cube")[0][2] > 0.2
            def privileged(self, env): return {"cube": {"pos": env.body_pose("cube")[0], "size": .05}}
            def templates(self, colours):
                return ["pick up the red cube", "lift the red block", "grasp the red cube and lift it"]

    Multi-variation colour tasks derive from ColourSequenceTask (variations, split, spec parsing).
    """
    name: str = ""
    category: str = ""
    max_steps: int = 10
    graspables: tuple[str, ...] = ()

    # --- variations ------------------------------------------------------------------------
    def variation_specs(self) -> list[dict]:
        return [{}]

    @property
    def n_variations(self) -> int:
        return len(self.variation_specs())

    def variation_ids(self, split: str) -> list[int]:
        n = self.n_variations
        if split not in ("train", "test", "all"):
            raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
        if n == 1:
            return [0]
        return {"train": list(range(n // 2)), "test": list(range(n // 2, n)), "all": list(range(n))}[split]

    def parse_spec(self, spec: dict) -> dict:
        if spec:
            raise ValueError(f"task {self.name!r} has a single variation, got spec {spec!r}")
        return {}

    def resolve_variation(self, v: int | dict) -> tuple[int | None, dict]:
        """Variation id or spec dict -> (id or None if the spec is not one of the listed, spec)."""
        specs = self.variation_specs()
        if isinstance(v, dict):
            spec = self.parse_spec(v)
            return (specs.index(spec) if spec in specs else None), spec
        if isinstance(v, (bool, float)) or not isinstance(v, (int, np.integer)) or not 0 <= v < len(specs):
            raise ValueError(f"variation {v!r} of task {self.name!r}: expected an id in [0, {len(specs)}) "
                             "or a spec dict")
        return int(v), specs[int(v)]

    def instructions(self, spec: dict, kind: str = "synthetic") -> list[str]:
        if kind not in ("synthetic", "corrupted"):
            raise ValueError(f"instruction kind must be 'synthetic' or 'corrupted', got {kind!r}")
        colours = list(next(iter(spec.values()), []))
        if kind == "corrupted":
            colours = [SYNONYMS[c] for c in colours]
        return self.templates(colours)

    # --- to implement ----------------------------------------------------------------------
    @abc.abstractmethod
    def xml(self) -> str:
        """See the class docstring."""

    def extra_xml(self) -> str:
        """Optional top-level MJCF (e.g. <contact><exclude .../></contact>, tendons)."""
        return ""

    @abc.abstractmethod
    def reset(self, env: Env, rng: np.random.Generator, spec: dict) -> None:
        """See the class docstring."""

    @abc.abstractmethod
    def success(self, env: Env) -> bool:
        """See the class docstring."""

    @abc.abstractmethod
    def privileged(self, env: Env) -> dict:
        """See the class docstring."""

    @abc.abstractmethod
    def templates(self, colours: list[str]) -> list[str]:
        """See the class docstring."""

    def on_tick(self, env: Env) -> None:
        pass

    def paraphrase(self, colours: list[str], rng: np.random.Generator) -> str:
        """One instruction of the variation's meaning from the paraphrase grammar (`paraphrases`);
        tasks without a grammar refuse."""
        raise ValueError(f"task {self.name!r} has no paraphrase grammar; tasks with one: {list(PARAPHRASED_TASKS)}")

    def failure(self, env: Env) -> str | None:
        return env.task_state.get("failure")


class ColourSequenceTask(Task):
    """Multi-variation tasks whose variation is an ordered list of 1-3 distinct palette colours
    (appendix C). 200 variations: ids 0-99 train, 100-199 unseen test; the two splits share no
    colour sequence and each holds 10 / 30 / 60 sequences of length 1 / 2 / 3."""
    key: str = ""  # spec key, e.g. "buttons"
    variation_seed: int = 0  # fixed: the split never changes
    per_split = {1: 10, 2: 30, 3: 60}

    def variation_specs(self) -> list[dict]:
        if "_specs" not in self.__dict__:
            rng = np.random.default_rng(self.variation_seed)
            train, test = [], []
            for length, n in self.per_split.items():
                seqs: list[tuple[str, ...]] = []
                while len(seqs) < 2 * n:
                    seq = tuple(COLOURS[i] for i in rng.choice(len(COLOURS), size=length, replace=False))
                    if seq not in seqs:
                        seqs.append(seq)
                train += seqs[:n]
                test += seqs[n:]
            self._specs = [{self.key: list(s)} for s in train + test]
        return self._specs

    def parse_spec(self, spec: dict) -> dict:
        if not isinstance(spec, dict) or set(spec) != {self.key}:
            raise ValueError(f"task {self.name!r} expects a spec {{'{self.key}': [colours]}}, got {spec!r}")
        seq = spec[self.key]
        if isinstance(seq, str) or not isinstance(seq, (list, tuple)) or not 1 <= len(seq) <= 3:
            raise ValueError(f"{self.key} must be a list of 1 to 3 colours, got {seq!r}")
        for c in seq:
            if c not in PALETTE:
                raise ValueError(f"unknown colour {c!r} in {self.key}; palette: {', '.join(COLOURS)}")
        if len(set(seq)) != len(seq):
            raise ValueError(f"{self.key} colours must be distinct, got {list(seq)!r}")
        return {self.key: list(seq)}


# --- buttons ----------------------------------------------------------------------------------
BUTTON_RADIUS, BUTTON_TRAVEL, BUTTON_PRESSED = 0.02, 0.012, 0.003  # cap radius, travel, "pressed" (m)
BUTTON_TOP = 0.027  # cap top above the table at rest (m)


class _ButtonsBase(Task):
    """Spring-loaded buttons: a coloured base and a coloured cap on a vertical slide joint that
    springs back, so a pressed button looks like an unpressed one. A press = the cap moved down by
    more than 3 mm (counted once per push), detected on every physics tick."""
    n_buttons = 1
    max_steps = 6

    def xml(self) -> str:
        return "".join(f"""
    <body name="button{i}" pos="0.5 {0.2 * i} 0">
      <geom name="button{i}_base" type="cylinder" size="0.03 0.0075" pos="0 0 0.0075" {OBJ_BITS}/>
      <body name="button{i}_cap" pos="0 0 {BUTTON_TOP - 0.006}" gravcomp="1">
        <joint name="button{i}" type="slide" axis="0 0 1" range="{-BUTTON_TRAVEL} 0" stiffness="300" springref="0"
               damping="3"/>
        <geom name="button{i}_cap" type="cylinder" size="{BUTTON_RADIUS} 0.006" mass="0.02" {OBJ_BITS}/>
      </body>
    </body>""" for i in range(self.n_buttons))

    def extra_xml(self) -> str:  # the cap sinks into its (static) base
        return "<contact>" + "".join(f'<exclude body1="button{i}" body2="button{i}_cap"/>'
                                     for i in range(self.n_buttons)) + "</contact>"

    def place_buttons(self, env: Env, rng: np.random.Generator, colours: list[str]) -> None:
        xy = _sample_xy(rng, self.n_buttons, min_dist=0.12)
        for i, c in enumerate(colours):
            env.model.body(f"button{i}").pos[:2] = xy[i]
            env.set_colour([f"button{i}_base", f"button{i}_cap"], c)
        env.task_state.update(colours=list(colours), pressed=[], down=np.zeros(self.n_buttons, bool),
                              adr=np.array([env.model.joint(f"button{i}").qposadr[0] for i in range(self.n_buttons)]))

    def on_tick(self, env: Env) -> None:
        st = env.task_state
        z = env.data.qpos[st["adr"]]
        new = (z < -BUTTON_PRESSED) & ~st["down"]
        st["down"] = (z < -BUTTON_PRESSED) | (st["down"] & (z < -BUTTON_PRESSED / 2))  # hysteresis
        for i in np.flatnonzero(new):
            st["pressed"].append(st["colours"][i])
            self.check_press(env)

    def check_press(self, env: Env) -> None:
        pass

    def privileged(self, env: Env) -> dict:
        """buttons: list of {colour, pos (cap top centre at rest, (3,)), radius, travel, depression
        (current, m)}; pressed: colours in press order."""
        st = env.task_state
        buttons = [{"colour": c, "pos": env.model.body(f"button{i}").pos + [0, 0, BUTTON_TOP],
                    "radius": BUTTON_RADIUS, "travel": BUTTON_TRAVEL,
                    "depression": float(-env.data.qpos[st["adr"][i]])} for i, c in enumerate(st["colours"])]
        return {"buttons": buttons, "pressed": list(st["pressed"])}


class PushButton(_ButtonsBase):
    """push_button (rotation_invariant): one button of a random palette colour; success once it is
    pressed. privileged(): buttons (one entry), pressed."""
    name, category, max_steps = "push_button", "rotation_invariant", 6

    def reset(self, env, rng, spec):
        self.place_buttons(env, rng, _other_colours(rng, [], 1))

    def success(self, env):
        return len(env.task_state["pressed"]) > 0

    def templates(self, colours):
        return ["push the button", "press the button", "push down the button"]


class PushButtons(_ButtonsBase, ColourSequenceTask):
    """push_buttons (planning): three buttons of distinct colours; the variation is the ordered list
    of 1-3 colours to press, the other buttons get other random colours per seed. Success when
    exactly those buttons were pressed in that order; pressing a button outside the list ends the
    episode with failure "wrong_button", a listed one out of order with "wrong_order".
    privileged(): buttons (list of 3), pressed, targets (the colours to press, in order)."""
    name, category, max_steps = "push_buttons", "planning", 15
    n_buttons, key, variation_seed = 3, "buttons", 2022

    def reset(self, env, rng, spec):
        targets = spec["buttons"]
        colours = list(targets) + _other_colours(rng, targets, 3 - len(targets))
        colours = [colours[i] for i in rng.permutation(3)]
        self.place_buttons(env, rng, colours)
        env.task_state["targets"] = list(targets)

    def check_press(self, env):
        st = env.task_state
        pressed, targets = st["pressed"], st["targets"]
        if pressed[-1] not in targets:
            st["failure"] = "wrong_button"
        elif pressed != targets[:len(pressed)]:
            st["failure"] = "wrong_order"

    def success(self, env):
        return env.task_state["pressed"] == env.task_state["targets"]

    def privileged(self, env):
        return {**super().privileged(env), "targets": list(env.task_state["targets"])}

    def paraphrase(self, colours, rng):
        return sequence_paraphrase(colours, rng, ("press", "push", "push down", "hit", "tap"), "button", "buttons")

    def templates(self, colours):
        first, rest = colours[0], colours[1:]
        return ["push the %s button" % first + "".join(", then push the %s button" % c for c in rest),
                "press the %s button" % first + "".join(", then press the %s one" % c for c in rest),
                "push down the button with the %s base" % first + "".join(", then the %s one" % c for c in rest)]


# --- reach_target -------------------------------------------------------------------------
class ReachTarget(Task):
    """reach_target (rotation_invariant): a red target sphere and two distractor spheres of other
    random colours float above the table (no collisions); success when the TCP is within 3 cm of
    the target centre. privileged(): target {pos, radius, colour}, distractors [{pos, radius, colour}]."""
    name, category, max_steps = "reach_target", "rotation_invariant", 4
    radius, success_dist = 0.025, 0.03
    balls = ("target", "distractor0", "distractor1")

    def xml(self):
        return "".join(f'<body name="{b}" pos="0.5 0 0.2">'
                       f'<geom name="{b}" type="sphere" size="{self.radius}" {VISUAL}/></body>'
                       for b in self.balls)

    def reset(self, env, rng, spec):
        colours = ["red"] + _other_colours(rng, ["red"], 2)
        for _ in range(1000):
            pts = rng.uniform([0.3, -0.3, 0.1], [0.65, 0.3, 0.4], size=(3, 3))
            if min(np.linalg.norm(pts[i] - pts[j]) for i in range(3) for j in range(i)) > 0.12:
                break
        for b, c, p in zip(self.balls, colours, pts):
            env.model.body(b).pos[:] = p
            env.set_colour([b], c)
        env.task_state["colours"] = colours

    def success(self, env):
        tcp = env.data.site_xpos[env.arm.tcp_site]
        return bool(np.linalg.norm(tcp - env.model.body("target").pos) < self.success_dist)

    def privileged(self, env):
        balls = [{"pos": env.model.body(b).pos.copy(), "radius": self.radius, "colour": c}
                 for b, c in zip(self.balls, env.task_state["colours"])]
        return {"target": balls[0], "distractors": balls[1:]}

    def templates(self, colours):
        return ["reach the red target", "reach the red ball", "touch the red sphere with the gripper"]


# --- tower ----------------------------------------------------------------------------------
CUBE_SIZE = 0.05  # edge (m)


class Tower(ColourSequenceTask):
    """tower (long_term): three cubes of distinct colours and a flat square target area; the
    variation is the ordered list of 1-3 colours, bottom to top. Success when exactly those cubes
    stand stacked in that order on the target (bottom cube centre inside the target square and on
    the table, each next cube centred within half an edge on the one below, one edge higher), no
    other cube on the target and nothing held. Three cubes take > 10 macro-steps (about 4 per cube:
    above, down + close, up + over the target, down + open, plus retreats), hence long_term and
    max_steps = 30. A cube falling off the table ends the episode ("object_off_table").
    privileged(): blocks [{colour, pos (centre), quat (xyzw), size (edge)}], target {pos, size},
    order (the spec colours, bottom to top)."""
    name, category, max_steps = "tower", "long_term", 30
    key, variation_seed = "blocks", 2023
    graspables = ("block0", "block1", "block2")
    target_size = 0.08

    def xml(self):
        cubes = "".join(f"""
    <body name="block{i}" pos="0.5 {0.1 * i} {CUBE_SIZE / 2}">
      <joint name="block{i}" type="free"/>
      <geom name="block{i}" type="box" size="{CUBE_SIZE / 2} {CUBE_SIZE / 2} {CUBE_SIZE / 2}" friction="1 0.01 0.001"
            {OBJ_BITS}/>
    </body>""" for i in range(3))
        h = self.target_size / 2
        return cubes + (f'<body name="tower_target" pos="0.5 -0.2 0"><geom name="tower_target" type="box" '
                        f'size="{h} {h} 0.0005" pos="0 0 0.0005" rgba="0.2 0.2 0.25 1" {VISUAL}/></body>')

    def reset(self, env, rng, spec):
        order = spec["blocks"]
        colours = list(order) + _other_colours(rng, order, 3 - len(order))
        colours = [colours[i] for i in rng.permutation(3)]
        xy = _sample_xy(rng, 4, min_dist=0.11)
        for i, c in enumerate(colours):
            env.set_free_pose(f"block{i}", [*xy[i], CUBE_SIZE / 2], yaw_quat(rng.uniform(-math.pi / 4, math.pi / 4)))
            env.set_colour([f"block{i}"], c)
        env.model.body("tower_target").pos[:2] = xy[3]
        env.task_state.update(colours=colours, order=list(order))

    def _cube(self, env, colour):
        return env.data.body(f"block{env.task_state['colours'].index(colour)}").xpos

    def success(self, env):
        st, target = env.task_state, env.model.body("tower_target").pos
        if env.held is not None:
            return False
        h = self.target_size / 2
        below = None
        for c in st["order"]:
            p = self._cube(env, c)
            if below is None:
                ok = np.all(np.abs(p[:2] - target[:2]) < h) and abs(p[2] - CUBE_SIZE / 2) < 0.01
            else:
                ok = np.linalg.norm(p[:2] - below[:2]) < CUBE_SIZE / 2 and abs(p[2] - below[2] - CUBE_SIZE) < 0.01
            if not ok:
                return False
            below = p
        others = [self._cube(env, c) for c in st["colours"] if c not in st["order"]]
        return all(np.any(np.abs(p[:2] - target[:2]) >= h) for p in others)

    def failure(self, env):
        if any(env.data.body(f"block{i}").xpos[2] < -0.05 for i in range(3)):
            return "object_off_table"
        return None

    def privileged(self, env):
        st = env.task_state
        blocks = [{"colour": c, "pos": env.data.body(f"block{i}").xpos.copy(),
                   "quat": wxyz_to_xyzw(env.data.body(f"block{i}").xquat), "size": CUBE_SIZE}
                  for i, c in enumerate(st["colours"])]
        return {"blocks": blocks, "order": list(st["order"]),
                "target": {"pos": env.model.body("tower_target").pos.copy(), "size": self.target_size}}

    def paraphrase(self, colours, rng):
        return tower_paraphrase(colours, rng)

    def templates(self, colours):
        n = len(colours)
        cube_s = "block" if n == 1 else "blocks"
        step = "stack the %s block." % colours[0]
        if n > 1:
            step += (" stack the %s block on top of it" % colours[1]
                     + (", then add the %s cube." % colours[2] if n > 2 else "."))
        return ["stack the %s %s" % (", ".join(colours), cube_s), step,
                "place the %s cube on the target" % colours[0]
                + "".join(", then put the %s cube on top of it" % c for c in colours[1:])]


# --- helpers for the single-variation tabletop tasks below ----------------------------------
def _g(kind: str, size, pos=(0, 0, 0), name: str = "", bits: str = OBJ_BITS, rgba=None, yaw: float | None = None,
       friction: float | None = None, extra: str = "") -> str:
    """One MJCF geom: kind box/cylinder/sphere, size and pos in the body frame, optional rgba, yaw,
    sliding friction and extra attributes."""
    attrs = f'name="{name}" ' if name else ""
    attrs += f'type="{kind}" size="{_fmt(size)}" pos="{_fmt(pos)}"'
    attrs += f' euler="0 0 {yaw:.6f}"' if yaw is not None else ""
    attrs += f' rgba="{_fmt(rgba)}"' if rgba is not None else ""
    attrs += f' friction="{friction} 0.01 0.001"' if friction is not None else ""
    return f"<geom {attrs} {bits} {extra}/>"


def _tube(prefix: str, r_in: float, wall: float, z0: float, z1: float, n: int = 12, rgba=None) -> str:
    """An open tube (cup wall, umbrella stand) from n boxes: inner radius r_in, from z0 to z1."""
    r, half_len = r_in + wall / 2, (r_in + wall) * math.tan(math.pi / n)
    return "".join(_g("box", (wall / 2, half_len, (z1 - z0) / 2), (r * math.cos(a), r * math.sin(a), (z0 + z1) / 2),
                      f"{prefix}{i}", rgba=rgba, yaw=a) for i, a in enumerate(2 * math.pi * np.arange(n) / n))


def _colour_body(env: Env, body: str, colour: str) -> None:
    """Colour every geom of a body."""
    env.model.geom_rgba[env.model.geom_bodyid == env.model.body(body).id] = _rgba(colour)


def _local_xy(env: Env, point: np.ndarray, body: str) -> np.ndarray:
    """xy of a world point in the frame of a (static, upright) body."""
    b = env.data.body(body)
    return (b.xmat.reshape(3, 3).T @ (np.asarray(point) - b.xpos))[:2]


def _free(env: Env, body: str) -> dict:
    p, q = env.body_pose(body)
    return {"pos": p, "quat": wxyz_to_xyzw(q)}


def _place_static(env: Env, body: str, xy, yaw: float = 0.0) -> None:
    env.model.body(body).pos[:2] = xy
    env.model.body(body).quat[:] = yaw_quat(yaw)


# --- pick_and_lift --------------------------------------------------------------------------
class PickAndLift(Task):
    """pick_and_lift (rotation_invariant): a red cube and two distractor cubes of other random
    colours (5 cm, random yaw) and a small green target sphere (visual only: nothing collides with
    it) 15-30 cm above the object area. Opaque: MuJoCo draws a translucent geom without writing
    depth, so it would be in the RGB images but missing from the depth and point cloud. Success
    when the red cube is held with its centre within 4 cm of the target centre. A down-pointing
    gripper never needs to turn: the 11 cm opening spans the cube's 7 cm diagonal and the grasp
    rule welds whatever touches both fingers.
    privileged(): cubes [{colour, pos, quat (xyzw), size (edge)}] (cubes[0] is the red one),
    target {pos, radius}."""
    name, category, max_steps = "pick_and_lift", "rotation_invariant", 8
    graspables = ("cube0", "cube1", "cube2")
    target_radius, success_dist = 0.02, 0.04

    def xml(self):
        h = CUBE_SIZE / 2
        cubes = "".join(f'<body name="cube{i}" pos="0.5 {0.1 * i} {h}"><joint name="cube{i}" type="free"/>'
                        f'{_g("box", (h, h, h), name=f"cube{i}")}</body>'
                        for i in range(3))
        return cubes + (f'<body name="lift_target" pos="0.5 0 0.2">'
                        f'{_g("sphere", (self.target_radius,), bits=VISUAL, rgba=(0, 1, 0, 1))}</body>')

    def reset(self, env, rng, spec):
        colours = ["red"] + _other_colours(rng, ["red"], 2)
        xy = _sample_xy(rng, 3, min_dist=0.12)
        for i, c in enumerate(colours):
            env.set_free_pose(f"cube{i}", [*xy[i], CUBE_SIZE / 2], yaw_quat(rng.uniform(-math.pi / 4, math.pi / 4)))
            env.set_colour([f"cube{i}"], c)
        env.model.body("lift_target").pos[:] = [*rng.uniform(*OBJECT_REGION), rng.uniform(0.15, 0.3)]
        env.task_state["colours"] = colours

    def success(self, env):
        d = np.linalg.norm(env.data.body("cube0").xpos - env.model.body("lift_target").pos)
        return env.held == "cube0" and bool(d < self.success_dist)

    def privileged(self, env):
        cubes = [{"colour": c, **_free(env, f"cube{i}"), "size": CUBE_SIZE}
                 for i, c in enumerate(env.task_state["colours"])]
        target = {"pos": env.model.body("lift_target").pos.copy(), "radius": self.target_radius}
        return {"cubes": cubes, "target": target}

    def templates(self, colours):
        return ["pick up the red block and lift it up to the target", "grasp the red block to the target",
                "lift the red block up to the target"]


# --- pick_up_cup ----------------------------------------------------------------------------
CUP_RADIUS, CUP_HEIGHT, CUP_WALL = 0.04, 0.09, 0.006  # outer radius, height, wall thickness (m)


class PickUpCup(Task):
    """pick_up_cup (multimodal): a red cup and a cup of another random colour (8 cm wide, 9 cm tall:
    a tube of 12 wall boxes on a bottom disc, which alone touches the table). Success when the red
    cup is held with its bottom more than 10 cm above the table. It can be grasped around its body
    (the cup fits the 11 cm opening) or by its rim (one finger inside, one outside): several ways
    to solve it.
    privileged(): cups [{colour, pos (bottom centre), quat (xyzw), radius (outer), height, wall}]
    (cups[0] is the red one)."""
    name, category, max_steps = "pick_up_cup", "multimodal", 8
    graspables = ("cup0", "cup1")
    lift = 0.1

    def xml(self):
        return "".join(f'<body name="cup{i}" pos="0.5 {0.2 * i} 0"><joint name="cup{i}" type="free"/>'
                       + _tube(f"cup{i}_wall", CUP_RADIUS - CUP_WALL, CUP_WALL, 0.002, CUP_HEIGHT)
                       + _g("cylinder", (CUP_RADIUS - 0.002, 0.003), (0, 0, 0.003), f"cup{i}_bottom") + "</body>"
                       for i in range(2))

    def reset(self, env, rng, spec):
        colours = ["red"] + _other_colours(rng, ["red"], 1)
        xy = _sample_xy(rng, 2, min_dist=0.16)
        for i, c in enumerate(colours):
            env.set_free_pose(f"cup{i}", [*xy[i], 0.0], yaw_quat(rng.uniform(-math.pi, math.pi)))
            _colour_body(env, f"cup{i}", c)
        env.task_state["colours"] = colours

    def success(self, env):
        return env.held == "cup0" and bool(env.data.body("cup0").xpos[2] > self.lift)

    def privileged(self, env):
        return {"cups": [{"colour": c, **_free(env, f"cup{i}"), "radius": CUP_RADIUS, "height": CUP_HEIGHT,
                          "wall": CUP_WALL} for i, c in enumerate(env.task_state["colours"])]}

    def templates(self, colours):
        return ["pick up the red cup", "grasp the red cup and lift it", "lift the red cup"]


# --- slide_block_to_target -----------------------------------------------------------------
class SlideBlockToTarget(Task):
    """slide_block_to_target (tools): a flat 7x7x4 cm block and a 10 cm green target square on the
    table, 15-22 cm apart, a face of the block turned towards the target within +-15 deg. The block
    is not graspable (the grasp rule never welds it): it can only be pushed, the closed gripper
    being the tool. Success when the block's centre lies inside the target square and the block
    rests on the table.
    privileged(): block {pos, quat (xyzw), size (half sizes)}, target {pos, size (side)}."""
    name, category, max_steps = "slide_block_to_target", "tools", 8
    half, target_size = (0.035, 0.035, 0.02), 0.10  # block half sizes (flat: pushed, it slides, never tips)

    def xml(self):
        (hx, hy, hz), t = self.half, self.target_size / 2
        block = _g("box", (hx, hy, hz), name="block", rgba=(0.85, 0.1, 0.1, 1))
        target = _g("box", (t, t, 0.0005), (0, 0, 0.0005), bits=VISUAL, rgba=(0, 0.6, 0, 1))
        return (f'<body name="block" pos="0.5 0 {hz}"><joint name="block" type="free"/>{block}</body>'
                f'<body name="slide_target" pos="0.5 0.2 0">{target}</body>')

    def reset(self, env, rng, spec):
        for _ in range(1000):
            block, target = rng.uniform(*OBJECT_REGION, size=(2, 2))
            if 0.15 <= np.linalg.norm(target - block) <= 0.22:
                break
        yaw = math.atan2(*(target - block)[::-1]) + rng.uniform(-math.pi / 12, math.pi / 12)  # a face to the target
        env.set_free_pose("block", [*block, self.half[2]], yaw_quat(yaw))
        env.model.body("slide_target").pos[:2] = target

    def success(self, env):
        p, t = env.data.body("block").xpos, env.model.body("slide_target").pos
        return bool(np.all(np.abs(p[:2] - t[:2]) < self.target_size / 2) and p[2] < 2 * self.half[2])

    def privileged(self, env):
        return {"block": {**_free(env, "block"), "size": np.array(self.half)},
                "target": {"pos": env.model.body("slide_target").pos.copy(), "size": self.target_size}}

    def templates(self, colours):
        return ["slide the block to target", "slide the block onto the target",
                "push the block until it is sitting on top of the target",
                "cover the target with the block by pushing the block in its direction"]


# --- put_knife_on_chopping_board --------------------------------------------------------------
KNIFE_HANDLE = (0.05, 0.011, 0.011)  # handle half sizes: 10 cm long, 2.2 cm square section
KNIFE_BLADE = (0.065, 0.016, 0.002)  # blade half sizes: 13 cm long, 3.2 cm wide, 4 mm thick
BOARD = (0.15, 0.09, 0.01)  # chopping board half sizes


class PutKnifeOnChoppingBoard(Task):
    """put_knife_on_chopping_board (precision): a knife (a 2.2 cm high handle box and a 4 mm thin
    blade, 23 cm long, random yaw) lying flat on the table and a 30x18 cm chopping board (random
    yaw within +-30 deg) on the other side. The handle is low: the fingertips must end up between the
    table and the 2.2 cm handle top, turned to the knife's yaw (a precise grasp). Success when the
    knife lies on the board (handle end and blade tip inside the board, at the board's height) and
    is not held. The knife frame: origin at the handle/blade joint, handle centre at (-0.05, 0, 0),
    blade along +x; its origin is 1.1 cm above what it lies on.
    privileged(): knife {pos (origin), quat (xyzw), handle (centre, world), tip, end (world),
    handle_size, blade_size (half sizes)}, board {pos (top centre), quat (xyzw), size (half sizes)}."""
    name, category, max_steps = "put_knife_on_chopping_board", "precision", 10
    graspables = ("knife",)
    tip, end = KNIFE_BLADE[0] * 2, -KNIFE_HANDLE[0] * 2  # blade tip / handle end along the knife x

    def xml(self):
        hx, bx = KNIFE_HANDLE[0], KNIFE_BLADE[0]
        knife = (f'<body name="knife" pos="0.5 0 {KNIFE_HANDLE[2]}"><joint name="knife" type="free"/>'
                 + _g("box", KNIFE_HANDLE, (-hx, 0, 0), "knife_handle", rgba=(0.2, 0.12, 0.08, 1), friction=1.2)
                 + _g("box", KNIFE_BLADE, (bx, 0, KNIFE_BLADE[2] - KNIFE_HANDLE[2]), "knife_blade",
                      rgba=(0.8, 0.8, 0.85, 1))
                 + "</body>")
        board = _g("box", BOARD, (0, 0, BOARD[2]), "board", rgba=(0.85, 0.7, 0.45, 1))
        return knife + f'<body name="board" pos="0.5 0.2 0">{board}</body>'

    def reset(self, env, rng, spec):
        side = rng.choice([-1.0, 1.0])
        board_xy = [rng.uniform(0.47, 0.58), side * rng.uniform(0.14, 0.2)]
        _place_static(env, "board", board_xy, rng.uniform(-math.pi / 6, math.pi / 6))
        yaw = rng.uniform(-math.pi, math.pi)
        centre = np.array([rng.uniform(0.44, 0.6), -side * rng.uniform(0.1, 0.18)])
        origin = centre - 0.015 * np.array([math.cos(yaw), math.sin(yaw)])  # extent centre is 1.5 cm along +x
        env.set_free_pose("knife", [*origin, KNIFE_HANDLE[2]], yaw_quat(yaw))

    def _points(self, env):
        b = env.data.body("knife")
        R = b.xmat.reshape(3, 3)
        return b.xpos + R @ [-KNIFE_HANDLE[0], 0, 0], b.xpos + R @ [self.tip, 0, 0], b.xpos + R @ [self.end, 0, 0]

    def success(self, env):
        if env.held is not None:
            return False
        top = 2 * BOARD[2]
        ok = [np.all(np.abs(_local_xy(env, p, "board")) < BOARD[:2]) and abs(p[2] - top - KNIFE_HANDLE[2]) < 0.012
              for p in self._points(env)[1:]]
        return bool(all(ok))

    def privileged(self, env):
        handle, tip, end = self._points(env)
        board = {"pos": env.data.body("board").xpos + [0, 0, 2 * BOARD[2]],
                 "quat": wxyz_to_xyzw(env.data.body("board").xquat), "size": np.array(BOARD)}
        return {"knife": {**_free(env, "knife"), "handle": handle, "tip": tip, "end": end,
                          "handle_size": np.array(KNIFE_HANDLE), "blade_size": np.array(KNIFE_BLADE)}, "board": board}

    def templates(self, colours):
        return ["put the knife on the chopping board", "place the knife on the chopping board",
                "pick up the knife and leave it on the chopping board",
                "move the knife from the table to the chopping board"]


# --- put_money_in_safe / take_money_out_safe ---------------------------------------------------
SAFE = (0.10, 0.13, 0.24)  # half depth (x), half width (y), height (m) in the safe frame; open towards -x
SAFE_WALL, SAFE_SHELF = 0.012, 0.15  # wall thickness; shelf top height
SAFE_YAW = (math.radians(-35), math.radians(-20))  # the opening turns away from the right shoulder camera
MONEY = (0.07, 0.035, 0.02)  # half sizes of the stack of bank notes


class _SafeBase(Task):
    """A safe: a box (20 cm deep, 26 cm wide, 25 cm tall) open at its front, with a shelf (top at
    15 cm) between two compartments; roof and side walls reach 5 cm past the opening (a hood). It
    stands turned by 20-35 deg so that its opening faces away from the right shoulder camera: roof
    and walls hide the inside from that view (tests check that no pixel of the money on
    the shelf reaches it). Money: a 14x7x4 cm stack of bank notes, grasped across its width with the
    gripper pointing horizontally into the safe (a down-pointing gripper cannot reach under the
    roof). Safe frame: origin at the centre of its footprint on the table, x from the opening
    to the back.
    privileged(): money {pos (centre), quat (xyzw), size (half sizes)}; safe {pos, quat (xyzw),
    size (half depth, half width, height), shelf_z (shelf top), front (world centre of the opening
    at shelf height), axis (world unit vector pointing into the safe)}; put_money_in_safe adds
    stand {pos (top centre), quat, size (half sizes)}."""
    graspables = ("money",)

    def xml(self):
        d, w, h = SAFE
        t = SAFE_WALL
        walls = [((d, w, t / 2), (0, 0, t / 2)), ((d + 0.025, w, t / 2), (-0.025, 0, h - t / 2)),  # floor, roof + visor
                 ((t / 2, w, h / 2), (d - t / 2, 0, h / 2)),  # back
                 ((d + 0.025, t / 2, h / 2), (-0.025, w - t / 2, h / 2)),  # sides, with the hood
                 ((d + 0.025, t / 2, h / 2), (-0.025, t / 2 - w, h / 2)),
                 ((d - t / 2, w - t, t / 2), (-t / 2, 0, SAFE_SHELF - t / 2))]  # shelf
        safe = "".join(_g("box", s, p, f"safe{i}", rgba=(0.3, 0.32, 0.35, 1)) for i, (s, p) in enumerate(walls))
        money = (f'<body name="money" pos="0.5 0 0.2"><joint name="money" type="free"/>'
                 f'{_g("box", MONEY, name="money", rgba=(0.35, 0.6, 0.35, 1), friction=1.2)}</body>')
        return f'<body name="safe" pos="0.6 0 0">{safe}</body>' + money + self.extra_bodies()

    def extra_bodies(self) -> str:
        return ""

    def place_safe(self, env, rng, y_range: tuple[float, float]) -> tuple[np.ndarray, float]:
        xy, yaw = np.array([rng.uniform(0.64, 0.7), rng.uniform(*y_range)]), rng.uniform(*SAFE_YAW)
        _place_static(env, "safe", xy, yaw)
        return xy, yaw

    def to_world(self, env, local) -> np.ndarray:
        b = env.model.body("safe")
        return b.pos + quat_to_matrix(wxyz_to_xyzw(b.quat)) @ np.asarray(local, np.float64)

    def inside(self, env, point) -> bool:
        """A world point lies within the safe's outer box."""
        b = env.model.body("safe")
        local = quat_to_matrix(wxyz_to_xyzw(b.quat)).T @ (np.asarray(point) - b.pos)
        return bool(abs(local[0]) < SAFE[0] and abs(local[1]) < SAFE[1] and -0.01 < local[2] < SAFE[2])

    def money_corners(self, env) -> np.ndarray:
        b = env.data.body("money")
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])  # (8,3)
        return b.xpos + (signs * MONEY) @ b.xmat.reshape(3, 3).T  # (8,3) world

    def privileged(self, env):
        b = env.model.body("safe")
        safe_quat = wxyz_to_xyzw(b.quat)
        safe = {"pos": b.pos.copy(), "quat": safe_quat, "size": np.array(SAFE), "shelf_z": SAFE_SHELF,
                "front": self.to_world(env, [-SAFE[0], 0, SAFE_SHELF]), "axis": quat_to_matrix(safe_quat)[:, 0].copy()}
        return {"money": {**_free(env, "money"), "size": np.array(MONEY)}, "safe": safe}


class PutMoneyInSafe(_SafeBase):
    """put_money_in_safe (visual_occlusion): the money starts on a small stand (its top level with
    the safe's shelf, smaller than the money so that the fingers pass) 8-14 cm in front of the
    safe and 24-30 cm to its left, turned like the safe within +-10 deg. Success when the money lies
    on the shelf entirely inside the safe and is not held. See _SafeBase for the safe and
    privileged()."""
    name, category, max_steps = "put_money_in_safe", "visual_occlusion", 12
    stand = (0.05, 0.025, SAFE_SHELF / 2)  # half sizes

    def extra_bodies(self):
        return (f'<body name="money_stand" pos="0.45 -0.2 0">'
                f'{_g("box", self.stand, (0, 0, SAFE_SHELF / 2), "money_stand", rgba=(0.45, 0.45, 0.5, 1))}</body>')

    def reset(self, env, rng, spec):
        _, yaw = self.place_safe(env, rng, (-0.2, -0.05))
        xy = self.to_world(env, [-SAFE[0] - rng.uniform(0.08, 0.14), rng.uniform(0.24, 0.3), 0])[:2]
        yaw += rng.uniform(-math.pi / 18, math.pi / 18)
        _place_static(env, "money_stand", xy, yaw)
        env.set_free_pose("money", [*xy, SAFE_SHELF + MONEY[2]], yaw_quat(yaw))

    def success(self, env):
        z = env.data.body("money").xpos[2]
        return (env.held is None and all(self.inside(env, p) for p in self.money_corners(env))
                and abs(z - SAFE_SHELF - MONEY[2]) < 0.01)

    def privileged(self, env):
        b = env.model.body("money_stand")
        return {**super().privileged(env), "stand": {"pos": b.pos + [0, 0, SAFE_SHELF], "quat": wxyz_to_xyzw(b.quat),
                                                      "size": np.array(self.stand)}}

    def templates(self, colours):
        return ["put the money away in the safe", "leave the money on the shelf of the safe",
                "place the stack of bank notes on the shelf of the safe"]


class TakeMoneyOutSafe(_SafeBase):
    """take_money_out_safe (visual_occlusion): the money starts on the safe's shelf, 1.5-3 cm behind
    the opening, turned within +-5 deg of the safe. Success when no corner of the money is inside
    the safe's outer box (held, or put anywhere else). See _SafeBase for the safe and privileged()."""
    name, category, max_steps = "take_money_out_safe", "visual_occlusion", 8

    def reset(self, env, rng, spec):
        _, yaw = self.place_safe(env, rng, (-0.1, 0.1))
        local = [-SAFE[0] + MONEY[0] + rng.uniform(0.015, 0.03), rng.uniform(-0.03, 0.03), SAFE_SHELF + MONEY[2]]
        env.set_free_pose("money", self.to_world(env, local), yaw_quat(yaw + rng.uniform(-math.pi / 36, math.pi / 36)))

    def success(self, env):
        return not any(self.inside(env, p) for p in self.money_corners(env))

    def templates(self, colours):
        return ["take the money out of the safe", "take the stack of bank notes out of the safe",
                "remove the money from the safe"]


# --- stack_wine -------------------------------------------------------------------------------
BOTTLE_R, BOTTLE_BODY_H, NECK_R, NECK_Z = 0.03, 0.15, 0.012, (0.17, 0.24)  # bottle radii and heights
RACK_SLOT, RACK_WALL, RACK_H, RACK_BASE = (0.04, 0.045), 0.01, 0.07, 0.01  # slot inner half sizes, walls, base


class StackWine(Task):
    """stack_wine (planning): a wine bottle (6 cm body, 15 cm tall, a narrow neck up to 24 cm) stands
    on the table; a rack with three slots (8x9 cm inner, 7 cm high walls; random yaw within
    +-20 deg) stands elsewhere. Sub-goals: grasp the bottle by the neck (the palm would hit the neck
    when grasping the body), lift it over the 7 cm walls, line it up with a slot (1-1.5 cm
    clearance), lower it in, let go. Success when the bottle stands upright (within 15 deg) on the
    rack's base inside a slot and is not held. Bottle frame: origin at the bottom centre.
    privileged(): bottle {pos (bottom centre), quat (xyzw), radius, neck (centre of the neck, world),
    neck_radius, height}; rack {pos, quat (xyzw), slots [(3,) slot floor centres, world],
    slot_size (inner half sizes), wall_height, base_height}."""
    name, category, max_steps = "stack_wine", "planning", 10
    graspables = ("bottle",)
    slots_y = (-0.1, 0.0, 0.1)  # slot centres along the rack's y

    def xml(self):
        glass = (0.1, 0.35, 0.15, 1)
        bottle = ('<body name="bottle" pos="0.5 0 0"><joint name="bottle" type="free"/>'
                  + _g("cylinder", (BOTTLE_R, BOTTLE_BODY_H / 2), (0, 0, BOTTLE_BODY_H / 2), "bottle_body", rgba=glass)
                  + _g("cylinder", (0.02, 0.01), (0, 0, BOTTLE_BODY_H + 0.01), "bottle_shoulder", rgba=glass)
                  + _g("cylinder", (NECK_R, (NECK_Z[1] - NECK_Z[0]) / 2), (0, 0, sum(NECK_Z) / 2), "bottle_neck",
                       rgba=glass)
                  + "</body>")
        sx, sy = RACK_SLOT
        t, wood = RACK_WALL, (0.55, 0.35, 0.2, 1)
        half_y = 0.15
        geoms = [_g("box", (sx + t, half_y, RACK_BASE / 2), (0, 0, RACK_BASE / 2), "rack_base", rgba=wood)]
        for i, y in enumerate((-half_y + t / 2, -0.05, 0.05, half_y - t / 2)):  # walls between the slots
            geoms.append(_g("box", (sx + t, t / 2, RACK_H / 2), (0, y, RACK_H / 2), f"rack_wall_y{i}", rgba=wood))
        for i, x in enumerate((-sx - t / 2, sx + t / 2)):  # front and back walls
            geoms.append(_g("box", (t / 2, half_y, RACK_H / 2), (x, 0, RACK_H / 2), f"rack_wall_x{i}", rgba=wood))
        return bottle + f'<body name="rack" pos="0.5 0.2 0">{"".join(geoms)}</body>'

    def reset(self, env, rng, spec):
        for _ in range(1000):
            bottle = rng.uniform(*OBJECT_REGION)
            rack = rng.uniform([0.5, -0.2], [0.6, 0.2])
            if abs(bottle[1] - rack[1]) > 0.24:
                break
        _place_static(env, "rack", rack, rng.uniform(-math.pi / 9, math.pi / 9))
        env.set_free_pose("bottle", [*bottle, 0.0])

    def slots(self, env) -> list[np.ndarray]:
        b = env.data.body("rack")
        return [b.xpos + b.xmat.reshape(3, 3) @ [0, y, RACK_BASE] for y in self.slots_y]

    def success(self, env):
        b = env.data.body("bottle")
        upright = b.xmat.reshape(3, 3)[2, 2] > math.cos(math.radians(15))
        local = _local_xy(env, b.xpos, "rack")
        in_slot = any(abs(local[0]) < RACK_SLOT[0] and abs(local[1] - y) < RACK_SLOT[1] for y in self.slots_y)
        return env.held is None and bool(upright and in_slot and b.xpos[2] < RACK_BASE + 0.01)

    def privileged(self, env):
        b = env.data.body("bottle")
        neck = b.xpos + b.xmat.reshape(3, 3) @ [0, 0, sum(NECK_Z) / 2]
        return {"bottle": {**_free(env, "bottle"), "radius": BOTTLE_R, "neck": neck, "neck_radius": NECK_R,
                           "height": NECK_Z[1]},
                "rack": {**_free(env, "rack"), "slots": self.slots(env), "slot_size": np.array(RACK_SLOT),
                         "wall_height": RACK_H, "base_height": RACK_BASE}}

    def templates(self, colours):
        return ["stack the wine bottle", "put the wine bottle in the wine rack", "place the wine bottle in the rack",
                "grasp the bottle and put it away in the rack"]


# --- take_umbrella_out_of_umbrella_stand --------------------------------------------------------
STAND_R_IN, STAND_WALL, STAND_H, STAND_FLOOR = 0.019, 0.008, 0.16, 0.01  # umbrella stand (m)
UMBRELLA = {"shaft_r": 0.006, "canopy_r": 0.016, "canopy_z": (0.03, 0.14), "handle_r": 0.012,
            "handle_z": (0.14, 0.19)}  # radii and heights above the umbrella's tip (its frame origin)


class TakeUmbrellaOutOfUmbrellaStand(Task):
    """take_umbrella_out_of_umbrella_stand (precision): a folded umbrella (a 12 mm shaft, a 3.2 cm
    folded canopy, a 2.4 cm handle; 19 cm in all) stands in a tube stand (3.8 cm inner diameter,
    16 cm tall, 5.4 cm outside). Only the top 4 cm of the handle stick out of the stand: closing
    lower, the fingers stop on the tube and never touch the umbrella, so the grasp height has a
    4 cm window. Success when the umbrella's tip is above the stand's rim (lifted straight out).
    privileged(): umbrella {pos (tip), quat (xyzw), handle (centre of the part above the rim,
    world), handle_radius, top (world z of the handle top), length}; stand {pos (floor centre),
    radius (inner), outer_radius, rim (world z)}."""
    name, category, max_steps = "take_umbrella_out_of_umbrella_stand", "precision", 10
    graspables = ("umbrella",)

    def xml(self):
        u, (h0, h1), (c0, c1) = UMBRELLA, UMBRELLA["handle_z"], UMBRELLA["canopy_z"]
        umbrella = (f'<body name="umbrella" pos="0.5 0 {STAND_FLOOR}"><joint name="umbrella" type="free"/>'
                    + _g("cylinder", (u["shaft_r"], h0 / 2), (0, 0, h0 / 2), "umbrella_shaft", rgba=(0.2, 0.2, 0.2, 1))
                    + _g("cylinder", (u["canopy_r"], (c1 - c0) / 2), (0, 0, (c0 + c1) / 2), "umbrella_canopy",
                         rgba=(0.1, 0.2, 0.6, 1))
                    + _g("cylinder", (u["handle_r"], (h1 - h0) / 2), (0, 0, (h0 + h1) / 2), "umbrella_handle",
                         rgba=(0.45, 0.25, 0.1, 1), friction=1.5) + "</body>")
        grey = (0.6, 0.6, 0.62, 1)
        stand = (_tube("stand_wall", STAND_R_IN, STAND_WALL, 0, STAND_H, n=10, rgba=grey)
                 + _g("cylinder", (STAND_R_IN + STAND_WALL, STAND_FLOOR / 2), (0, 0, STAND_FLOOR / 2), "stand_floor",
                      rgba=grey))
        return umbrella + f'<body name="umbrella_stand" pos="0.5 0 0">{stand}</body>'

    def reset(self, env, rng, spec):
        xy = rng.uniform(OBJECT_REGION[0] + 0.04, OBJECT_REGION[1] - 0.04)
        _place_static(env, "umbrella_stand", xy)
        env.set_free_pose("umbrella", [*xy, STAND_FLOOR], yaw_quat(rng.uniform(-math.pi, math.pi)))

    def success(self, env):
        return bool(env.data.body("umbrella").xpos[2] > STAND_H + 0.01)

    def privileged(self, env):
        b, (h0, h1) = env.data.body("umbrella"), UMBRELLA["handle_z"]
        R = b.xmat.reshape(3, 3)
        top = b.xpos + R @ [0, 0, h1]
        above = b.xpos + R @ [0, 0, (max(h0, STAND_H - STAND_FLOOR) + h1) / 2]
        return {"umbrella": {**_free(env, "umbrella"), "handle": above, "handle_radius": UMBRELLA["handle_r"],
                             "top": float(top[2]), "length": h1},
                "stand": {"pos": env.model.body("umbrella_stand").pos + [0, 0, STAND_FLOOR], "radius": STAND_R_IN,
                          "outer_radius": STAND_R_IN + STAND_WALL, "rim": STAND_H}}

    def templates(self, colours):
        return ["take umbrella out of umbrella stand", "remove the umbrella from the stand",
                "lift the umbrella out of the stand", "grasp the umbrella by its handle and lift it out of the stand"]


# --- open_drawer / close_drawer -----------------------------------------------------------------
CABINET = (0.11, 0.10, 0.14)  # half depth (x), half width (y), height; front towards -x
DRAWER_TRAVEL = 0.18
HANDLE = {"z": 0.10, "stand_off": 0.038, "half_length": 0.045, "half_section": 0.008}  # T-handle on the front


class _DrawerBase(Task):
    """A cabinet (box, front towards the robot) with one drawer on a slide joint (0 = closed, up to
    DRAWER_TRAVEL = 18 cm out, damped, with friction) and a T-shaped handle: a 9 cm bar across (y) the front, 3.8 cm
    in front of it, at 10 cm height, grasped at its two ends with the gripper pointing down (yaw 0).
    The grasp rule welds the drawer to the hand like any graspable. Cabinet frame: origin at the
    footprint centre, yaw within +-15 deg.
    privileged(): drawer {opening (joint position, m), travel}; handle {pos (bar centre, world),
    quat (xyzw), half_length (along the bar), half_section}; cabinet {pos, quat (xyzw), size,
    front (centre of the closed drawer's front face, world)}; axis (world unit vector along which
    the drawer opens)."""
    graspables = ("drawer",)

    def xml(self):
        d, w, h = CABINET
        t, wood, front = 0.01, (0.5, 0.4, 0.3, 1), (0.65, 0.55, 0.42, 1)
        shell = [((d, w, t / 2), (0, 0, t / 2)), ((d, w, t / 2), (0, 0, h - t / 2)),  # bottom, top
                 ((t / 2, w, h / 2), (d - t / 2, 0, h / 2)),  # back
                 ((d, t / 2, h / 2), (0, w - t / 2, h / 2)), ((d, t / 2, h / 2), (0, t / 2 - w, h / 2))]  # sides
        cabinet = "".join(_g("box", s, p, f"cabinet{i}", rgba=wood) for i, (s, p) in enumerate(shell))
        dd, dw = d - 0.01, w - t - 0.003  # drawer half depth / half width
        hs, so = HANDLE["half_section"], HANDLE["stand_off"]
        parts = [((0.006, w - 0.003, 0.055), (0.006, 0, 0.07)),  # front panel (its outer face at the drawer origin)
                 ((dd, dw, 0.004), (dd, 0, 0.016)), ((dd, 0.004, 0.03), (dd, dw - 0.004, 0.04)),  # bottom, side
                 ((dd, 0.004, 0.03), (dd, 0.004 - dw, 0.04)),  # side
                 ((0.004, dw, 0.03), (2 * dd - 0.004, 0, 0.04)),  # back
                 ((so / 2, hs, hs), (-so / 2 + 0.001, 0, HANDLE["z"])),  # handle post
                 ((hs, HANDLE["half_length"], hs), (-so, 0, HANDLE["z"]))]  # handle bar
        drawer = "".join(_g("box", s, p, f"drawer{i}", rgba=front, friction=1.5)
                         for i, (s, p) in enumerate(parts))
        return (f'<body name="cabinet" pos="0.65 0 0">{cabinet}<body name="drawer" pos="{-d} 0 0">'
                f'<joint name="drawer" type="slide" axis="-1 0 0" range="0 {DRAWER_TRAVEL}" damping="20" '
                f'frictionloss="5" armature="0.5"/>'
                f'{drawer}</body></body>')

    def extra_xml(self):  # the drawer slides inside its (static) cabinet
        return '<contact><exclude body1="cabinet" body2="drawer"/></contact>'

    def place(self, env, rng, opening: float) -> None:
        _place_static(env, "cabinet", [rng.uniform(0.58, 0.62), rng.uniform(-0.15, 0.15)],
                      rng.uniform(-math.pi / 12, math.pi / 12))
        env.qpos("drawer")[:] = opening

    def opening(self, env) -> float:
        return float(env.qpos("drawer")[0])

    def privileged(self, env):
        cab, drawer = env.data.body("cabinet"), env.data.body("drawer")
        R = cab.xmat.reshape(3, 3)
        return {"drawer": {"opening": self.opening(env), "travel": DRAWER_TRAVEL},
                "handle": {"pos": drawer.xpos + R @ [-HANDLE["stand_off"], 0, HANDLE["z"]],
                           "quat": wxyz_to_xyzw(cab.xquat), "half_length": HANDLE["half_length"],
                           "half_section": HANDLE["half_section"]},
                "cabinet": {**_free(env, "cabinet"), "size": np.array(CABINET),
                            "front": cab.xpos + R @ [-CABINET[0], 0, 0.07]},
                "axis": -R[:, 0]}


class OpenDrawer(_DrawerBase):
    """open_drawer (motion_planner): the drawer starts closed; success when it is open by more than
    `open_at` = 13 cm. A pull along the slide does it: the scripted expert grasps the bar's ends,
    but a closed gripper hooked behind the T-bar opens it as well, and now and then random actions
    do (the physics allows it; nothing enforces the grasp). See _DrawerBase."""
    name, category, max_steps = "open_drawer", "motion_planner", 8
    open_at = 0.13

    def reset(self, env, rng, spec):
        self.place(env, rng, 0.0)

    def success(self, env):
        return self.opening(env) > self.open_at

    def templates(self, colours):
        return ["open the drawer", "grip the handle and pull the drawer open", "slide the drawer open"]


class CloseDrawer(_DrawerBase):
    """close_drawer (motion_planner): the drawer starts 14-18 cm open; success when it is closed to
    within `closed_at` = 1 cm and the hand has let go of it. See _DrawerBase."""
    name, category, max_steps = "close_drawer", "motion_planner", 6
    closed_at = 0.01

    def reset(self, env, rng, spec):
        self.place(env, rng, rng.uniform(0.14, 0.18))

    def success(self, env):
        return env.held is None and self.opening(env) < self.closed_at

    def templates(self, colours):
        return ["close the drawer", "shut the drawer", "slide the drawer shut"]


# --- turn_tap ---------------------------------------------------------------------------------------
TAP = {"pillar_r": 0.025, "pillar_h": 0.10, "spindle_h": 0.02, "knob_r": 0.02, "knob_h": 0.03}  # (m)


class TurnTap(Task):
    """turn_tap (screw; the paper lists turn tap under multimodal, see "Deviations"): a tap (a pillar
    with a spout) whose round handle (a 4 cm knob on a spindle, 13.5 cm above the table, with a
    pointer stripe on top showing its angle) turns on a vertical hinge (+-120 deg, damped, with
    friction). The knob is smooth (friction 0.05 for every contact), so brushing it with the arm
    does not turn it: it has to be grasped and screwed, turning the gripper about its own axis.
    Success when it has turned by more than 75 deg either way.
    privileged(): tap {pos (base centre), quat (xyzw)}; knob {pos (centre, world), quat (xyzw),
    angle (rad), radius, height}."""
    name, category, max_steps = "turn_tap", "screw", 6
    graspables = ("tap_knob",)
    turned = math.radians(75)

    def xml(self):
        t, metal = TAP, (0.7, 0.72, 0.75, 1)
        base = (_g("cylinder", (t["pillar_r"], t["pillar_h"] / 2), (0, 0, t["pillar_h"] / 2), "tap_pillar", rgba=metal)
                + _g("box", (0.05, 0.012, 0.012), (-0.05, 0, t["pillar_h"] - 0.025), "tap_spout", rgba=metal))
        z_knob = t["spindle_h"] + t["knob_h"] / 2
        knob = (f'<body name="tap_knob" pos="0 0 {t["pillar_h"]}">'
                f'<joint name="tap_knob" type="hinge" axis="0 0 1" range="-2.094 2.094" damping="0.5" '
                f'frictionloss="0.3" armature="0.01"/>'
                + _g("cylinder", (0.008, t["spindle_h"] / 2), (0, 0, t["spindle_h"] / 2), "tap_spindle", rgba=metal)
                + _g("cylinder", (t["knob_r"], t["knob_h"] / 2), (0, 0, z_knob), "tap_knob", rgba=(0.8, 0.1, 0.1, 1),
                     friction=0.05, extra='priority="1"')
                + _g("box", (t["knob_r"] * 0.9, 0.004, 0.001), (0, 0, z_knob + t["knob_h"] / 2), "tap_pointer",
                     bits=VISUAL, rgba=(1, 1, 1, 1)) + "</body>")
        return f'<body name="tap" pos="0.55 0 0">{base}{knob}</body>'

    def extra_xml(self):  # the spindle sits in its (static) pillar
        return '<contact><exclude body1="tap" body2="tap_knob"/></contact>'

    def reset(self, env, rng, spec):
        xy = rng.uniform(OBJECT_REGION[0] + 0.03, OBJECT_REGION[1] - 0.03)
        _place_static(env, "tap", xy, rng.uniform(-math.pi, math.pi))

    def angle(self, env) -> float:
        return float(env.qpos("tap_knob")[0])

    def success(self, env):
        return abs(self.angle(env)) > self.turned

    def privileged(self, env):
        knob = env.data.body("tap_knob")
        z = TAP["spindle_h"] + TAP["knob_h"] / 2
        return {"tap": _free(env, "tap"),
                "knob": {"pos": knob.xpos + [0, 0, z], "quat": wxyz_to_xyzw(knob.xquat), "angle": self.angle(env),
                         "radius": TAP["knob_r"], "height": TAP["knob_h"]}}

    def templates(self, colours):
        return ["turn the tap", "rotate the tap handle", "grasp the tap handle and turn it"]


# ----------------------------------------------------------------------------------------------
# Registry and module-level API
# ----------------------------------------------------------------------------------------------
TASKS: dict[str, Task] = {t.name: t for t in (
    ReachTarget(), PushButton(), PushButtons(), Tower(), PickAndLift(), PickUpCup(), SlideBlockToTarget(),
    PutKnifeOnChoppingBoard(), PutMoneyInSafe(), TakeMoneyOutSafe(), StackWine(), TakeUmbrellaOutOfUmbrellaStand(),
    OpenDrawer(), CloseDrawer(), TurnTap())}
for _t in TASKS.values():
    assert _t.category in CATEGORIES, _t.name
class _TaskSets(dict):
    """Named task sets; an unknown name raises a KeyError listing the defined ones."""

    def __missing__(self, key):
        raise KeyError(f"unknown task set {key!r}; defined: {sorted(self)}")


TASK_SETS: dict[str, list[str]] = _TaskSets({
    "10tasks": ["reach_target", "push_button", "pick_and_lift", "pick_up_cup", "slide_block_to_target",
                "put_knife_on_chopping_board", "put_money_in_safe", "take_money_out_safe", "stack_wine",
                "take_umbrella_out_of_umbrella_stand"],  # the paper's multi-task set (Sec. 5.1, Table 2)
    "multivariation": ["push_buttons", "tower"],  # appendix C
    "all": list(TASKS),
})
for _name, _tasks in TASK_SETS.items():
    assert all(t in TASKS for t in _tasks), (_name, [t for t in _tasks if t not in TASKS])


def get_task(task: str | Task) -> Task:
    if isinstance(task, Task):
        return task
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; available: {sorted(TASKS)}")
    return TASKS[task]


def make(task: "str | Task", image_size: int | Sequence[int] = 128, cameras: str | Sequence[str] = CAMERAS,
         render_depth: bool = True, record_dense: bool = False, render_mode: str | None = None) -> Env:
    """An Env of a registered task (a name of TASKS or a Task instance); a bad task, image size,
    camera list or render mode raises ValueError naming it before any GL context is created."""
    return Env(get_task(task), image_size=image_size, cameras=cameras, render_depth=render_depth,
               record_dense=record_dense, render_mode=render_mode)


# Every task as a gymnasium id: gymnasium.make("hiveformer/push_buttons-v0", image_size=64). No
# max_episode_steps: the env truncates its episodes itself (Task.max_steps).
GYM_IDS: dict[str, str] = {name: f"hiveformer/{name}-v0" for name in TASKS}
for _name, _id in GYM_IDS.items():
    if _id not in gymnasium.registry:  # sim imported a second time (as __main__ and as sim): registered already
        gymnasium.register(id=_id, entry_point="sim:make", kwargs={"task": _name})  # make(task, **kwargs)


def variation_ids(task: str, split: str = "all") -> list[int]:
    return get_task(task).variation_ids(split)


def variation_spec(task: str, vid: int) -> dict:
    return get_task(task).resolve_variation(vid)[1]


# --- instruction paraphrases (training-time augmentation) ---------------------------------------
# A small grammar of English for "do these coloured things in this order", written from general
# usage (orders, list forms, verbs, connectives, politeness), not from any evaluation file. Colours
# keep their palette names (gray may be spelt grey); the corrupted split's synonyms never appear.
POLITE = ("", "", "", "please ", "could you ", "can you ", "now ", "go ahead and ", "i want you to ",
          "i would like you to ")
ENDINGS = ("", "", "", ".", " please", " please.", "!")


def _spell(colour: str, rng: np.random.Generator) -> str:
    return "grey" if colour == "gray" and rng.random() < 0.5 else colour


def _pick(rng: np.random.Generator, options: Sequence[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _dress(body: str, rng: np.random.Generator) -> str:
    """A politeness prefix, an ending, and a capital half of the time."""
    text = _pick(rng, POLITE) + body + _pick(rng, ENDINGS)
    return text[0].upper() + text[1:] if rng.random() < 0.5 else text


def _and_list(items: list[str], rng: np.random.Generator) -> str:
    """'a', 'a and b', 'a, b and c' (or 'a, b, and c', or 'a, b, c')."""
    if len(items) == 1:
        return items[0]
    last = _pick(rng, (" and ", ", and ", ", ")) if len(items) > 2 else " and "
    return ", ".join(items[:-1]) + last + items[-1]


def sequence_paraphrase(colours: list[str], rng: np.random.Generator, verbs: Sequence[str],
                        noun: str, nouns: str) -> str:
    """One instruction to act on the things of these colours in this order ("press the red button,
    then the blue one"), drawn from the grammar above. verbs: imperative verbs taking "the X <noun>";
    noun / nouns: the thing, singular / plural."""
    c = [_spell(x, rng) for x in colours]
    v = _pick(rng, verbs)
    if len(c) == 1:
        v_it = " it ".join(v.split(" ", 1)) if " " in v else v + " it"  # "push it down", "press it"
        body = _pick(rng, ("{v} the {a} {n}", "{v} the {n} that is {a}", "{v} the {a} one",
                           "find the {a} {n} and {vi}", "{v} the {a} {n} only")).format(v=v, vi=v_it, a=c[0], n=noun)
    else:
        form = int(rng.integers(7))
        if form == 0:  # a chain of connectives
            conns = [_pick(rng, (", then ", " and then ", ", after that ", ", next ", " then ", ", and next "))
                     for _ in c[1:]]
            body = f"{v} the {c[0]} {noun}" + "".join(
                f"{k}{_pick(rng, (v + ' the ', 'the '))}{x} {_pick(rng, (noun, 'one'))}" for k, x in zip(conns, c[1:]))
        elif form == 1:  # ordinals
            steps = [f"first {v} the {c[0]} {noun}"] + [f"then the {x} one" for x in c[1:-1]]
            steps.append(f"{_pick(rng, ('finally', 'lastly', 'last'))} the {c[-1]} one")
            body = ", ".join(steps[:-1]) + _pick(rng, (", and ", ", ", " and ")) + steps[-1]
        elif form == 2:  # a list and an order phrase at the end
            order = _pick(rng, ("in that order", "in this order", "in the order given", "one after the other",
                                "in exactly this order", "in sequence", "from first to last"))
            body = f"{v} the {_and_list(c, rng)} {nouns} {order}"
        elif form == 3:  # a colon list
            body = f"{v} {_pick(rng, ('these', 'the'))} {nouns} in {_pick(rng, ('order', 'this order'))}: " + \
                   _pick(rng, (", ", " then ", ", then ")).join(c)
        elif form == 4:  # start with ... end with
            middle = "".join(f", then the {x} one" for x in c[1:-1])
            body = f"start with the {c[0]} {noun}{middle}, and {_pick(rng, ('end', 'finish'))} with the {c[-1]} one"
        elif form == 5:  # "the X, the Y, the Z": a sequence of objects after one verb
            body = f"{v} " + _pick(rng, (", then ", " then ", ", ")).join(f"the {x} {noun}" for x in c)
        else:  # X before Y (two), or "X first, Y second, Z third"
            if len(c) == 2:
                body = _pick(rng, (f"{v} the {c[0]} {noun} before the {c[1]} one",
                                   f"{v} the {c[1]} {noun} after the {c[0]} one"))
            else:
                body = f"{v} the {c[0]} {noun} first, the {c[1]} one second and the {c[2]} one third"
    return _dress(body, rng)


def tower_paraphrase(colours: list[str], rng: np.random.Generator) -> str:
    """Tower: the generic sequence forms with "stack", or a form that says where each cube goes."""
    n = _pick(rng, ("cube", "block"))
    if rng.random() < 0.4:
        return sequence_paraphrase(colours, rng, ("stack",), n, n + "s")
    c = [_spell(x, rng) for x in colours]
    put = _pick(rng, ("put", "place", "set"))
    if len(c) == 1:
        body = _pick(rng, ("{p} the {a} {n} on the target", "move the {a} {n} onto the target",
                           "{p} the {a} {n} on the target square")).format(p=put, a=c[0], n=n)
    else:
        form = int(rng.integers(3))
        if form == 0:
            steps = [f"{_pick(rng, (', then ', ' and then ', ', next '))}{_pick(rng, ('put', 'place', 'stack'))} "
                     f"the {x} one {_pick(rng, ('on top of it', 'on top', 'on it'))}" for x in c[1:]]
            body = f"{put} the {c[0]} {n} on the target" + "".join(steps)
        elif form == 1:
            middle = f", the {c[1]} one in the middle" if len(c) == 3 else ""
            body = f"build a tower with the {c[0]} {n} at the bottom{middle} and the {c[-1]} one on top"
        else:
            way_up = _pick(rng, ("bottom to top", "from the bottom up"))
            body = f"stack the {_and_list(c, rng)} {n}s on the target, {way_up}"
    return _dress(body, rng)


PARAPHRASED_TASKS = ("push_buttons", "tower")  # the tasks with a paraphrase grammar


def paraphrases(task: str, spec: dict | int, n: int, seed: int = 0) -> list[str]:
    """n distinct instructions of the variation's meaning from its task's grammar, none of them a
    template (train.py --instruction-paraphrases). A pure function of (task, variation, n, seed)."""
    t = get_task(task)
    _, spec = t.resolve_variation(spec)
    colours = list(next(iter(spec.values()), []))
    rng = np.random.default_rng([seed, *(COLOURS.index(c) for c in colours), len(t.name)])
    templates, out = set(t.templates(colours)), []
    for _ in range(50 * n):
        if len(out) == n:
            break
        text = t.paraphrase(colours, rng)
        if text not in templates and text not in out:
            out.append(text)
    return out


def instructions(task: str, spec: dict | int, kind: str = "synthetic") -> list[str]:
    t = get_task(task)
    return t.instructions(t.resolve_variation(spec)[1], kind)


# ----------------------------------------------------------------------------------------------
# CLI: look at a scene, or benchmark
# ----------------------------------------------------------------------------------------------
@dataclass
class CLIConfig:
    task: str = "push_buttons"  # task to build
    seed: int = 0  # episode seed for reset()
    variation: int = 0  # variation id
    image_size: int = 128  # square camera resolution
    save: str = ""  # write the camera views (top row) and depth maps (bottom row) to this PNG
    bench: bool = False  # print median observation and macro-step times
    bench_n: int = 30  # number of timed observations / macro-steps


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> None:
    """The project's one file writer: write(tmp) to `.NAME.PID.tmp` in the same folder, fsync it,
    rename it over `path`, fsync the folder. A reader, or a crash at any instant, sees the old file
    or the complete new one, never a part; a temporary file is removed when `write` raises, and
    one left by a killed process is recognised by its name (demos.py and train.py remove them)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if hasattr(os, "O_DIRECTORY"):  # make the rename itself durable (POSIX)
        fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_text(path: str | Path, text: str) -> None:
    """`text` as UTF-8 (newlines as given), written with atomic_write."""
    atomic_write(path, lambda p: p.write_bytes(text.encode("utf-8")))


def write_json(path: str | Path, obj: Any) -> None:
    """`obj` as indented JSON (one trailing newline), written with atomic_write."""
    atomic_write(path, lambda p: p.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n"))


def save_views(obs: dict, path: str) -> None:
    """RGB views side by side, depth (near = bright) below; written atomically."""
    from PIL import Image
    rgb = np.concatenate(list(obs["rgb"]), axis=1)  # (H, K*W, 3)
    rows = [rgb]
    if "depth" in obs:
        d = obs["depth"]  # (K, H, W), normalised per camera
        lo = np.percentile(d, 1, axis=(1, 2), keepdims=True)
        hi = np.percentile(d, 99, axis=(1, 2), keepdims=True)
        g = (255 * (1 - np.clip((d - lo) / np.maximum(hi - lo, 1e-6), 0, 1))).astype(np.uint8)
        g = np.concatenate(list(g), axis=1)  # (H, K*W)
        rows.append(np.repeat(g[..., None], 3, axis=-1))
    atomic_write(path, lambda p: Image.fromarray(np.concatenate(rows, axis=0)).save(p, format="PNG"))


# ----------------------------------------------------------------------------------------------
# Every program's command line (sim, demos, model, evaluate, train, robot): one mechanism, here
# because sim.py is the bottom of the dependency order
# ----------------------------------------------------------------------------------------------
# User errors (a bad option value, a missing or damaged file, CLIP that cannot be loaded, a dead demo
# worker) end in one line "PROG: error: ..." on stderr and exit status 2, argparse's status for usage
# errors; --debug shows the traceback instead.
USER_ERROR_STATUS = 2
USER_ERRORS = (ValueError, OSError, RuntimeError)  # RuntimeError: CheckpointError, EncoderUnavailable, demos' workers


def one_line(message: object) -> str:
    """A (possibly multi-line) message on one line, its lines joined by '; '."""
    return "; ".join(s.strip() for s in str(message).splitlines() if s.strip())


def fail(prog: str, message: object) -> NoReturn:
    """Print 'PROG: error: MESSAGE' (one line) to stderr and exit with USER_ERROR_STATUS. The
    SystemExit's str() is that line, as SystemExit(message) would print it."""
    line = f"{prog}: error: {one_line(message)}"
    print(line, file=sys.stderr, flush=True)
    exc = SystemExit(line)
    exc.code = USER_ERROR_STATUS  # the interpreter exits with .code; str(exc) stays the line
    raise exc


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _tyro_error_line(box: str) -> str:
    """tyro's framed error message ("Value error", "Unrecognized options" ...) as one line: the text
    between the frame's title and its first rule (else the title), without the frame and the help
    it repeats. tyro draws the frame in box-drawing or ASCII characters, depending on the terminal."""
    frame = "│|╭╮╰╯─-+ \t"
    lines = [_ANSI.sub("", raw).strip(frame) for raw in box.splitlines()]
    lines = lines[next((i for i, t in enumerate(lines) if t), len(lines)):]  # from the title on
    title, body = (lines[0] if lines else ""), []
    for text in lines[1:]:
        if not text or text.startswith("For full helptext"):  # a rule (or the help pointer)
            if body:
                break
        else:
            body.append(text)
    return " ".join(body) or title or "invalid command line"


def option_value(argv: Sequence[str], flag: str) -> str | None:
    """The value given to `flag` (`--flag V` or `--flag=V`) on a command line, for the options that
    are read before the full parse because they decide the other options' defaults (a preset)."""
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return None


def parse_cli(cls: type[_C], argv: Sequence[str] | None, prog: str, description: str,
              default: _C | None = None) -> tuple[_C, bool]:
    """The command line of a program as an instance of its config dataclass `cls`: tyro builds one
    --option per field (underscores as dashes, --flag / --no-flag for booleans, the comment after
    the field as its help, `default`'s values as the defaults shown and used); a parse error is one
    'PROG: error: ...' line and exit status 2, like every other user error. `--debug` (removed
    before tyro sees the arguments) is returned as the second value: show tracebacks, not lines."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    description += "\n\n--debug: on an error, show the full traceback instead of one line."
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            cfg = tyro.cli(cls, args=argv, prog=prog, description=description, default=default)
    except SystemExit as e:
        if e.code in (0, None):  # --help
            raise
        cause = e.__context__  # what tyro caught: int('abc'), a config's __post_init__ ValueError ...
        while cause is not None and type(cause).__module__.startswith("tyro"):
            cause = cause.__context__
        if debug and cause is not None:
            raise cause
        fail(prog, f"{_tyro_error_line(captured.getvalue())} (see {prog} --help)")
    return cfg, debug


def bench(cfg: CLIConfig) -> dict[str, float]:
    """Median time of one observation (all cameras, RGB + depth + pcd) and of one macro-step's
    IK + path + physics (no rendering), for free-space targets above the table."""
    env = make(cfg.task, image_size=cfg.image_size)
    env.reset(seed=cfg.seed, options={"variation": cfg.variation})
    t_obs = []
    for _ in range(cfg.bench_n):
        t0 = time.perf_counter()
        env._observe()
        t_obs.append(time.perf_counter() - t0)
    rng, t_step, fails = np.random.default_rng(cfg.seed), [], 0
    for i in range(cfg.bench_n):
        pos = rng.uniform([0.35, -0.25, 0.1], [0.65, 0.25, 0.4])
        quat = wxyz_to_xyzw(quat_mul(yaw_quat(rng.uniform(-1.5, 1.5)), xyzw_to_wxyz(DOWN_QUAT)))
        t0 = time.perf_counter()
        fails += env._execute(env._parse_action([*pos, *quat, float(i % 2)])[0]) is not None
        t_step.append(time.perf_counter() - t0)
    env.close()
    return {"obs_ms": 1e3 * statistics.median(t_obs), "step_ms": 1e3 * statistics.median(t_step), "failures": fails}


def main(argv: Sequence[str] | None = None) -> None:
    cfg, debug = parse_cli(CLIConfig, argv, "sim.py", __doc__.split("\n")[0])
    try:
        run_cli(cfg)
    except USER_ERRORS as e:  # an unknown task, a bad image size or variation: one line naming it
        if debug:
            raise
        fail("sim.py", e)


def run_cli(cfg: CLIConfig) -> None:
    get_task(cfg.task)  # an unknown task name fails here, naming the known ones
    if not (cfg.bench or cfg.save):
        raise ValueError("nothing to do: give --save FILE.png (the camera views) and/or --bench")
    if cfg.bench:
        r = bench(cfg)
        print(f"{cfg.task} {cfg.image_size}x{cfg.image_size}, {len(CAMERAS)} cameras: median observation "
              f"{r['obs_ms']:.1f} ms, median macro-step (IK + path + physics) {r['step_ms']:.1f} ms "
              f"({r['failures']} failed steps)")
    if cfg.save:
        env = make(cfg.task, image_size=cfg.image_size)
        obs, info = env.reset(seed=cfg.seed, options={"variation": cfg.variation})
        save_views(obs, cfg.save)
        print(f"wrote {cfg.save}: {', '.join(CAMERAS)}; {info['instructions'][0]!r}")
        env.close()


if __name__ == "__main__":
    main()
