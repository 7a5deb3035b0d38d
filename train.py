"""Behavioural cloning of Hiveformer: the paper's three settings from one command.

Paper: Sec. 4.4 (losses, observation masking), Sec. 5.1 (setup: Adam 5e-5, batch 32 demos,
100k iterations, RGB jitter + aligned random crop), Sec. 5.3 (multi-variation), appendix C.

    python train.py --task push_buttons                       # quick preset: demos + train + eval
    python train.py --task reach_target --preset paper        # single-task, the paper's recipe
    python train.py --preset tower                            # tower: 10 demos/variation, fittable targets
    python train.py --task-set 10tasks --preset paper         # multi-task (variation 0 of each)
    python train.py --task push_buttons --model R5 --text-encoder onehot
    python train.py --resume runs/push_buttons-quick-20250101-120000
    python train.py --init-from runs/sim_model --data data/real_push_buttons --iterations 8000
    torchrun --nproc_per_node=2 train.py --task push_buttons --preset paper
    python train.py --help                                    # every field, with its comment

A run folder (default runs/<task>-<preset>-<time>) holds:
    config.json          everything needed to rebuild the model and the data (see `run_config`)
    checkpoint.json      the newest checkpoint: iteration, files, their sizes and sha256
    weights_<it>.safetensors, train_state_<it>.pt   weights; optimiser + RNG states + iteration
    metrics.jsonl        one JSON object per logged iteration / evaluation
    snapshots/iter_<it>/ checkpoints kept every --keep-every iterations (for learning curves)
    results.json         the final evaluation (schema: evaluate.py)

Errors: a user error (a bad option value, an unknown preset, a --model-args value the model
config refuses, a missing or damaged checkpoint, CLIP that cannot be loaded) prints one line
"train.py: error: ..." naming the value and the fix, and exits with status 2 (as argparse does
for its own usage errors); --debug shows the traceback instead. Option values are checked before
any demonstration is generated.

Resume (--resume RUN): continues from checkpoint.json's iteration; lines of metrics.jsonl logged
after that iteration by the interrupted invocation are dropped (rewritten atomically; the resumed
run logs them again), --iterations below the iterations already done is refused (config.json
stays consistent with the weights), and temporary files of writes cut short by a kill
(.NAME.PID.tmp, sim.atomic_write's) are removed, as at the start of every run.

Design:
- Data order, instruction choice and augmentation parameters are pure functions of
  (seed, iteration, slot in the global batch) (`EpisodeOrder`, `sample_rng`), so `--resume`
  only needs the iteration and the torch RNG state (dropout, observation masking) to continue
  bit for bit, and DDP ranks see disjoint shards of the same global batch.
- The point cloud and RGB are resampled together by one affine scale-and-crop per episode; the
  gripper map is recomputed from the correspondingly transformed intrinsics, so it stays an
  exact one-hot that is aligned with both (`augment_inputs`). Augmentation is applied after
  model.prepare_observations, the preprocessing that rollouts use too.
- Checkpoints: safetensors weights, optimiser state through torch.save / torch.load(
  weights_only=True), every file written to a temporary name and renamed (sim.atomic_write);
  checkpoint.json is renamed last and is the commit point. Reading a checkpoint lives with the
  model (model.load_run, model.Hiveformer.from_run).

Deviations from the paper:
- Gradient-norm clipping (5.0, as the authors' later re-implementation) in `quick` and `tower`
  only; the paper does not mention it (`paper`, `paper_code`: off).
- The `quick` preset is a CPU recipe of ours: the paper's multi-variation setting (all 100
  training variations of push_buttons) at 64 px with 20 demos per variation, batch 8, 2400
  iterations, AdamW 1e-3 with warm-up, constant, then a linear decay over the last 600, the
  MiniLM text encoder, three model options that are not in the paper (model.py's docstring:
  heatmap cross-entropy, bilinear pixel-instruction logits, word position embedding) and the
  network variants it was measured with (`OURS_MODEL`: E_T in the context's shared LayerNorm,
  pixel-level patch masking, 3x3 + 1x1 stem, GroupNorm(4)). The `paper` preset is the paper's
  settings and network with CLIP (it stops when CLIP cannot be loaded), and `paper_code` the
  optimiser and network of the authors' released code (`PAPER_CODE_MODEL`). The `tower` preset is
  quick with 10 demos per variation (the paper's Table 4 row) and model.py's heatmap_near,
  heatmap_below and rotation_symmetry.
- Learning curves (--eval-every) are on validation episodes only (evaluate.py's split
  "validation": training variations, env seeds no test episode uses); the paper does not say how
  its checkpoints were chosen.
- --bf16 (off in every preset): forward and loss under bfloat16 autocast, Eq. (7) in float32.
- Threads: OMP_WAIT_POLICY defaults to PASSIVE (idle OpenMP threads sleep instead of spinning),
  so another busy process on the machine costs this one little extra CPU time; and freed memory
  stays in the process (model.keep_freed_memory), so a step does not fault its activations back in.
- --instruction-paraphrases N (off in every preset; #29): each training variation's N
  instructions from sim.py's paraphrase grammar (orders, list forms, verbs, connectives,
  politeness) join its three templates; the paper trains on the templates only.
- Colour jitter is brightness/contrast/saturation only (no hue: hue jitter would change which
  colour a button is, which the instruction refers to).
"""
from __future__ import annotations

import os

# MUJOCO_GL: sim.py sets the platform default (sim.set_default_mujoco_gl) before it imports mujoco
# before torch: idle OpenMP threads sleep, not spin (docs/results.md, "Threads")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses
import datetime
import hashlib
import json
import math
import random
import re
import shlex
import sys
import time
import typing
from dataclasses import dataclass
from pathlib import Path

try:
    import resource  # POSIX: the peak memory in the metrics
except ImportError:  # Windows
    resource = None

import numpy as np
import torch
import torch.distributed as torch_dist
import torch.nn.functional as F
from safetensors.torch import save_file as save_safetensors
from tqdm import tqdm

import demos
import evaluate
import model as hive
import sim

REPO = Path(__file__).resolve().parent


def parse_overrides(text: str, cls: type) -> dict:
    """"a=1,b=0.5,c=true" -> {"a": 1, "b": 0.5, "c": True}, typed by the dataclass `cls`."""
    hints = typing.get_type_hints(cls)
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        if "=" not in item:
            raise ValueError(f"model override {item!r} is not of the form name=value")
        key, value = (s.strip() for s in item.split("=", 1))
        if key not in hints:
            raise ValueError(f"unknown {cls.__name__} field {key!r}; known: {sorted(hints)}")
        typ = hints[key]
        if typ is bool:
            if value.lower() not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError(f"{key}={value!r}: expected true or false")
            out[key] = value.lower() in ("1", "true", "yes")
        elif typ in (int, float, str):
            try:
                out[key] = typ(value)
            except ValueError:
                raise ValueError(f"model override {key}={value!r}: expected {'an' if typ is int else 'a'} "
                                 f"{typ.__name__}, e.g. {key}={1 if typ is int else 0.5}") from None
        elif typing.get_origin(typ) is tuple:
            out[key] = tuple(s for s in value.split("+") if s)  # tuples written a+b+c
        else:
            raise ValueError(f"{cls.__name__}.{key} has type {typ}, which cannot be set from the command line")
    return out


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

