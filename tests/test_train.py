"""train.py: CLI end to end, exact resume, checkpoints and their errors, augmentation geometry, DDP.

Budget: about 120 s on 2 CPU cores. Every run uses the tiny preset on push_buttons variations 0
and 1 (one button each, 2 macro-steps), generated once per module through train.py's own path.
"""
import dataclasses
import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import evaluate
import model as hive
import sim
import train

REPO = Path(__file__).resolve().parent.parent
TINY = ["--preset", "tiny", "--task", "push_buttons", "--variations", "0,1"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")


def tiny_run(out: Path, data_root: Path, *extra: str) -> Path:
    return train.main([*TINY, "--data-root", str(data_root), "--out", str(out), "--eval-episodes", "0", *extra])


def weights(run: Path) -> dict[str, torch.Tensor]:
    return hive.load_checkpoint(run)[1]


@pytest.fixture(scope="module")
def run_a(tmp_path_factory, data_root) -> Path:
    """4 iterations in one go (dropout and observation masking on: the RNG state matters)."""
    return tiny_run(tmp_path_factory.mktemp("a") / "run", data_root)


# --- the command line ----------------------------------------------------------------------

def test_bf16_training_runs_and_logs_finite_losses(tmp_path, data_root):
    run = tiny_run(tmp_path / "run", data_root, "--bf16")
    assert json.loads((run / "config.json").read_text())["train"]["bf16"] is True
    lines = [json.loads(s) for s in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == 4 and all(np.isfinite(r["loss"]) and np.isfinite(r["grad_norm"]) for r in lines)
    assert all(v.dtype == torch.float32 for v in weights(run).values())  # the weights stay float32


def test_instruction_paraphrases_join_the_templates_that_training_draws_from(tmp_path, data_root, monkeypatch):
    """--instruction-paraphrases N: each training variation's N paraphrases (sim.paraphrases) join its
    templates; the instructions drawn for the batches include them; a one-hot encoder is refused."""
    drawn = []
    real = train.InstructionBank.batch
    monkeypatch.setattr(train.InstructionBank, "batch", lambda self, texts: drawn.extend(texts) or real(self, texts))
    tiny_run(tmp_path / "run", data_root, "--instruction-paraphrases", "5", "--iterations", "6", "--batch-size", "4")
    allowed = {text for v in (0, 1)
               for text in sim.instructions("push_buttons", v) + sim.paraphrases("push_buttons", v, 5)}
    assert drawn and set(drawn) <= allowed
    assert set(drawn) - {t for v in (0, 1) for t in sim.instructions("push_buttons", v)}  # some paraphrase drawn
    with pytest.raises(SystemExit):
        tiny_run(tmp_path / "run2", data_root, "--instruction-paraphrases", "5", "--text-encoder", "onehot")


def test_learning_curve_is_on_validation_episodes_only(tmp_path, data_root, monkeypatch):
    run = tiny_run(tmp_path / "run", data_root, "--eval-every", "2", "--eval-every-episodes", "1")
    points = [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if "eval" in r]
    assert [p["iteration"] for p in points] == [2] and all(set(p["eval"]) == {"validation"} for p in points)
    # the guard is wired into the curve: planting test episodes (seen split) in its plan fails the run
    real = evaluate.plan_episodes
    monkeypatch.setattr(evaluate, "plan_episodes", lambda config, task, split, *a: real(config, task, "seen", *a))
    with pytest.raises(AssertionError, match="may not be used to choose"):
        tiny_run(tmp_path / "run2", data_root, "--eval-every", "2", "--eval-every-episodes", "1")


def test_cli_end_to_end_tiny_preset_trains_saves_evaluates(tmp_path, data_root, capsys):
    argv = [*TINY, "--data-root", str(data_root), "--out", str(tmp_path / "run"), "--eval-episodes", "2",
            "--export", str(tmp_path / "exported")]
    run = train.main(argv)
    config = json.loads((run / "config.json").read_text())
    assert config["preset"] == "tiny" and config["trained_tasks"] == ["push_buttons"]
    assert config["variations"] == {"push_buttons": [0, 1]}
    assert config["text_encoder"]["name"] == "minilm"  # the tiny preset pins its encoder
    assert json.loads((run / "checkpoint.json").read_text())["iteration"] == 4
    lines = [json.loads(s) for s in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in lines] == [1, 2, 3, 4]
    assert all(np.isfinite(r["loss"]) and r["it_per_s"] > 0 and r["peak_rss_mb"] > 0 for r in lines)
    results = json.loads((run / "results.json").read_text())
    assert set(results["splits"]) == {"seen", "unseen", "unseen_corrupted"}
    for split in results["splits"].values():
        st = split["tasks"]["push_buttons"]
        assert st["n_episodes"] == 2 and sum(st["failures"].values()) == 2 - st["successes"]
    assert "| seen | push_buttons | 2 |" in capsys.readouterr().out

    # --export: a folder with weights, config, results and the command, loadable without the run
    exported = tmp_path / "exported"
    assert sorted(p.name for p in exported.iterdir()) == sorted(
        ["COMMAND", "checkpoint.json", "config.json", "results.json", "weights_00000004.safetensors"])
    assert "train_state" not in json.loads((exported / "checkpoint.json").read_text())
    assert (exported / "COMMAND").read_text().startswith("python train.py --preset tiny")
    assert json.loads((exported / "results.json").read_text()) == results
    reloaded = evaluate.load_policy(exported, "cpu")
    for k, v in weights(run).items():
        assert torch.equal(reloaded.model.state_dict()[k], v)

    # evaluate.py's CLI on the same checkpoint: unseen variations, corrupted instructions, a GIF
    res_path = tmp_path / "eval" / "results.json"
    res = evaluate.main(["--checkpoint", str(run), "--episodes", "2", "--variations", "unseen",
                         "--instructions", "corrupted", "--save-videos", "1", "--out", str(res_path)])
    assert json.loads(res_path.read_text()) == json.loads(json.dumps(res))
    assert res["splits"]["unseen"]["tasks"]["push_buttons"]["n_episodes"] == 2
    from PIL import Image
    (gif,) = res["videos"]
    with Image.open(gif) as im:
        assert im.n_frames >= 2  # one frame per macro-step + the final observation


def test_quick_preset_pins_minilm_paper_preset_keeps_clip():
    """The quick recipe was measured with MiniLM: a machine that could download CLIP must not
    silently run another recipe. The paper presets use the paper's CLIP."""
    assert train.parse_args(["--task", "push_buttons"])[0].text_encoder == "minilm"  # the CLI default preset: quick
    assert train.parse_args(["--preset", "quick", "--text-encoder", "clip"])[0].text_encoder == "clip"
    for preset in ("paper", "paper_code"):
        assert train.parse_args(["--preset", preset])[0].text_encoder == "clip"
    # a model preset that is a Table 7 encoder row chooses its encoder
    enc = train.make_text_encoder("clip", "onehot", {"push_buttons": [0, 1]})
    assert enc.name == "onehot" and enc.dim == 2


def test_tower_preset_is_the_quick_recipe_with_fittable_targets_and_ten_demos():
    cfg = train.parse_args(["--preset", "tower"])[0]
    quick = train.parse_args(["--preset", "quick"])[0]
    assert (cfg.task, cfg.demos_per_variation, cfg.image_size, cfg.text_encoder) == ("tower", 10, 64, "minilm")
    enc = train.make_text_encoder("onehot", "onehot", {"tower": [0, 1]})
    m = train.model_config_for(cfg, ["tower"], enc, tuple(sim.CAMERAS), 64)
    q = train.model_config_for(quick, ["tower"], enc, tuple(sim.CAMERAS), 64)
    assert (m.heatmap_near, m.heatmap_below, m.rotation_symmetry) == (0.05, True, 4)
    assert (q.heatmap_near, q.heatmap_below, q.rotation_symmetry) == (0.0, False, 1)
    # nothing else of the model differs
    assert dataclasses.replace(m, heatmap_near=0.0, heatmap_below=False, rotation_symmetry=1) == q


def test_paper_preset_without_clip_fails_with_a_clear_message_not_a_fallback(tmp_path, monkeypatch):
    """No CLIP weights and no hub here (conftest sets HF_HUB_OFFLINE): the paper preset stops at
    once with one line naming the encoder and the way out, instead of training with MiniLM."""
    monkeypatch.setattr(hive, "CLIP_NAME", "no-such-org/clip-not-cached")  # as on a machine with no CLIP copy
    argv = ["--preset", "paper", "--task", "push_buttons", "--variations", "0", "--demos-per-variation", "1",
            "--image-size", "32", "--iterations", "1", "--data-root", str(tmp_path / "data"),
            "--out", str(tmp_path / "run")]
    with pytest.raises(SystemExit) as e:
        train.main(argv)
    message = str(e.value)
    assert message.startswith("train.py: error:") and "CLIP" in message and "--text-encoder minilm" in message
    assert not (tmp_path / "run").exists() and not (tmp_path / "data").exists()  # it stopped before generating demos


def _field_comments(cls: type) -> dict[str, str]:
    """Independent of the CLI code: the text after '#' on each field's own source line, or else the
    comment lines right above the field (where a long comment sits)."""
    names = {f.name for f in dataclasses.fields(cls)}
    out, above = {}, []
    for line in inspect.getsource(cls).splitlines():
        code = line.strip()
        if code.startswith("#"):
            above.append(code.lstrip("#").strip())
            continue
        name = code.split(":", 1)[0]
        if name in names:
            out[name] = line.split("#", 1)[1].strip() if "#" in line else " ".join(above)
        above = []
    return out


def test_cli_help_lists_every_field_with_its_comment_and_the_quick_defaults(capsys):
    with pytest.raises(SystemExit) as e:
        train.parse_args(["--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    comments = _field_comments(train.TrainConfig)
    names = [f.name for f in dataclasses.fields(train.TrainConfig)]
    assert sorted(comments) == sorted(names) and all(comments.values())  # every field has a comment
    for name in names:
        assert "--" + name.replace("_", "-") in text
        assert " ".join(comments[name].split())[:30] in text, name
    # the defaults shown are the ones the command applies (the quick preset), not the paper's
    quick = train.TrainConfig.preset_config("quick")
    assert f"optimiser steps (paper: 100k) (default: {quick.iterations})" in text and "(default: 100000)" not in text
    assert f"square camera images, pixels (paper: 128) (default: {quick.image_size})" in text
    with pytest.raises(SystemExit):  # another preset's defaults when it is named before --help
        train.parse_args(["--preset", "paper", "--help"])
    assert "optimiser steps (paper: 100k) (default: 100000)" in " ".join(
        capsys.readouterr().out.replace("│", " ").split())


def test_paper_preset_is_the_papers_recipe_and_paper_code_the_authors_optimiser():
    p = train.TrainConfig.preset_config("paper")
    assert (p.image_size, p.camera_list(), p.demos_per_variation, p.n_variations) == \
        (128, ("left_shoulder", "right_shoulder", "wrist"), 100, 0)
    assert (p.batch_size, p.iterations, p.optimizer, p.lr, p.schedule) == (32, 100_000, "adam", 5e-5, "constant")
    c = train.TrainConfig.preset_config("paper_code")
    assert (c.optimizer, c.lr, c.weight_decay) == ("adamw", 1e-3, 5e-4)
    assert train.parse_args([])[0].preset == "quick"  # the command line's default


def test_lr_constant_schedule_decays_linearly_over_its_last_iterations():
    cfg = train.TrainConfig(lr=1.0, warmup=10, iterations=110, schedule="constant", decay=40)
    lrs = [train.lr_at(i, cfg) for i in range(110)]
    assert lrs[9] == 1.0 and lrs[69] == 1.0  # warm-up done; constant until 40 iterations are left
    assert lrs[70] == pytest.approx(1.0) and lrs[90] == pytest.approx(0.5) and lrs[109] == pytest.approx(1 / 40)
    assert all(a >= b for a, b in zip(lrs[70:], lrs[71:]))  # monotone decay
    assert train.PRESETS["quick"]["decay"] == 600


def test_lr_schedule_warms_up_then_decays_to_zero():
    cfg = train.TrainConfig(lr=1.0, warmup=10, iterations=110, schedule="cosine")
    assert train.lr_at(0, cfg) == pytest.approx(0.1) and train.lr_at(9, cfg) == pytest.approx(1.0)
    assert train.lr_at(60, cfg) == pytest.approx(0.5) and train.lr_at(110, cfg) == pytest.approx(0.0)
    assert (train.lr_at(60, train.TrainConfig(lr=1.0, warmup=10, iterations=110, schedule="linear"))
            == pytest.approx(0.5))


# --- resume, finetuning, checkpoints -------------------------------------------------------

def test_resume_continues_exactly_n_plus_n_equals_2n(tmp_path, data_root, run_a):
    run_b = tiny_run(tmp_path / "b", data_root, "--stop-after", "2")
    assert json.loads((run_b / "checkpoint.json").read_text())["iteration"] == 2
    train.main(["--resume", str(run_b), "--eval-episodes", "0"])
    wa, wb = weights(run_a), weights(run_b)
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa), "resumed weights differ from the uninterrupted run"
    sa = torch.load(next(run_a.glob("train_state_*.pt")), weights_only=True)
    sb = torch.load(next(run_b.glob("train_state_*.pt")), weights_only=True)
    assert sa["iteration"] == sb["iteration"] == 4
    assert all(torch.equal(sa["optimizer"]["state"][i]["exp_avg_sq"], sb["optimizer"]["state"][i]["exp_avg_sq"])
               for i in sa["optimizer"]["state"])
    # the metrics of the resumed half equal those of the uninterrupted run
    la = [json.loads(s)["loss"] for s in (run_a / "metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(s)["loss"] for s in (run_b / "metrics.jsonl").read_text().splitlines()]
    assert la == lb


def test_resume_refuses_to_change_the_recipe(run_a):
    with pytest.raises(ValueError, match="lr"):
        train.resume_config(run_a, {"lr": 0.1})
    assert train.resume_config(run_a, {"iterations": 10}).iterations == 10


def test_init_from_starts_from_the_checkpoint_weights(tmp_path, data_root, run_a):
    run = tiny_run(tmp_path / "ft", data_root, "--init-from", str(run_a), "--iterations", "1", "--lr", "0")
    wa, wf = weights(run_a), weights(run)
    assert all(torch.equal(wa[k], wf[k]) for k in wa)
    assert json.loads((run / "config.json").read_text())["init_from"] == str(run_a)


def test_checkpoint_round_trip_weights_optimiser_and_rng(tmp_path):
    cfg = hive.ModelConfig(image_size=16, dim=8, heads=2, text_dim=4, n_tasks=2, max_steps=3)
    net = hive.Hiveformer(cfg)
    opt = torch.optim.AdamW(net.parameters())
    batch = hive.dummy_batch(cfg, 2, 2, n_tokens=3)
    hive.compute_loss(net(batch), batch, cfg)[0].backward()
    opt.step()
    rng = train.rng_state()
    expected_draw = torch.rand(3)
    config = {"model": cfg.to_dict()}
    train.save_checkpoint(tmp_path, net, opt, 7, [rng], config)
    loaded_config, w, state = hive.load_checkpoint(tmp_path, with_train_state=True)
    assert loaded_config == json.loads(json.dumps(config))
    assert all(torch.equal(w[k], v) for k, v in net.state_dict().items())
    opt2 = torch.optim.AdamW(hive.Hiveformer(cfg).parameters())
    opt2.load_state_dict(state["optimizer"])
    assert state["iteration"] == 7
    assert all(torch.equal(opt2.state_dict()["state"][i]["exp_avg"], opt.state_dict()["state"][i]["exp_avg"])
               for i in opt.state_dict()["state"])
    train.set_rng_state(state["rng"][0])
    assert torch.equal(torch.rand(3), expected_draw)
    net2, _ = hive.load_run(tmp_path)
    assert all(torch.equal(a, b) for a, b in zip(net2.state_dict().values(), net.state_dict().values()))


def test_truncated_or_corrupted_checkpoint_files_name_the_file(tmp_path, run_a):
    import shutil
    run = tmp_path / "copy"
    shutil.copytree(run_a, run)
    wfile = run / json.loads((run / "checkpoint.json").read_text())["weights"]["file"]
    data = wfile.read_bytes()
    wfile.write_bytes(data[: len(data) // 2])
    with pytest.raises(hive.CheckpointError, match=f"{wfile.name} is truncated"):
        hive.load_run(run)
    wfile.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(hive.CheckpointError, match=f"{wfile.name} is corrupted"):
        hive.load_run(run)
    wfile.write_bytes(data)
    text = (run / "config.json").read_text()
    (run / "config.json").write_text(text[: len(text) // 2])
    with pytest.raises(hive.CheckpointError, match="config.json is not valid JSON"):
        hive.load_run(run)


def test_config_that_does_not_match_the_weights_says_which_tensors(tmp_path, run_a):
    import shutil
    run = tmp_path / "copy"
    shutil.copytree(run_a, run)
    config = json.loads((run / "config.json").read_text())
    config["model"]["dim"] = 32  # the weights were trained with dim=16
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(hive.CheckpointError,
                       match=r"instr_proj\.weight: config gives shape \(32, \d+\), weights have \(16,"):
        hive.load_run(run)


# --- data order and augmentation -----------------------------------------------------------

def test_episode_order_is_a_function_of_the_iteration_and_ddp_shards_partition_each_batch():
    full = train.EpisodeOrder(10, 4, seed=3)
    assert train.EpisodeOrder(10, 4, seed=3, start=5).batch(5) == full.batch(5)
    stream = [idx for it in range(5) for (_, _, idx) in full.batch(it)]  # 20 = two epochs
    assert sorted(stream[:10]) == list(range(10)) and sorted(stream[10:]) == list(range(10))
    assert stream[:10] != stream[10:]  # a fresh permutation per epoch
    for it in range(3):
        shards = [train.EpisodeOrder(10, 4, 3, rank=r, world=2).batch(it) for r in range(2)]
        assert sorted(shards[0] + shards[1]) == sorted(full.batch(it))
        assert not set(shards[0]) & set(shards[1])
    with pytest.raises(ValueError, match="not divisible"):
        train.EpisodeOrder(10, 3, 0, world=2)


def synthetic_camera(H: int = 32):
    """A camera at the origin looking along +z at a slanted plane: pcd (1,1,1,3,H,W), intrinsics."""
    f, c = 30.0, (H - 1) / 2
    K = torch.tensor([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(H, dtype=torch.float32), indexing="ij")
    z = 1.0 + 0.3 * u / H
    pts = torch.stack([(u - c) / f * z, (v - c) / f * z, z])  # (3,H,W)
    return pts.view(1, 1, 1, 3, H, H), K.view(1, 1, 1, 3, 3), torch.eye(4).view(1, 1, 1, 4, 4)


@pytest.mark.parametrize("scale,x0,y0", [(1.25, 5, 2), (1.0, 0, 0), (0.8, -4, -2), (0.75, -8, 0)])
def test_scale_crop_keeps_point_cloud_intrinsics_and_rgb_aligned(scale, x0, y0):
    pcd, K, E = synthetic_camera()
    H = pcd.shape[-1]
    rgb = torch.zeros(1, 1, 1, 3, H, H)  # 0 = the padding value
    a, b = 17, 12  # a bright pixel at column a, row b, and the gripper at that pixel's 3D point
    rgb[..., b, a] = 1.0
    s, ox, oy = torch.tensor([scale]), torch.tensor([x0]), torch.tensor([y0])
    rgb2, pcd2, K2 = train.scale_crop(rgb, pcd, K, s, ox, oy)
    # every resampled 3D point projects, with the new intrinsics, onto the pixel that holds it
    pts = pcd2[0, 0, 0].reshape(3, -1)  # (3, H*W)
    valid = pts[2] > 0  # zero padding outside the scaled image
    uvw = K2[0, 0, 0] @ pts[:, valid]
    cols = torch.arange(H).repeat(H)[valid].float()
    rows = torch.arange(H).repeat_interleave(H)[valid].float()
    assert valid.sum() > 0.5 * H * H * min(1, scale) ** 2
    assert (uvw[0] / uvw[2] - cols).abs().max() <= 0.5 * scale + 1e-3  # nearest-neighbour resampling error
    assert (uvw[1] / uvw[2] - rows).abs().max() <= 0.5 * scale + 1e-3
    # the gripper map from the new intrinsics marks the pixel where the bright RGB pixel went
    gmap = hive.gripper_map(pcd[0, 0, 0, :, b, a], K2[0, 0], E[0, 0], H, H)  # (K=1,1,H,W)
    (r, c), = (gmap[0, 0] > 0).nonzero().tolist()
    expect = (scale * (a + 0.5) - 0.5 - x0, scale * (b + 0.5) - 0.5 - y0)
    assert abs(c - expect[0]) <= 0.5 + 1e-4 and abs(r - expect[1]) <= 0.5 + 1e-4
    bright = rgb2[0, 0, 0, 0]
    rr, cc = divmod(int(bright.argmax()), H)
    assert abs(rr - r) <= 1 and abs(cc - c) <= 1


def test_colour_jitter_identity_and_full_desaturation():
    rgb = torch.rand(2, 1, 1, 3, 4, 4) * 2 - 1
    one = torch.ones(2)
    assert torch.allclose(train.color_jitter(rgb, one, one, one), rgb, atol=1e-6)
    gray = train.color_jitter(rgb, one, one, torch.zeros(2))
    assert torch.allclose(gray[:, :, :, 0], gray[:, :, :, 1], atol=1e-6)


def test_one_set_of_augmentation_parameters_per_episode_shared_by_steps_and_cameras():
    cfg = train.TrainConfig()
    d1 = train.draw_augmentation(train.sample_rng(0, 5, 1, 1), cfg, 64, 64)
    assert d1 == train.draw_augmentation(train.sample_rng(0, 5, 1, 1), cfg, 64, 64)  # a function of (seed, it, slot)
    assert d1 != train.draw_augmentation(train.sample_rng(0, 5, 2, 1), cfg, 64, 64)
    assert cfg.scale_min <= d1["scale"] <= cfg.scale_max
    pcd, K, _ = synthetic_camera(16)
    pcd = pcd.expand(1, 3, 2, 3, 16, 16)  # T=3 steps, K=2 cameras: all warped by the same map
    _, out, _ = train.scale_crop(pcd.clone(), pcd.clone(), K.expand(1, 3, 2, 3, 3), torch.tensor([1.2]),
                                 torch.tensor([2]), torch.tensor([1]))
    assert all(torch.equal(out[0, t, k], out[0, 0, 0]) for t in range(3) for k in range(2))


# --- DDP ---------------------------------------------------------------------------------

def test_ddp_two_gloo_processes_equal_one_process_with_the_same_global_batch(tmp_path, data_root):
    """torchrun --nproc_per_node=2 on CPU (gloo): each rank trains on half of every global batch;
    without dropout and masking the averaged gradients equal the one-process run's."""
    common = [*TINY, "--data-root", str(data_root), "--eval-episodes", "0", "--iterations", "2",
              "--model-args", "dim=16,heads=2,dropout=0,mask_obs_prob=0"]
    single = train.main([*common, "--out", str(tmp_path / "single")])
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           str(REPO / "train.py"), *common, "--out", str(tmp_path / "ddp")],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 process(es)" in proc.stdout
    # Same function (biases in front of a softmax have a zero true gradient, so Adam turns their float
    # noise into +-lr steps that differ between runs and change nothing): compare the outputs.
    (m1, _), (m2, _) = hive.load_run(single), hive.load_run(tmp_path / "ddp")
    batch = hive.dummy_batch(m1.cfg, 2, 2, n_tokens=5)
    with torch.no_grad():
        o1, o2 = m1(batch), m2(batch)
    for key in ("position", "rotation", "gripper", "heatmap"):
        assert torch.allclose(o1[key], o2[key], atol=1e-4), key
    w0 = weights(tmp_path / "ddp")
    assert max((w0[k] - v).abs().max().item() for k, v in weights(single).items()) < 1e-2


@pytest.mark.parametrize("preset", ["no_instruction", "no_type_embeddings"])
def test_ddp_two_gloo_processes_train_the_presets_that_once_left_parameters_unused(tmp_path, data_root, preset):
    """DDP fails on parameters without a gradient ("Expected to have finished reduction..."); these
    presets once built the instruction projection / type table without using it."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           str(REPO / "train.py"), *TINY, "--data-root", str(data_root), "--eval-episodes", "0",
                           "--iterations", "3", "--model", preset, "--out", str(tmp_path / preset)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 process(es)" in proc.stdout and (tmp_path / preset / "checkpoint.json").exists()


def test_paper_preset_builds_the_papers_network_and_paper_code_the_authors():
    """--preset paper: E_T on every token (Eq. 1 and 3), patch features masked (Sec. 4.4), two 3x3 stem
    convolutions (appendix A), no option the paper does not have, no gradient clipping; where the paper
    is silent, the authors' choice (GroupNorm(1)). --preset paper_code: the authors' network."""
    class Enc:
        name, dim = "clip", 512
    built = {}
    for preset in ("paper", "paper_code", "quick"):
        cfg = train.TrainConfig.preset_config(preset)
        built[preset] = train.model_config_for(cfg, ["push_buttons"], Enc, hive.CAMERAS, 128)
        assert cfg.grad_clip == (5.0 if preset == "quick" else 0.0), preset
    paper, code, quick = built["paper"], built["paper_code"], built["quick"]
    assert (paper.type_embed_at, paper.mask_obs, paper.stem, paper.norm_groups) == (
        "tokens", "feature", "3x3+3x3", 1)
    assert (paper.loss_heatmap, paper.grounding_logits, paper.instr_position_embed, paper.heatmap_near,
            paper.rotation_symmetry) == (0.0, False, False, 0.0, 1)
    assert paper == hive.ModelConfig(image_size=128, text_encoder="clip", text_dim=512, n_tasks=1,
                                     max_steps=paper.max_steps)
    assert (code.type_embed_at, code.mask_obs, code.stem, code.norm_groups, code.instr_position_embed) == (
        "context", "step", "3x3+1x1", 1, True)
    assert (quick.type_embed_at, quick.mask_obs, quick.stem, quick.norm_groups) == (
        "context_norm", "patch", "3x3+1x1", 4)
    # the two stem convolutions of appendix A are 3x3; the authors' second is 1x1
    assert hive.Hiveformer(paper).encoder.stem[1][0].kernel_size == (3, 3)
    assert hive.Hiveformer(code).encoder.stem[1][0].kernel_size == (1, 1)


def test_every_model_preset_trains_with_the_quick_recipe_options():
    """The quick recipe's model options apply on top of any --model row (its ablations)."""
    options = train.parse_overrides(train.PRESETS["quick"]["recipe_model_args"], hive.ModelConfig)
    assert options == {"loss_heatmap": 0.02, "grounding_logits": True, "instr_position_embed": True,
                       "type_embed_at": "context_norm", "mask_obs": "patch", "stem": "3x3+1x1", "norm_groups": 4}
    for name in ("hiveformer", "R1", "R4", "R6", "no_history", "no_instruction", "instr_avg", "one_view"):
        torch.manual_seed(0)
        cfg = hive.ModelConfig.preset(name, image_size=32, n_tasks=1, max_steps=8, **options)
        net = hive.Hiveformer(cfg).train()
        b = hive.dummy_batch(cfg, 2, 2)
        b["task_id"].zero_()
        loss, metrics = hive.compute_loss(net(b), b, cfg)
        loss.backward()
        assert np.isfinite(metrics["loss"]) and metrics["heatmap_ce"] > 0, name
        assert net.heads.ground_tok.weight.grad.abs().sum() > 0, name
