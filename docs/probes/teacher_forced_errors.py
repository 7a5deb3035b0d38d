"""Per-step errors of a trained run on its own demonstrations, teacher forced (no rollout).

For each macro-step index t: the xy and z error of the predicted position, and the rotation error
in degrees (against the nearest of the `rotation_symmetry` equivalent targets the loss uses, so a
constant prediction on cubes with yaw uniform in +-45 deg reads ~22 deg median). A rotation error
that is the same at every step is a head that has learnt one constant pose. This found that the
tower model's rotation head never learnt a cube's yaw (docs/results.md, "tower").

    python docs/probes/teacher_forced_errors.py --run runs/tower --episodes 40
"""
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import demos  # noqa: E402
import model as hive  # noqa: E402
import sim  # noqa: E402
import train  # noqa: E402


@dataclass
class Args:
    run: str  # a run or snapshot folder written by train.py (its config names the data)
    episodes: int = 40  # demonstrations, spread over the run's training variations
    batch: int = 4  # episodes per forward pass
    data: str = ""  # the demonstrations folder (default: the run's, relative to the folder it was run from)


def main(args: Args) -> None:
    torch.set_num_threads(1)
    net, config = hive.load_run(args.run)
    fields = train.TrainConfig.__dataclass_fields__
    tcfg = train.TrainConfig(**{k: v for k, v in config["train"].items() if k in fields})
    bank = train.InstructionBank(hive.encoder_from_config(config), torch.device("cpu"))
    tasks = list(config["variations"])
    task_ids = {t: i for i, t in enumerate(config["tasks"])}
    variations = {t: config["variations"][t][:: max(1, len(config["variations"][t]) // 20)] for t in tasks}
    max_steps = max(sim.TASKS[t].max_steps for t in tasks)
    root = Path(args.data or config["data"])
    if not root.is_absolute() and not root.exists():  # runs/X was written from the checkout above it
        root = Path(args.run).resolve().parents[1] / root
    data = train.TrainEpisodes(root, variations, task_ids, 0, 2, max_steps=max_steps, cache_gb=1.0)
    rows: dict[int, list] = {}
    for s in range(0, args.episodes, args.batch):
        raw = demos.collate_episodes([data[(0, s + j, (s + j) % len(data))] for j in range(args.batch)])
        batch = train.training_batch(raw, bank, tcfg, torch.device("cpu"), augment=False)
        with torch.no_grad():
            out = net(batch)
        a, mask = batch["action"], batch["step_mask"].bool()
        targets = hive.symmetric_targets(a[..., 3:7], net.cfg.rotation_symmetry)  # (B,T,n,4)
        dots = (out["rotation"][..., None, :] * targets).sum(-1).abs().amax(-1).clamp(max=1)  # (B,T)
        angle = torch.rad2deg(2 * torch.arccos(dots))  # (B,T) to the nearest equivalent target
        d = (out["position"] - a[..., :3]) * 1000  # (B,T,3) mm
        for b, t in mask.nonzero().tolist():
            rows.setdefault(t, []).append((float(d[b, t, :2].norm()), float(d[b, t, 2]), float(angle[b, t])))
    print(f"{args.run}: {args.episodes} demonstrations, teacher forced")
    print("| step | n | xy error median / p90 (mm) | z error median / max abs (mm) | "
          "rotation error median / p90 (deg) |")
    print("| --- | --- | --- | --- | --- |")
    for t in sorted(rows):
        e = np.array(rows[t])
        print(f"| {t} | {len(e)} | {np.median(e[:, 0]):.1f} / {np.percentile(e[:, 0], 90):.1f} | "
              f"{np.median(e[:, 1]):.1f} / {np.abs(e[:, 1]).max():.1f} | "
              f"{np.median(e[:, 2]):.1f} / {np.percentile(e[:, 2], 90):.1f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