@dataclass
class TrainConfig:
    # --- what to train on ---
    task: str = "push_buttons"  # single task (ignored when --tasks, --task-set or --data is given)
    tasks: str = ""  # comma list of tasks for one multi-task model, e.g. reach_target,push_button
    task_set: str = ""  # a named task set of sim.TASK_SETS, e.g. 10tasks
    data: str = ""  # train on this existing dataset folder (e.g. real-robot recordings) instead of generating demos
    data_root: str = "data"  # where generated demos are cached (one sub-folder per image size and cameras)
    variations: str = "train"  # training variations: "train" split, "all", or a comma list of ids
    n_variations: int = 0  # keep N of those variations, evenly spaced over the list (0 = all of them)
    demos_per_variation: int = 100  # demonstrations per variation (paper: 100)
    demo_workers: int = 2  # worker processes for demo generation
    image_size: int = 128  # square camera images, pixels (paper: 128)
    cameras: str = "left_shoulder,right_shoulder,wrist"  # comma list of sim.CAMERAS (paper: all three)
    # --- model ---
    model: str = "hiveformer"  # ModelConfig preset of model.py: hiveformer, R1..R8, no_history, ...
    model_args: str = ""  # ModelConfig overrides, e.g. "dim=32,dropout=0,cameras=wrist" (tuples as a+b)
    # ModelConfig overrides of the preset's recipe (quick: its CPU options), applied before --model-args
    recipe_model_args: str = ""
    # clip (paper; fails if it cannot be loaded) | minilm | onehot | auto (the model preset's, else CLIP if
    # available, else MiniLM)
    text_encoder: str = "clip"
    # --- optimisation ---
    iterations: int = 100_000  # optimiser steps (paper: 100k)
    batch_size: int = 32  # episodes per step, summed over DDP ranks (paper: 32 demonstrations)
    optimizer: str = "adam"  # adam (paper) | adamw (authors' code: no decay on biases and norms)
    lr: float = 5e-5  # peak learning rate (paper: 5e-5 Adam; authors' code: 1e-3 AdamW)
    weight_decay: float = 0.0  # decoupled weight decay for adamw, L2 for adam (authors' code: 5e-4)
    beta2: float = 0.999  # Adam's second-moment decay (re-implementation: 0.98)
    warmup: int = 0  # linear warm-up iterations
    schedule: str = "constant"  # after warm-up: constant | linear (to 0) | cosine (to 0)
    decay: int = 0  # constant schedule only: decay linearly to 0 over the last N iterations (warm-up-stable-decay)
    grad_clip: float = 0.0  # clip the global gradient norm to this (0 = off; the paper does not clip)
    # forward + loss under bfloat16 autocast (convolutions and matmuls in bf16, weights, norms and the
    # optimiser in float32; oneDNN uses avx512_bf16 / AMX where the CPU has them). Not in the paper
    bf16: bool = False
    # --- augmentation (one set of parameters per episode) ---
    augment: bool = True  # jitter RGB, random scale-and-crop of RGB, point cloud and gripper map
    # per training variation, this many instructions from sim.py's paraphrase grammar join its three
    # templates, drawn once and encoded once (0 = off, the paper; the corrupted split's words never appear)
    instruction_paraphrases: int = 0
    scale_min: float = 0.75  # smallest random scale (the authors': 0.75)
    scale_max: float = 1.25  # largest random scale (the authors': 1.25)
    jitter: float = 0.1  # brightness / contrast / saturation factors drawn in [1 - j, 1 + j]
    # --- run ---
    preset: str = "paper"  # recipe these values came from: tiny | quick | tower | paper | paper_code
    out: str = ""  # run folder (default runs/<task>-<preset>-<time>)
    resume: str = ""  # continue this run folder exactly where it stopped
    init_from: str = ""  # start from the weights of this run folder (finetuning)
    seed: int = 0  # python / numpy / torch seed, data order and augmentation
    device: str = "auto"  # auto (cuda, then mps, then cpu) | cpu | cuda | cuda:1 | mps
    num_workers: int = 0  # DataLoader worker processes (0 = load in the training process)
    cache_gb: float = 4.0  # decoded episodes kept in memory per loading process (GiB)
    log_every: int = 20  # write a metrics line every N iterations
    checkpoint_every: int = 1000  # write a checkpoint every N iterations (and at the end)
    keep_every: int = 0  # also keep snapshots/iter_<N>/ every N iterations (0 = none)
    stop_after: int = 0  # stop this invocation after N iterations (resume later); 0 = run to the end
    # learning curve: every N iterations, evaluate the split "validation" (training variations on
    # validation seeds, never the test episodes nor the unseen variations; evaluate.py) (0 = none)
    eval_every: int = 0
    eval_every_episodes: int = 20  # episodes per task for those validation points
    eval_episodes: int = 100  # final evaluation (test seeds) episodes per task and split (0 = none)
    eval_seed: int = 0  # final evaluation's test seed group, the same for every training --seed (paired rows)
    eval_videos: int = 0  # GIFs of the first N final-evaluation rollouts per task and split (runs/X/videos/)
    export: str = ""  # at the end, copy weights, config, results.json and the command (no optimiser state) here

    @classmethod
    def preset_config(cls, name: str, **overrides) -> "TrainConfig":
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
        return dataclasses.replace(cls(), preset=name, **{**PRESETS[name], **overrides})

    def camera_list(self) -> tuple[str, ...]:
        return tuple(c.strip() for c in self.cameras.split(",") if c.strip())


# The network of the authors' code where it differs from the paper (model.py, ModelConfig).
PAPER_CODE_MODEL = "type_embed_at=context,mask_obs=step,stem=3x3+1x1,instr_position_embed=true"
# The network variants of ours that the quick and tower recipes were measured with (README,
# "Deviations"): E_T inside the context's shared LayerNorm, pixel-level patch masking, the authors'
# 3x3 + 1x1 stem, GroupNorm(4).
OURS_MODEL = "type_embed_at=context_norm,mask_obs=patch,stem=3x3+1x1,norm_groups=4"

# The dataclass defaults are the paper's settings; presets override some of them.
PRESETS: dict[str, dict] = {
    # The paper: the dataclass defaults here and model.py's ModelConfig defaults (E_T on every token,
    # Eq. 1 and 3; masking of patch features, Sec. 4.4; appendix A's two 3x3 stem convolutions).
    "paper": dict(eval_episodes=500),  # the paper evaluates 500 episodes per task
    # The authors' released code: its optimiser and its network where it differs from the paper
    # (E_T as a LayerNorm'd table on the cross-attention context, whole-step masking, 3x3 + 1x1 stem,
    # word position embedding; README "Deviations" lists what is not reproduced).
    "paper_code": dict(optimizer="adamw", lr=1e-3, weight_decay=5e-4, eval_episodes=500,
                       recipe_model_args=PAPER_CODE_MODEL),
    # CPU recipe: the paper's multi-variation setting (all 100 training variations of push_buttons,
    # unseen = the 100 test variations) in well under 30 minutes on 2 cores: 64 px, 20 demos per
    # variation, 2400 iterations of batch 8, AdamW 1e-3 with warm-up, constant, then a linear decay over
    # the last 600 (a cosine decay over all of 1500 iterations reached 75 % seen, constant 88 %: the
    # grounding starts late, so the rate must stay up until it has; 2000 iterations reached 89 % seen,
    # 2400 91 %), MiniLM (the
    # encoder it was measured with; CLIP cannot be downloaded everywhere). Three options of
    # model.py that are not in the paper make the colour words groundable at this scale (without
    # them the heatmap stays on all three buttons for 1500+ iterations): the heatmap cross-entropy,
    # the bilinear pixel-instruction logits and the authors' word position embedding.
    # Measured figures and the recipe search: README, "Measured figures".
    "quick": dict(
        text_encoder="minilm", image_size=64, n_variations=0, demos_per_variation=20,
        recipe_model_args="loss_heatmap=0.02,grounding_logits=true,instr_position_embed=true," + OURS_MODEL,
        grad_clip=5.0,
        iterations=2400, batch_size=8, lr=1e-3, optimizer="adamw", weight_decay=5e-4, warmup=100,
        schedule="constant", decay=600, checkpoint_every=500, eval_every=500, eval_every_episodes=20,
        eval_episodes=100,
    ),
    # A recipe of ours for tower (pick and place, 1-3 cubes): the quick recipe with the paper's
    # 10 demos per variation (Table 4's row) and two loss options that make the targets fittable
    # (model.py, docs/results.md "tower"): the heatmap cross-entropy only on keyframes with a cloud
    # point within 5 cm (travel steps in mid-air put its mass on the robot) and, for the keyframes in
    # mid-air, a target on the points under them instead (the cube a travel step goes over: where the
    # colour word chooses), and the rotation target as the nearest of a cube's four equivalent
    # grasps. 2400 iterations like quick (a tower step
    # costs ~3x a push_buttons step: up to 17 macro-steps per episode).
    "tower": dict(
        text_encoder="minilm", image_size=64, n_variations=0, demos_per_variation=10, task="tower",
        recipe_model_args="loss_heatmap=0.02,grounding_logits=true,instr_position_embed=true,"
                          "heatmap_near=0.05,heatmap_below=true,rotation_symmetry=4," + OURS_MODEL,
        grad_clip=5.0, iterations=2400, batch_size=8, lr=1e-3, optimizer="adamw", weight_decay=5e-4, warmup=100,
        schedule="constant", decay=600, checkpoint_every=600, eval_every=600, eval_every_episodes=20,
        eval_episodes=100,
    ),
    # Seconds long: tests and notebooks.
    "tiny": dict(
        text_encoder="minilm", image_size=32, cameras="left_shoulder,right_shoulder", n_variations=2,
        demos_per_variation=2, model_args="dim=16,heads=2", iterations=4, batch_size=2, lr=1e-3, log_every=1,
        checkpoint_every=2, eval_episodes=2, demo_workers=1,
    ),
}

