"""Where the heatmap cross-entropy of model.py puts its target, keyframe by keyframe.

For each macro-step of the scripted expert's episodes: the distance from the keyframe position to
the nearest point of the observed point cloud (64 px, three cameras), and the xy error and z
offset of the target's expected point sum_i q_i P_i (q: the Gaussian of `heatmap_cross_entropy`,
sigma 2 cm). A keyframe with no point near it (travel and lift steps in mid-air) gets a target on
whatever is nearest -- often the robot -- and the (task, step) offset of Eq. (7) cannot absorb
an xy error that varies from episode to episode. This chose `heatmap_near` of the tower preset.

    python docs/probes/heatmap_targets.py --task tower --episodes 20
    python docs/probes/heatmap_targets.py --task tower --episodes 20 --near 0.05 --below   # heatmap_below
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
    episodes: int = 20  # expert episodes (demo seeds of the training variations, cycled)
    image_size: int = 64  # camera images, pixels
    sigma: float = 0.02  # the Gaussian's std (m), ModelConfig.heatmap_sigma
    near: float = 0.0  # with below: keyframes farther than this from every point get the xy target
    below: bool = False  # ModelConfig.heatmap_below: the Gaussian in xy alone for those keyframes


def main(args: Args) -> None:
    env = sim.make(args.task, image_size=args.image_size, render_depth=True)
    train = sim.variation_ids(args.task, "train")
    rows: dict[int, list] = {}
    for e in range(args.episodes):
        v = train[e % len(train)]
        r = demos.run_expert(env, args.task, demos.demo_seed(v, e), v)
        for t, (obs, action) in enumerate(zip(r.observations, r.actions)):
            P = obs["pcd"].reshape(-1, 3).astype(np.float64)  # (K*H*W, 3)
            d2 = ((P - action[:3]) ** 2).sum(1)
            nearest = np.sqrt(d2.min())
            if args.below and nearest > args.near:  # mid-air: the points under the keyframe
                d2 = ((P[:, :2] - action[:2]) ** 2).sum(1)
            q = np.exp(-(d2 - d2.min()) / (2 * args.sigma ** 2))
            expected = (q / q.sum()) @ P
            rows.setdefault(t, []).append((nearest, np.linalg.norm(expected[:2] - action[:2]),
                                           expected[2] - action[2]))
    env.close()
    print("| step | keyframes | nearest point (median) | xy error of sum q P (median, std) | z offset (median) |")
    print("| --- | --- | --- | --- | --- |")
    for t, v in sorted(rows.items()):
        v = 1000 * np.array(v)
        print(f"| {t} | {len(v)} | {np.median(v[:, 0]):.1f} mm | {np.median(v[:, 1]):.1f} mm, {v[:, 1].std():.1f} mm "
              f"| {np.median(v[:, 2]):.1f} mm |")


if __name__ == "__main__":
    main(tyro.cli(Args))
