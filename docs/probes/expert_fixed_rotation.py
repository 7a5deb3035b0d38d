"""Does a task need the gripper's yaw? The scripted expert with every action's rotation replaced by
one fixed down-pointing pose (yaw 0), against the expert itself.

sim.py's grasp welds whatever lies between the closed pads, so a cube grasped at 45 deg is held as
well as one grasped square; a real parallel gripper is not that lenient. On tower this measured
whether the rotation head's failure to learn a cube's yaw can explain tower's failures (it cannot).

    python docs/probes/expert_fixed_rotation.py --task tower --episodes 30
"""
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import demos  # noqa: E402
import sim  # noqa: E402


@dataclass
class Args:
    task: str = "tower"  # a task of sim.TASKS with a scripted expert
    episodes: int = 30  # expert episodes per arm, on training variations (seeds no demo uses)
    image_size: int = 32  # camera images (irrelevant to the expert; small is fast)


def run(args: Args, fixed: bool) -> tuple[int, dict]:
    env = sim.make(args.task, image_size=args.image_size, render_depth=False)
    step = env.step

    def fixed_step(action):  # the same action with the rotation replaced by DOWN_QUAT
        a = np.array(action, dtype=np.float64)
        a[3:7] = sim.DOWN_QUAT
        return step(a)

    if fixed:
        env.step = fixed_step
    train = sim.variation_ids(args.task, "train")
    ok, failures = 0, {}
    for e in range(args.episodes):
        v = train[(7 * e) % len(train)]
        r = demos.run_expert(env, args.task, demos.demo_seed(v, 500 + e), v)
        ok += r.success
        if not r.success:
            failures[r.info.get("failure")] = failures.get(r.info.get("failure"), 0) + 1
    env.close()
    return ok, failures


def main(args: Args) -> None:
    for fixed in (False, True):
        ok, failures = run(args, fixed)
        label = "rotation fixed to yaw 0" if fixed else "the expert's own rotation"
        print(f"{args.task}, {label}: {ok} / {args.episodes} succeed; failures {failures or 'none'}")


if __name__ == "__main__":
    main(tyro.cli(Args))