# Fields that may change when a run is resumed (the rest must match the stored run). A new
# --iterations also stretches a linear / cosine learning-rate schedule from that point on.
RESUMABLE_OVERRIDES = {
    "iterations", "stop_after", "checkpoint_every", "keep_every", "log_every", "eval_every",
    "eval_every_episodes", "eval_episodes", "eval_seed", "eval_videos", "device", "num_workers", "cache_gb", "resume",
    "export",
}


def validate_config(cfg: TrainConfig) -> None:
    """Raise ValueError naming the option, its value and the fix for values that would only fail
    later (after generating demos) or with a bare Python error (a modulo by zero)."""
    def need(ok: bool, flag: str, value, want: str) -> None:
        if not ok:
            raise ValueError(f"--{flag} {value!r}: {want}")
    for name in ("iterations", "batch_size", "log_every", "checkpoint_every", "demos_per_variation",
                 "demo_workers", "image_size"):
        value = getattr(cfg, name)
        need(value >= 1, name.replace("_", "-"), value, "must be at least 1")
    for name in ("n_variations", "keep_every", "stop_after", "eval_every", "eval_episodes", "eval_videos",
                 "num_workers", "warmup", "decay", "lr", "weight_decay", "grad_clip", "cache_gb", "jitter"):
        value = getattr(cfg, name)
        need(value >= 0, name.replace("_", "-"), value, "must be 0 or more")
    need(0 <= cfg.eval_seed < 1000, "eval-seed", cfg.eval_seed, "must be in 0..999 (evaluate.py's --seed)")
    need(cfg.instruction_paraphrases >= 0, "instruction-paraphrases", cfg.instruction_paraphrases, "must be 0 or more")
    if cfg.instruction_paraphrases:
        encoder = hive.ModelConfig.preset(cfg.model).text_encoder
        need("onehot" not in (cfg.text_encoder, encoder), "instruction-paraphrases", cfg.instruction_paraphrases,
             "a one-hot encoder maps every unseen text to zeros: use 0 with --text-encoder onehot")
        need(not cfg.data, "instruction-paraphrases", cfg.instruction_paraphrases,
             "paraphrases come from sim.py's tasks: use 0 with --data")
    if cfg.eval_every:
        need(cfg.eval_every_episodes >= 1, "eval-every-episodes", cfg.eval_every_episodes,
             "must be at least 1 when --eval-every is on (or give --eval-every 0)")
    need(0 < cfg.scale_min <= cfg.scale_max, "scale-min", cfg.scale_min,
         f"need 0 < --scale-min <= --scale-max ({cfg.scale_max})")
    need(cfg.optimizer in ("adam", "adamw"), "optimizer", cfg.optimizer, "use adam or adamw")
    need(cfg.schedule in ("constant", "linear", "cosine"), "schedule", cfg.schedule, "use constant, linear or cosine")
    need(cfg.text_encoder in ("clip", "minilm", "onehot", "auto"), "text-encoder", cfg.text_encoder,
         "use clip, minilm, onehot or auto")
    cameras = cfg.camera_list()
    bad = [c for c in cameras if c not in sim.CAMERAS]
    need(bool(cameras) and not bad, "cameras", cfg.cameras,
         f"{'unknown camera(s) ' + str(bad) if bad else 'no camera named'}; give a comma list of {list(sim.CAMERAS)}")
    hive.ModelConfig.preset(cfg.model)  # an unknown --model names the known presets
    for flag, text in (("model-args", cfg.model_args), ("recipe-model-args", cfg.recipe_model_args)):
        try:
            parse_overrides(text, hive.ModelConfig)
        except ValueError as e:
            raise ValueError(f"--{flag} {text!r}: {e}") from None
    for flag, folder in (("resume", cfg.resume), ("init-from", cfg.init_from), ("data", cfg.data)):
        need(not folder or Path(folder).is_dir(), flag, folder, "no such folder")


# ---------------------------------------------------------------------------------------------
# Process set-up: distributed, device, seeds, code version
# ---------------------------------------------------------------------------------------------

@dataclass
class Dist:
    rank: int = 0  # global rank of this process
    world: int = 1  # number of processes
    local_rank: int = 0  # rank on this machine (selects the GPU)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            torch_dist.barrier()

    def broadcast(self, obj):
        """rank 0's `obj` on every rank."""
        if self.world == 1:
            return obj
        box = [obj]
        torch_dist.broadcast_object_list(box, src=0)
        return box[0]


def setup_distributed(device_name: str) -> tuple[Dist, torch.device]:
    """Under torchrun (WORLD_SIZE > 1): one process per GPU with nccl, or CPU processes with gloo."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Dist(), hive.choose_device(device_name)
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    device = hive.choose_device(device_name, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    else:  # share the cores between the processes of this machine
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", world))))
    if not torch_dist.is_initialized():
        # long timeout: the other ranks wait while rank 0 generates demos or evaluates
        torch_dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=datetime.timedelta(hours=3))
    return Dist(rank, world, local_rank), device


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def sample_rng(seed: int, iteration: int, slot: int, stream: int) -> np.random.Generator:
    """The random stream of one sample of one iteration: a pure function, so resuming and DDP
    sharding reproduce it exactly. stream 0: instruction choice; 1: augmentation."""
    return np.random.default_rng([seed, iteration, slot, stream])


def peak_memory_mb(device: torch.device) -> dict:
    """Peak resident memory of this process (and of the GPU, when used), MiB."""
    out = {}
    if resource is not None:
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
        out["peak_rss_mb"] = round(rss / (2**20 if sys.platform == "darwin" else 2**10), 1)
    if device.type == "cuda":
        out["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
    return out


# ---------------------------------------------------------------------------------------------
# Tasks and data
# ---------------------------------------------------------------------------------------------

def resolve_tasks(cfg: TrainConfig) -> list[str]:
    """--data (its tasks) > --task-set > --tasks > --task, checked by demos.resolve_tasks."""
    if cfg.data:
        root = Path(cfg.data)
        tasks = sorted(p.parent.name for p in root.glob("*/metadata.json"))
        if not tasks:
            raise FileNotFoundError(f"--data {root}: no <task>/metadata.json inside (a dataset written by demos.py)")
        return tasks
    return demos.resolve_tasks(cfg.tasks or cfg.task, cfg.task_set)


def training_variations(cfg: TrainConfig, tasks: list[str]) -> dict[str, list[int]]:
    """Variation ids per task. Multi-task runs use variation 0 of each task (paper Sec. 5.2)
    unless --variations names others; multi-variation runs the training split."""
    out = {}
    for task in tasks:
        spec = "0" if len(tasks) > 1 and cfg.variations == "train" else cfg.variations
        ids = demos.resolve_variations(task, spec)
        if 0 < cfg.n_variations < len(ids):  # evenly spaced: keeps the split's mix of 1/2/3-colour variations
            ids = [ids[int(i)] for i in np.linspace(0, len(ids) - 1, cfg.n_variations).round()]
        out[task] = ids
    return out


def default_data_root(cfg: TrainConfig) -> Path:
    """Generated demos are cached per image size and camera list, so presets never mix."""
    return Path(cfg.data_root) / f"{cfg.image_size}px_{'+'.join(cfg.camera_list())}"


def prepare_data(cfg: TrainConfig, tasks: list[str], dist: Dist) -> tuple[Path, dict[str, list[int]]]:
    """Generate (or reuse) the demonstrations on rank 0; return the dataset root and the
    variations per task. With --data, every variation on disk is used."""
    if cfg.data:
        root = Path(cfg.data)
        variations = {t: sorted(int(v) for v in demos.read_metadata(root, t)["variations"])
                      for t in tasks}
        return root, variations
    root = default_data_root(cfg)
    variations = training_variations(cfg, tasks)
    if dist.main:
        for task in tasks:
            demos.generate(task, variations[task], cfg.demos_per_variation, out=root, image_size=cfg.image_size,
                           cameras=cfg.camera_list(), workers=cfg.demo_workers)
    dist.barrier()
    return root, variations


class EpisodeOrder:
    """Which episodes iteration i trains on, as a pure function of (seed, i).

    Batch i holds positions [i*B, (i+1)*B) of an endless stream made of one seeded permutation
    of the dataset per epoch, so the position in the data order *is* the iteration and a resumed
    run replays exactly the same order. Under DDP each rank takes the slots rank, rank+world, ...
    of every global batch (like DistributedSampler), so the ranks' shards are disjoint.
    Yields lists of (iteration, slot, episode index).
    """

    def __init__(self, n: int, batch_size: int, seed: int, start: int = 0, rank: int = 0, world: int = 1):
        if batch_size % world:
            raise ValueError(f"batch size {batch_size} is not divisible by the {world} DDP processes")
        self.n, self.batch_size, self.seed, self.start, self.rank, self.world = n, batch_size, seed, start, rank, world
        self._epoch, self._perm = -1, None

    def permutation(self, epoch: int) -> np.ndarray:
        if epoch != self._epoch:
            self._epoch, self._perm = epoch, np.random.default_rng([self.seed, epoch, 7]).permutation(self.n)
        return self._perm

    def batch(self, it: int) -> list[tuple[int, int, int]]:
        out = []
        for slot in range(self.rank, self.batch_size, self.world):
            epoch, k = divmod(it * self.batch_size + slot, self.n)
            out.append((it, slot, int(self.permutation(epoch)[k])))
        return out

    def __iter__(self):
        it = self.start
        while True:
            yield self.batch(it)
            it += 1


class TrainEpisodes(torch.utils.data.Dataset):
    """demos.EpisodeDataset (padded whole episodes, decoded-episode cache) + the per-sample
    instruction choice. Item (it, slot, idx) -> the episode's tensors (rgb (T,K,H,W,3) uint8,
    pcd (T,K,H,W,3), gripper_pose (T,7), intrinsics, extrinsics, action (T,8), step_mask (T,),
    task_id (the model's task index)), `instruction` (one of the variation's, drawn from the
    sample's stream) and `iteration`, `slot` (the key of its augmentation stream)."""

    KEYS = ("rgb", "pcd", "gripper_pose", "intrinsics", "extrinsics", "action", "step_mask")

    def __init__(self, root: Path, variations: dict[str, list[int]], task_ids: dict[str, int], seed: int,
                 episodes_per_variation: int | None, max_steps: int, cache_gb: float,
                 paraphrases: dict[tuple[str, int], list[str]] | None = None):
        self.episodes = demos.EpisodeDataset(root, list(variations), variations=variations, max_steps=max_steps,
                                             episodes_per_variation=episodes_per_variation,
                                             cache_bytes=int(cache_gb * 2**30))
        if len(self.episodes) == 0:
            raise ValueError(f"no episodes under {root} for variations {variations}")
        self.task_ids, self.seed = task_ids, seed
        self.paraphrases = paraphrases or {}  # (task, variation) -> extra instructions (--instruction-paraphrases)

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, key: tuple[int, int, int]) -> dict:
        it, slot, idx = key
        ep = self.episodes[idx]
        item = {k: ep[k] for k in self.KEYS}
        item["task_id"] = torch.tensor(self.task_ids[ep["task"]])
        choices = ep["instructions"] + self.paraphrases.get((ep["task"], ep["variation"]), [])
        item["instruction"] = choices[int(sample_rng(self.seed, it, slot, 0).integers(len(choices)))]
        item["iteration"], item["slot"] = torch.tensor(it), torch.tensor(slot)
        return item


# ---------------------------------------------------------------------------------------------
# Preprocessing: a batch of episodes -> the model's batch (model.prepare_observations + augmentation)
# ---------------------------------------------------------------------------------------------

class InstructionBank:
    """Frozen text features, computed once per distinct instruction (the encoder is frozen)."""

    def __init__(self, encoder, device: torch.device):
        self.encoder, self.device = encoder, device
        self._feats: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    def add(self, texts: list[str]) -> None:
        new = sorted({t for t in texts if t not in self._feats})
        if new:
            feats, mask = self.encoder.encode(new)  # (N,L,D), (N,L)
            for t, f, m in zip(new, torch.as_tensor(feats), torch.as_tensor(mask)):
                self._feats[t] = (f.float().to(self.device), m.bool().to(self.device))

    def batch(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,L,D) features and (B,L) mask, padded to the longest instruction of the batch."""
        self.add(texts)
        pairs = [self._feats[t] for t in texts]
        L = max(f.shape[0] for f, _ in pairs)
        feats = torch.stack([F.pad(f, (0, 0, 0, L - f.shape[0])) for f, _ in pairs])  # (B,L,D)
        mask = torch.stack([F.pad(m, (0, L - m.shape[0])) for _, m in pairs])  # (B,L)
        return feats, mask


def draw_augmentation(rng: np.random.Generator, cfg: TrainConfig, H: int, W: int) -> dict:
    """One episode's augmentation: a scale s, a crop offset (x0, y0) in scaled pixels (negative =
    padding) and the three colour factors."""
    s = float(rng.uniform(cfg.scale_min, cfg.scale_max))
    offsets = []
    for size in (W, H):
        extra = int(round(s * size)) - size  # > 0: crop inside the scaled image; < 0: pad around it
        offsets.append(int(rng.integers(min(0, extra), max(0, extra) + 1)))
    j = cfg.jitter
    b, c, sat = (float(rng.uniform(1 - j, 1 + j)) for _ in range(3))
    return {"scale": s, "x0": offsets[0], "y0": offsets[1], "brightness": b, "contrast": c, "saturation": sat}


def color_jitter(rgb: torch.Tensor, b: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """rgb (B,T,K,3,H,W) in [-1,1]; per-episode factors (B,). Brightness, contrast, saturation."""
    x = (rgb + 1) / 2  # [0, 1]
    shape = (-1, 1, 1, 1, 1, 1)
    x = x * b.view(shape)
    gray = (0.299 * x[:, :, :, 0] + 0.587 * x[:, :, :, 1] + 0.114 * x[:, :, :, 2]).unsqueeze(3)  # (B,T,K,1,H,W)
    x = (x - gray.mean(dim=(-2, -1), keepdim=True)) * c.view(shape) + gray.mean(dim=(-2, -1), keepdim=True)
    gray = (0.299 * x[:, :, :, 0] + 0.587 * x[:, :, :, 1] + 0.114 * x[:, :, :, 2]).unsqueeze(3)
    x = (x - gray) * s.view(shape) + gray
    return x.clamp(0, 1) * 2 - 1


def scale_crop(rgb: torch.Tensor, pcd: torch.Tensor, intrinsics: torch.Tensor, scale: torch.Tensor,
               x0: torch.Tensor, y0: torch.Tensor):
    """Resample RGB (bilinear) and point cloud (nearest: no invented 3D points) of each episode by
    the same affine map, and transform the intrinsics so that projections match the new pixels.

    Output pixel index j samples the input at continuous coordinate (j + 0.5 + x0) / s (pixel
    centres at index + 0.5); with pixel index = fx X/Z + cx this gives fx' = s fx and
    cx' = s (cx + 0.5) - 0.5 - x0. rgb, pcd (B,T,K,3,H,W); intrinsics (B,T,K,3,3); scale, x0, y0 (B,).
    """
    B, T, K, C, H, W = rgb.shape
    dev = rgb.device
    j = torch.arange(W, device=dev, dtype=torch.float32)
    i = torch.arange(H, device=dev, dtype=torch.float32)
    s = scale.view(B, 1).float()
    u = (j.view(1, W) + 0.5 + x0.view(B, 1)) / s  # (B,W) input continuous x
    v = (i.view(1, H) + 0.5 + y0.view(B, 1)) / s  # (B,H) input continuous y
    grid = torch.stack([(2 * u / W - 1).view(B, 1, W).expand(B, H, W),
                        (2 * v / H - 1).view(B, H, 1).expand(B, H, W)], dim=-1)  # (B,H,W,2)

    def warp(x: torch.Tensor, mode: str) -> torch.Tensor:
        flat = x.reshape(B, T * K * C, H, W)  # (B, T*K*C, H, W)
        return F.grid_sample(flat, grid, mode=mode, padding_mode="zeros", align_corners=False).view(B, T, K, C, H, W)

    A = torch.zeros(B, 3, 3, device=dev)
    A[:, 0, 0] = A[:, 1, 1] = s.view(B)
    A[:, 0, 2] = 0.5 * (s.view(B) - 1) - x0.float()
    A[:, 1, 2] = 0.5 * (s.view(B) - 1) - y0.float()
    A[:, 2, 2] = 1
    intr = A.view(B, 1, 1, 3, 3) @ intrinsics  # (B,T,K,3,3)
    return warp(rgb, "bilinear"), warp(pcd, "nearest"), intr


def augment_inputs(x: dict, gripper_pose: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
            aug: dict) -> dict:
    """Augment the output of model.prepare_observations (rgb, pcd (B,T,K,3,H,W)): colour jitter,
    then one scale-and-crop of RGB and point cloud per episode; the gripper map is recomputed with
    the transformed intrinsics, so it stays an exact one-hot aligned with both. `aug`: per-episode
    tensors (B,) scale, x0, y0, brightness, contrast, saturation (draw_augmentation)."""
    H, W = x["rgb"].shape[-2:]
    rgb = color_jitter(x["rgb"], aug["brightness"], aug["contrast"], aug["saturation"])
    rgb, pcd, intrinsics = scale_crop(rgb, x["pcd"], intrinsics, aug["scale"], aug["x0"], aug["y0"])
    gmap = hive.gripper_map(gripper_pose[..., :3], intrinsics, extrinsics, H, W)  # (B,T,K,1,H,W)
    return {"rgb": rgb, "pcd": pcd, "gripper_map": gmap}


def model_inputs(rgb_uint8: torch.Tensor, pcd: torch.Tensor, gripper_pose: torch.Tensor, intrinsics: torch.Tensor,
                 extrinsics: torch.Tensor, aug: dict | None = None) -> dict:
    """Channel-first camera data (B,T,K,3,H,W) -> the model's visual inputs: rgb in [-1,1], pcd
    (B,T,K,3,H,W), gripper_map (B,T,K,1,H,W), through model.prepare_observations (the rollouts'
    preprocessing), then `augment_inputs` when `aug` is given."""
    x = hive.prepare_observations(rgb_uint8.movedim(-3, -1), pcd.movedim(-3, -1), gripper_pose, intrinsics, extrinsics)
    return x if aug is None else augment_inputs(x, gripper_pose, intrinsics, extrinsics, aug)


def training_batch(raw: dict, bank: InstructionBank, cfg: TrainConfig, device: torch.device, augment: bool) -> dict:
    """A collated batch of episodes -> the model's batch on `device`: model.prepare_observations,
    the rollouts' preprocessing, then (when training) `augment_inputs`. Steps after the longest real
    episode of the batch are dropped (they are all padding)."""
    T = int(raw["step_mask"].sum(1).max())
    cut = lambda k: raw[k][:, :T].to(device, non_blocking=True)
    camera = {k: cut(k) for k in ("rgb", "pcd", "gripper_pose", "intrinsics", "extrinsics")}  # rgb (B,T,K,H,W,3)
    batch = hive.prepare_observations(**camera)
    if augment:
        H, W = batch["rgb"].shape[-2:]
        draws = [draw_augmentation(sample_rng(cfg.seed, int(it), int(slot), 1), cfg, H, W)
                 for it, slot in zip(raw["iteration"].tolist(), raw["slot"].tolist())]
        aug = {k: torch.tensor([d[k] for d in draws], device=device) for k in draws[0]}
        batch = augment_inputs(batch, camera["gripper_pose"], camera["intrinsics"], camera["extrinsics"], aug)
    batch["instr"], batch["instr_mask"] = bank.batch(raw["instruction"])
    batch.update(step_mask=cut("step_mask"), action=cut("action"), task_id=raw["task_id"].to(device))
    return batch


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------

def file_record(path: Path) -> dict:
    data = Path(path).read_bytes()
    return {"file": Path(path).name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def rng_state() -> dict:
    """RNG states of this process (weights_only-loadable types only)."""
    np_state = np.random.get_state()
    return {
        "python": random.getstate(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: dict) -> None:
    random.setstate(tuple(s if not isinstance(s, list) else tuple(s) for s in state["python"]))
    np_state = state["numpy"]
    np.random.set_state((np_state[0], np_state[1].numpy().astype(np.uint32), *np_state[2:]))
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(folder: Path, net: torch.nn.Module, optimizer: torch.optim.Optimizer | None,
                    iteration: int, rng_states: list[dict] | None, config: dict) -> None:
    """Weights (safetensors) + training state (torch.save of tensors and plain types) + config.json;
    checkpoint.json is renamed last, so a kill at any point leaves the previous checkpoint usable."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "config.json").exists():
        sim.write_json(folder / "config.json", config)
    weights = folder / f"weights_{iteration:08d}.safetensors"
    tensors = {k: v.detach().cpu().clone().contiguous() for k, v in net.state_dict().items()}
    sim.atomic_write(weights, lambda p: save_safetensors(tensors, str(p), metadata={"iteration": str(iteration)}))
    pointer = {"iteration": iteration, "weights": file_record(weights)}
    if optimizer is not None:
        state = folder / f"train_state_{iteration:08d}.pt"
        sim.atomic_write(state, lambda p: torch.save({"iteration": iteration, "optimizer": optimizer.state_dict(),
                                                  "rng": rng_states}, p))
        pointer["train_state"] = file_record(state)
    sim.write_json(folder / "checkpoint.json", pointer)
    keep = {pointer["weights"]["file"], pointer.get("train_state", {}).get("file")}
    for old in list(folder.glob("weights_*.safetensors")) + list(folder.glob("train_state_*.pt")):
        if old.name not in keep:
            old.unlink()


TEMP_NAME = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp$")  # sim.atomic_write's temporary names


def _process_alive(pid: int, windows: bool = os.name == "nt") -> bool:
    """Whether process `pid` is running. POSIX: signal 0 (no signal is sent). Windows, where
    os.kill(pid, 0) would send CTRL_C_EVENT: OpenProcess + GetExitCodeProcess (259 = STILL_ACTIVE)."""
    if windows:
        import ctypes
        kernel32 = ctypes.WinDLL("kernel32", use_last_error=True)
        handle = kernel32.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return ctypes.get_last_error() == 5  # ERROR_ACCESS_DENIED: it exists, it is someone else's
        code = ctypes.c_ulong()
        ok = kernel32.GetExitCodeProcess(handle, ctypes.byref(code))
        kernel32.CloseHandle(handle)
        return bool(ok) and code.value == 259
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def remove_stale_temp_files(run_dir: Path) -> list[Path]:
    """Delete the temporary files of writes that were killed midway (sim.atomic_write's
    .NAME.PID.tmp whose process is gone, or is this one, which is not writing yet) in a run
    folder, its snapshots and videos; return them. The files they were to replace are intact."""
    run_dir = Path(run_dir)
    folders = [run_dir, run_dir / "videos", *sorted(run_dir.glob("snapshots/*"))]
    removed = []
    for folder in folders:
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob(".*.tmp")):
            m = TEMP_NAME.match(path.name)
            if m and path.is_file() and (int(m["pid"]) == os.getpid() or not _process_alive(int(m["pid"]))):
                path.unlink()
                removed.append(path)
    return removed


def truncate_metrics(path: Path, iteration: int) -> int:
    """On resume from `iteration`: drop the lines of metrics.jsonl that the interrupted run logged
    after it (the resumed run logs those iterations again) and a last line cut short by the kill;
    rewrite the file atomically. Lines that are not records of ours are kept. Returns the number
    of lines dropped."""
    path = Path(path)
    if not path.is_file():
        return 0
    lines = path.read_bytes().splitlines(keepends=True)  # bytes: kept lines are rewritten unchanged
    keep = []
    for n, line in enumerate(lines):
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            if n == len(lines) - 1 and not line.endswith(b"\n"):
                continue  # cut short by the kill
            keep.append(line)
            continue
        it = record.get("iteration") if isinstance(record, dict) else None
        if isinstance(it, int) and it > iteration:
            continue
        keep.append(line)
    if len(keep) != len(lines):
        sim.atomic_write(path, lambda p: Path(p).write_bytes(b"".join(keep)))
    return len(lines) - len(keep)


def make_text_encoder(name: str, model_preset: str, variations: dict[str, list[int]]):
    """The frozen text encoder of a new run: the model preset's when it names one (the Table 7
    rows --model onehot / minilm / clip), else `name`; 'auto' is model.TextEncoder's (CLIP if
    available, else MiniLM). 'clip' raises model.EncoderUnavailable when CLIP cannot be loaded.
    onehot: one class per training (task, variation), its instructions mapped to it; others -> 0s."""
    preset_encoder = hive.ModelConfig.preset(model_preset).text_encoder
    if preset_encoder != "auto":
        name = preset_encoder
    if name != "onehot":
        return hive.TextEncoder(name)
    vocab, n = {}, 0
    for task, ids in variations.items():
        for v in ids:
            for text in sim.instructions(task, sim.variation_spec(task, v)):
                vocab[text] = n
            n += 1
    return hive.TextEncoder("onehot", vocabulary=vocab)


# ---------------------------------------------------------------------------------------------
# Optimiser and schedule
# ---------------------------------------------------------------------------------------------

def make_optimizer(net: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    decay = [p for p in net.parameters() if p.requires_grad and p.dim() > 1]
    no_decay = [p for p in net.parameters() if p.requires_grad and p.dim() <= 1]  # biases, norms, embeddings' gains
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if cfg.optimizer == "adam":
        return torch.optim.Adam(groups, lr=cfg.lr, betas=(0.9, cfg.beta2))
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, cfg.beta2))
    raise ValueError(f"unknown optimizer {cfg.optimizer!r}; known: adam, adamw")


def lr_at(it: int, cfg: TrainConfig) -> float:
    """Learning rate of iteration `it`: linear warm-up, then constant (with an optional linear decay
    over the last `decay` iterations) / linear / cosine decay."""
    if cfg.warmup and it < cfg.warmup:
        return cfg.lr * (it + 1) / cfg.warmup
    frac = (it - cfg.warmup) / max(1, cfg.iterations - cfg.warmup)
    if cfg.schedule == "constant":
        left = cfg.iterations - it  # iterations still to run, this one included
        return cfg.lr * left / cfg.decay if 0 < left < cfg.decay else cfg.lr
    if cfg.schedule == "linear":
        return cfg.lr * max(0.0, 1 - frac)
    if cfg.schedule == "cosine":
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))
    raise ValueError(f"unknown schedule {cfg.schedule!r}; known: constant, linear, cosine")


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------

def run_name(cfg: TrainConfig, tasks: list[str]) -> str:
    if cfg.data:
        name = Path(cfg.data).name
    elif cfg.task_set:
        name = cfg.task_set
    elif len(tasks) <= 3:
        name = "+".join(tasks)
    else:
        name = f"{len(tasks)}tasks"
    return f"{name}-{cfg.preset}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}"


def model_config_for(cfg: TrainConfig, tasks: list[str], encoder, cameras: tuple[str, ...], image_size: int):
    """ModelConfig preset + what the data and the text encoder impose + --model-args overrides."""
    preset = hive.ModelConfig.preset(cfg.model)
    data_fields = dict(image_size=image_size, batch_cameras=cameras, text_encoder=encoder.name, text_dim=encoder.dim,
                       n_tasks=len(tasks), max_steps=max(sim.TASKS[t].max_steps for t in tasks))
    if preset.cameras == hive.ModelConfig().cameras:  # the preset does not choose its own views (one_view does)
        data_fields["cameras"] = cameras
    overrides = {**parse_overrides(cfg.recipe_model_args, hive.ModelConfig),
                 **parse_overrides(cfg.model_args, hive.ModelConfig)}
    return hive.ModelConfig.preset(cfg.model, **{**data_fields, **overrides})


def log_line(path: Path, record: dict) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(record) + "\n")


def train(cfg: TrainConfig, command: str = "") -> Path:
    """Train (or resume) one run; returns its folder. Rank 0 evaluates the final checkpoint (and
    exports it to cfg.export; `command` is the command line recorded there)."""
    validate_config(cfg)
    hive.keep_freed_memory()  # glibc would hand each step's activations back to the kernel: a quarter of the CPU time
    dist, device = setup_distributed(cfg.device)
    seed_everything(cfg.seed + dist.rank)
    if cfg.resume and not (Path(cfg.resume) / "checkpoint.json").is_file():
        raise hive.CheckpointError(f"--resume {cfg.resume}: no checkpoint.json there yet (the run stopped before "
                                   f"its first checkpoint, at iteration {cfg.checkpoint_every}); start it again "
                                   "without --resume")
    resumed = hive.load_checkpoint(Path(cfg.resume), with_train_state=True) if cfg.resume else None
    if resumed and cfg.iterations < int(resumed[2]["iteration"]):
        # refused rather than stored: config.json would claim fewer iterations than the weights have had
        raise ValueError(f"--resume {cfg.resume}: --iterations {cfg.iterations} is fewer than the "
                         f"{int(resumed[2]['iteration'])} iterations already done; give --iterations "
                         f"{int(resumed[2]['iteration'])} or more (or leave it out to keep the stored value)")
    init = hive.load_checkpoint(Path(cfg.init_from)) if cfg.init_from and not resumed else None
    base = resumed or init  # (config, weights, train_state): where the architecture comes from
    if base:  # before generating any demo: a config train.py did not write fails now, by name
        source = Path(cfg.resume or cfg.init_from) / "config.json"
        missing = [k for k in ("tasks", "text_encoder", "model") if k not in base[0]]
        missing += [f"model.{k}" for k in ("batch_cameras", "image_size", "max_steps")
                    if k not in base[0].get("model", {})]
        if missing:
            raise hive.CheckpointError(f"{source} lacks {missing} (not a run folder written by train.py?)")

    # --- tasks, data, run folder ---
    tasks = resolve_tasks(cfg)
    model_tasks = base[0]["tasks"] if base else tasks
    missing = [t for t in tasks if t not in model_tasks]
    if missing:
        raise ValueError(f"{cfg.resume or cfg.init_from}: tasks {missing} are not among the checkpoint's {model_tasks}")
    if cfg.resume:
        run_dir = Path(cfg.resume)
    else:
        run_dir = Path(cfg.out) if cfg.out else Path("runs") / dist.broadcast(run_name(cfg, tasks))
    if dist.main:
        for path in remove_stale_temp_files(run_dir):
            print(f"removed {path}: the temporary file of a write that was interrupted "
                  "(the file it was to replace is intact)")
    encoder = None
    if not base:  # before generating demos: a text encoder that cannot be loaded fails in seconds
        encoder = make_text_encoder(cfg.text_encoder, cfg.model, training_variations(cfg, tasks) if not cfg.data
                                    else prepare_data(cfg, tasks, dist)[1])
        if not cfg.data:  # ... and so does a --model-args value the model config refuses
            model_config_for(cfg, tasks, encoder, cfg.camera_list(), cfg.image_size)
    root, variations = prepare_data(cfg, tasks, dist)
    max_steps = max(sim.TASKS[t].max_steps if t in sim.TASKS else 0 for t in model_tasks)
    if base:
        max_steps = int(base[0]["model"]["max_steps"])
    paraphrases = {(t, v): sim.paraphrases(t, v, cfg.instruction_paraphrases, seed=cfg.seed)
                   for t in tasks for v in variations[t]} if cfg.instruction_paraphrases else None
    data = TrainEpisodes(root, variations, {t: model_tasks.index(t) for t in tasks}, cfg.seed,
                         None if cfg.data else cfg.demos_per_variation, max_steps, cfg.cache_gb, paraphrases)

    # --- what the data looks like: cameras and image size, identical for every task ---
    looks = {(tuple(m["cameras"]), tuple(m["image_size"])) for m in data.episodes.meta.values()}
    if len(looks) != 1:
        raise ValueError(f"the datasets under {root} disagree on cameras / image size: {sorted(looks)}")
    (cameras, (H, W)), = looks
    if H != W:
        raise ValueError(f"{root}: images are {H}x{W}; the model needs square images")

    # --- text encoder and model config (a checkpoint's when resuming or finetuning) ---
    if base:
        config = dict(base[0])
        encoder = hive.encoder_from_config(config)
        if (list(cameras), H) != (list(config["model"]["batch_cameras"]), config["model"]["image_size"]):
            raise ValueError(f"{cfg.resume or cfg.init_from} was trained on cameras {config['model']['batch_cameras']} "
                             f"at {config['model']['image_size']} px; the data under {root} has {list(cameras)} "
                             f"at {H} px")
    else:
        config = {"model": model_config_for(cfg, tasks, encoder, cameras, H).to_dict(),
                  "text_encoder": encoder.state(), "tasks": tasks}
    bank = InstructionBank(encoder, device)
    bank.add([s for t in tasks for v in variations[t] for s in data.episodes.instructions(t, v)])
    bank.add([s for texts in (paraphrases or {}).values() for s in texts])
    config.update(
        trained_tasks=tasks, variations=variations, image_size=int(H), cameras=list(cameras),
        preset=cfg.preset, code_version=demos.code_version(()), data=str(root), demo_seed_range=list(demos.DEMO_SEEDS),
        train=dataclasses.asdict(cfg), init_from=cfg.init_from or config.get("init_from"),
    )
    net = hive.build_model(config).to(device)
    if base:
        hive.check_state_dict(net, base[1], cfg.resume or cfg.init_from)
        net.load_state_dict(base[1])
    optimizer = make_optimizer(net, cfg)
    start = 0
    if resumed:
        state = resumed[2]
        try:
            optimizer.load_state_dict(state["optimizer"])
        except (ValueError, KeyError) as e:
            raise hive.CheckpointError(f"{run_dir}: the optimiser state does not match the model and "
                                       f"optimiser: {e}") from None
        start = int(state["iteration"])
        if len(state["rng"]) != dist.world:
            raise hive.CheckpointError(f"{run_dir} was saved by {len(state['rng'])} processes; resume it with as many "
                                  f"(got {dist.world})")
        set_rng_state(state["rng"][dist.rank])
        if dist.main:
            dropped = truncate_metrics(run_dir / "metrics.jsonl", start)
            if dropped:
                print(f"{run_dir / 'metrics.jsonl'}: dropped {dropped} line(s) logged after the checkpoint of "
                      f"iteration {start} (this resume logs them again)")
    ddp = net
    if dist.world > 1:
        ddp = torch.nn.parallel.DistributedDataParallel(net,
                                                        device_ids=[device.index] if device.type == "cuda" else None)
    if dist.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        sim.write_json(run_dir / "config.json", config)
        print(f"run {run_dir}: tasks {tasks}, {len(data)} episodes, text encoder {config['text_encoder']}, "
              f"{sum(p.numel() for p in net.parameters()):,} parameters, device {device}, {dist.world} process(es), "
              f"iterations {start} -> {cfg.iterations}")

    # --- the loop ---
    order = EpisodeOrder(len(data), cfg.batch_size, cfg.seed, start, dist.rank, dist.world)
    loader = iter(torch.utils.data.DataLoader(  # its own generator: creating it leaves the global RNG untouched
        data, batch_sampler=order, collate_fn=demos.collate_episodes, num_workers=cfg.num_workers,
        persistent_workers=cfg.num_workers > 0, generator=torch.Generator().manual_seed(cfg.seed)))
    end = min(cfg.iterations, start + cfg.stop_after) if cfg.stop_after else cfg.iterations
    bar = tqdm(total=cfg.iterations, initial=start, disable=not dist.main, desc="train", dynamic_ncols=True)
    metrics = run_dir / "metrics.jsonl"
    window, t_window, cpu_window, t_train = [], time.perf_counter(), time.process_time(), 0.0
    t_start = time.perf_counter()  # wall clock of this invocation's loop (training + periodic evaluations)
    it = start
    net.train()
    while it < end:
        t0 = time.perf_counter()
        raw = next(loader)
        t1 = time.perf_counter()
        batch = training_batch(raw, bank, cfg, device, augment=cfg.augment)
        t2 = time.perf_counter()
        for group in optimizer.param_groups:
            group["lr"] = lr_at(it, cfg)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            out = ddp(batch)
            loss, parts = hive.compute_loss(out, batch, net.cfg)  # Eq. (8)
        t3 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t4 = time.perf_counter()
        grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else math.inf)
        optimizer.step()
        it += 1
        t5 = time.perf_counter()
        t_train += t5 - t0
        # wall seconds of each phase: data loading, preprocessing + augmentation, forward + loss, backward, optimiser
        phases = {"s_data": t1 - t0, "s_augment": t2 - t1, "s_forward": t3 - t2, "s_backward": t4 - t3,
                  "s_optim": t5 - t4}
        window.append({"loss": loss.item(), **{k: float(v) for k, v in parts.items()}, "grad_norm": float(grad_norm),
                       **phases})
        bar.update(1)
        if it % cfg.log_every == 0 or it == end:
            record = {"iteration": it, "lr": lr_at(it - 1, cfg),
                      **{k: float(np.mean([w[k] for w in window])) for k in window[0]},
                      "it_per_s": len(window) / max(time.perf_counter() - t_window, 1e-9),
                      # all threads: robust to a busy machine
                      "cpu_s_per_it": (time.process_time() - cpu_window) / len(window),
                      "train_seconds": round(t_train, 2), "wall_seconds": round(time.perf_counter() - t_start, 2),
                      **peak_memory_mb(device)}
            bar.set_postfix(loss=f"{record['loss']:.4f}")
            if dist.main:
                log_line(metrics, record)
            window, t_window, cpu_window = [], time.perf_counter(), time.process_time()
        if it % cfg.checkpoint_every == 0 or it == end or (cfg.keep_every and it % cfg.keep_every == 0):
            checkpoint(run_dir, net, optimizer, it, config, cfg, dist)
        if cfg.eval_every and it % cfg.eval_every == 0 and it < cfg.iterations:
            if dist.main:
                periodic_eval(net, config, encoder, cfg, it, metrics, device, time.perf_counter() - t_start)
            dist.barrier()
            net.train()
            t_window, cpu_window = time.perf_counter(), time.process_time()
    bar.close()

    if dist.main and it >= cfg.iterations and cfg.eval_episodes > 0:  # the other ranks are done
        results = evaluate.evaluate_run(run_dir, episodes=cfg.eval_episodes, seed=cfg.eval_seed, device=str(device),
                                        save_videos=cfg.eval_videos)
        print(evaluate.markdown_table(results))
        print(f"results written to {run_dir / 'results.json'}")
    if dist.main and cfg.export and it >= cfg.iterations:
        export_checkpoint(run_dir, Path(cfg.export), command)
        print(f"checkpoint exported to {cfg.export}")
    return run_dir


def export_checkpoint(run_dir: Path, dest: Path, command: str = "") -> None:
    """A self-contained, loadable checkpoint folder from a run: the newest weights, config.json,
    checkpoint.json (without the optimiser state), results.json and COMMAND (how it was made).
    Every file is written atomically; `evaluate.load_policy(dest)` loads it."""
    run_dir, dest = Path(run_dir), Path(dest)
    config, _, _ = hive.load_checkpoint(run_dir)  # verifies the weights' size and sha256
    pointer = hive.read_json(run_dir / "checkpoint.json", "checkpoint pointer")
    dest.mkdir(parents=True, exist_ok=True)
    weights = hive.verify_file(run_dir, pointer["weights"])
    sim.atomic_write(dest / weights.name, lambda p: Path(p).write_bytes(weights.read_bytes()))
    for old in dest.glob("weights_*.safetensors"):
        if old.name != weights.name:
            old.unlink()
    sim.write_json(dest / "config.json", config)
    if (run_dir / "results.json").exists():
        sim.write_json(dest / "results.json", hive.read_json(run_dir / "results.json", "results"))
    text = (command or "(made by train.export_checkpoint)") + f"\n# code version {config.get('code_version')}\n"
    sim.atomic_write(dest / "COMMAND", lambda p: Path(p).write_text(text))
    sim.write_json(dest / "checkpoint.json", {"iteration": pointer["iteration"], "weights": pointer["weights"]})


def checkpoint(run_dir: Path, net, optimizer, it: int, config: dict, cfg: TrainConfig, dist: Dist) -> None:
    """Gather every rank's RNG state; rank 0 writes the checkpoint (and a snapshot when due)."""
    rngs = [rng_state()]
    if dist.world > 1:
        rngs = [None] * dist.world
        torch_dist.all_gather_object(rngs, rng_state())
    if dist.main:
        save_checkpoint(run_dir, net, optimizer, it, rngs, config)
        if cfg.keep_every and it % cfg.keep_every == 0:
            save_checkpoint(run_dir / "snapshots" / f"iter_{it:08d}", net, None, it, None, config)


def periodic_eval(net, config: dict, encoder, cfg: TrainConfig, it: int, metrics: Path, device,
                  wall_seconds: float = 0.0) -> None:
    """A point of the learning curve with the in-memory model: the split "validation" only (training
    variations, validation seeds; evaluate.check_validation_plan), so that the curves a recipe is
    chosen on never see the test episodes or unseen variations the final evaluation reports."""
    policy = evaluate.CheckpointPolicy(net, config, encoder, device)
    record = {"iteration": it, "wall_seconds": round(wall_seconds, 2), "eval": {}}
    o = evaluate.validation_point(policy, config, cfg.eval_every_episodes)["overall"]
    record["eval"]["validation"] = {k: o[k] for k in ("success_rate", "successes", "n_episodes", "ci95",
                                                      "failures", "episodes_per_minute")}
    log_line(metrics, record)
    tqdm.write(f"iteration {it}: " + ", ".join(f"{s} {r['success_rate']:.0%}" for s, r in record["eval"].items()))


def resume_config(run_dir: str | Path, overrides: dict | None = None) -> TrainConfig:
    """The stored TrainConfig of a run, with the few fields that may change on resume."""
    overrides = dict(overrides or {})
    bad = sorted(set(overrides) - RESUMABLE_OVERRIDES)
    if bad:
        raise ValueError(f"--resume {run_dir}: {bad} cannot change when resuming (the run's stored values are used); "
                         f"only {sorted(RESUMABLE_OVERRIDES - {'resume'})} can")
    path = Path(run_dir) / "config.json"
    stored = hive.read_json(path, f"--resume {run_dir}")
    if not isinstance(stored, dict) or not isinstance(stored.get("train"), dict):
        raise hive.CheckpointError(f"--resume {run_dir}: {path} has no \"train\" section "
                                   "(not a run folder written by train.py?)")
    unknown = sorted(set(stored["train"]) - {f.name for f in dataclasses.fields(TrainConfig)})
    if unknown:
        raise hive.CheckpointError(f"--resume {run_dir}: {path} stores TrainConfig fields {unknown} that this train.py "
                              f"does not have (written by another version?)")
    return TrainConfig(**{**stored["train"], **overrides, "resume": str(run_dir)})


DESCRIPTION = (__doc__.split("\n\n")[0] + "\n\nThe defaults shown are the ones this command line uses: the "
               "--preset's (quick unless given; put --preset before --help to see another preset's), or with "
               "--resume the stored run's. 'paper:' in a comment is the paper's value.")


def parse_args(argv: list[str] | None = None) -> tuple[TrainConfig, bool]:
    """train.py's command line (sim.parse_cli over TrainConfig) -> (config, --debug). The defaults
    are the preset's (quick unless --preset is given) or, with --resume, the stored run's; a
    resumed run may change only RESUMABLE_OVERRIDES. Checked by validate_config."""
    argv = list(sys.argv[1:] if argv is None else argv)
    resume = sim.option_value(argv, "--resume")
    stored = resume_config(resume) if resume else None
    default = stored or TrainConfig.preset_config(sim.option_value(argv, "--preset") or "quick")
    cfg, debug = sim.parse_cli(TrainConfig, argv, "train.py", DESCRIPTION, default=default)
    if stored:
        changed = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(TrainConfig)
                   if getattr(cfg, f.name) != getattr(stored, f.name)}
        cfg = resume_config(resume, changed)  # refuses a change of anything but RESUMABLE_OVERRIDES
    validate_config(cfg)
    return cfg, debug


def main(argv: list[str] | None = None) -> Path:
    """The command line. User errors (sim.USER_ERRORS) end in one 'train.py: error: ...' line and exit
    status 2 (sim.USER_ERROR_STATUS); --debug re-raises them with their traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = shlex.join(["python", "train.py", *argv])
    try:
        cfg, _ = parse_args(argv)
        return train(cfg, command)
    except sim.USER_ERRORS as e:  # bad values, missing or damaged files, CLIP that cannot be loaded: one clear line
        if "--debug" in argv:
            raise
        sim.fail("train.py", e)
    finally:
        if torch_dist.is_initialized():
            torch_dist.destroy_process_group()


if __name__ == "__main__":
    main()
