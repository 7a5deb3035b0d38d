"""evaluate.py: Wilson intervals, episode seeds, instruction files, the policy, the CLI's modes.

Budget: about 120 s on 2 CPU cores (one tiny checkpoint, a handful of rollouts).
"""
import itertools
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import demos
import evaluate
import model as hive
import sim
import train

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A tiny push_buttons checkpoint (2 iterations) trained on variations 0 and 1."""
    tmp = tmp_path_factory.mktemp("ckpt")
    return train.main(["--preset", "tiny", "--task", "push_buttons", "--variations", "0,1", "--iterations", "2",
                       "--data-root", str(tmp / "data"), "--out", str(tmp / "run"), "--eval-episodes", "0"])


# --- statistics ----------------------------------------------------------------------------

@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (5, 10), (10, 10), (1, 1), (47, 50), (80, 100), (0, 500)])
def test_wilson_interval_equals_the_roots_of_the_score_test_quadratic(k, n):
    """The Wilson interval is {p : (k/n - p)^2 <= z^2 p (1 - p) / n}: solve that quadratic."""
    z, ph = evaluate.Z95, k / n
    roots = np.sort(np.roots([1 + z * z / n, -(2 * ph + z * z / n), ph * ph]).real)
    assert evaluate.wilson_interval(k, n) == pytest.approx(tuple(np.clip(roots, 0, 1)), abs=1e-9)


def test_wilson_interval_published_values():
    # Newcombe (1998), Table I: 0/10 -> (0, 0.2775); 5/10 -> (0.2366, 0.7634)
    assert evaluate.wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert evaluate.wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert evaluate.wilson_interval(0, 0) == (0.0, 1.0)


@pytest.mark.parametrize("b,c", [(0, 0), (1, 7), (7, 1), (3, 3), (0, 5), (6, 2), (4, 9)])
def test_exact_mcnemar_p_is_the_two_sided_binomial_tail_enumerated_over_every_outcome(b, c):
    """Under H0 each of the b + c discordant pairs is 'a only' or 'b only' with probability 1/2: enumerate
    all 2^(b+c) outcomes and count those at least as far from (b+c)/2 as the observed b."""
    n = b + c
    counts = [sum(s) for s in itertools.product((0, 1), repeat=n)]
    extreme = sum(abs(k - n / 2) >= abs(b - n / 2) for k in counts)
    assert evaluate.mcnemar_exact(b, c) == pytest.approx(extreme / 2 ** n, abs=1e-15)


def test_exact_mcnemar_p_by_hand():
    # b = 1, c = 7 (Bentur et al. 2009, the example of Fagerland, Lydersen & Laake 2013, BMC Med Res
    # Methodol 13:91: exact conditional p = 0.070): 2 (C(8,0) + C(8,1)) / 2^8 = 18 / 256
    assert evaluate.mcnemar_exact(1, 7) == 18 / 256
    assert evaluate.mcnemar_exact(0, 0) == 1.0 and evaluate.mcnemar_exact(4, 4) == 1.0


def _wilson_by_bisection(k, n, z=evaluate.Z95):
    """The Wilson limits as the two p where the score statistic |k/n - p| / sqrt(p (1 - p) / n) equals z."""
    def root(lo, hi, outside_at_lo):
        for _ in range(200):
            mid = (lo + hi) / 2
            outside = abs(k / n - mid) > z * math.sqrt(mid * (1 - mid) / n)
            lo, hi = (mid, hi) if outside == outside_at_lo else (lo, mid)
        return (lo + hi) / 2
    return (0.0 if k == 0 else root(0.0, k / n, True)), (1.0 if k == n else root(k / n, 1.0, False))


def test_paired_difference_interval_is_newcombes_method_10():
    # published: Cavo et al. (2012), 59 / 6 / 16 / 80 -> -0.0621 (-0.1186 to -0.0046), Newcombe's
    # square-and-add interval in Fagerland, Lydersen & Laake (2017, ch. 8; R package contingencytables)
    d, lo, hi = evaluate.paired_difference_interval(59, 6, 16, 80)
    assert (d, lo, hi) == pytest.approx((-0.0621, -0.1186, -0.0046), abs=5e-5)
    # recomputed from the episodes' 0/1 outcomes: Wilson limits by bisection on the score statistic,
    # phi as the Pearson correlation of the two outcome vectors, its numerator shrunk by n / 2 when positive
    for both, only_a, only_b, neither in [(59, 6, 16, 80), (1, 1, 7, 12), (40, 3, 9, 48), (3, 10, 2, 5), (10, 0, 0, 0)]:
        x_a = np.array([1] * both + [1] * only_a + [0] * only_b + [0] * neither, float)
        x_b = np.array([1] * both + [0] * only_a + [1] * only_b + [0] * neither, float)
        n = len(x_a)
        (l_a, u_a), (l_b, u_b) = _wilson_by_bisection(int(x_a.sum()), n), _wilson_by_bisection(int(x_b.sum()), n)
        p_a, p_b = x_a.mean(), x_b.mean()
        spread = x_a.std() * x_b.std()
        r = 0.0 if spread == 0 else float(np.mean((x_a - p_a) * (x_b - p_b)) / spread)
        shrink = 0.5 / (n * spread) if spread else 0.0  # (n / 2) / sqrt(margins) in the correlation's units
        phi = max(r - shrink, 0.0) if r > 0 else r
        want_lo = p_a - p_b - math.sqrt((p_a - l_a) ** 2 + (u_b - p_b) ** 2 - 2 * phi * (p_a - l_a) * (u_b - p_b))
        want_hi = p_a - p_b + math.sqrt((u_a - p_a) ** 2 + (p_b - l_b) ** 2 - 2 * phi * (u_a - p_a) * (p_b - l_b))
        got = evaluate.paired_difference_interval(both, only_a, only_b, neither)
        assert got == pytest.approx((p_a - p_b, max(-1, want_lo), min(1, want_hi)), abs=1e-9), (both, only_a)


def test_unpaired_difference_interval_reproduces_newcombe_1998_table_ii():
    # Newcombe (1998a), Statist. Med. 17:873, Table II, method 10 (hybrid score)
    published = {(56, 70, 48, 80): (0.0524, 0.3339), (9, 10, 3, 10): (0.1705, 0.8090),
                 (5, 56, 0, 29): (-0.0381, 0.1926), (0, 10, 0, 20): (-0.1611, 0.2775), (10, 10, 0, 20): (0.6791, 1.0)}
    for (k_a, n_a, k_b, n_b), limits in published.items():
        d, lo, hi = evaluate.difference_interval(k_a, n_a, k_b, n_b)
        assert d == pytest.approx(k_a / n_a - k_b / n_b) and (lo, hi) == pytest.approx(limits, abs=5e-5)


def test_fisher_exact_two_sided_p_published_and_by_enumeration():
    # Fisher's tea-tasting table [[3, 1], [1, 3]]: 34 / 70; the dieting example of Wikipedia's "Fisher's
    # exact test", [[1, 9], [11, 3]]: 0.002759
    assert evaluate.fisher_exact(3, 4, 1, 4) == pytest.approx(34 / 70, abs=1e-12)
    assert evaluate.fisher_exact(1, 10, 11, 14) == pytest.approx(0.002759, abs=5e-7)
    # every table with the margins of 4 / 9 against 7 / 8, weighted by its hypergeometric probability
    k_a, n_a, k_b, n_b = 4, 9, 7, 8
    probs = {x: math.comb(n_a, x) * math.comb(n_b, k_a + k_b - x) / math.comb(n_a + n_b, k_a + k_b)
             for x in range(0, n_a + 1) if 0 <= k_a + k_b - x <= n_b}
    want = sum(p for p in probs.values() if p <= probs[k_a] * (1 + 1e-7))
    assert evaluate.fisher_exact(k_a, n_a, k_b, n_b) == pytest.approx(want, abs=1e-12)


def test_holm_adjusted_p_worked_example_and_the_step_down_rule():
    # by hand: sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04 -> running max
    assert evaluate.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert evaluate.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0]) and evaluate.holm([]) == []
    # Holm (1979)'s procedure: reject the smallest p while p_(i) <= alpha / (m - i + 1), stop at the first failure
    rng = np.random.default_rng(0)
    for _ in range(200):
        p = list(rng.uniform(0, 0.2, size=int(rng.integers(1, 8))))
        for alpha in (0.01, 0.05, 0.1):
            rejected = set()
            for i, j in enumerate(sorted(range(len(p)), key=lambda j: p[j])):
                if p[j] > alpha / (len(p) - i):
                    break
                rejected.add(j)
            assert {j for j, q in enumerate(evaluate.holm(p)) if q <= alpha} == rejected


def test_stats_counts_failures_by_reason_and_mean_std_over_seeds():
    eps = [{"task": "t", "success": s, "failure": f, "variation": 0, "seed_group": g, "seconds": 1.0, "steps": 2}
           for s, f, g in [(True, None, 0), (False, "wrong_button", 0), (True, None, 1), (True, None, 1),
                           (False, "max_steps", 0), (False, "wrong_button", 1)]]
    st = evaluate.stats(eps)
    assert (st["n_episodes"], st["successes"]) == (6, 3)
    assert st["failures"] == {"max_steps": 1, "wrong_button": 2}
    assert st["per_seed"] == pytest.approx([1 / 3, 2 / 3])
    assert (st["mean"], st["std"]) == pytest.approx((0.5, 1 / 6))
    assert st["episodes_per_minute"] == pytest.approx(60.0)


def test_category_table_for_task_sets():
    eps = [{"task": t, "seed": 0, "success": s, "failure": None if s else "x", "variation": 0, "seed_group": 0,
            "seconds": 1.0, "steps": 1} for t, s in [("push_buttons", True), ("push_buttons", False),
                                                     ("reach_target", True), ("push_button", False)]]
    split = evaluate.summarise(eps, ["push_buttons", "reach_target", "push_button"])
    by_cat = {}
    for t in ("push_buttons", "reach_target", "push_button"):
        by_cat.setdefault(sim.TASKS[t].category, []).append(split["tasks"][t]["success_rate"])
    assert {c: v["success_rate"] for c, v in split["categories"].items()} == \
        pytest.approx({c: float(np.mean(v)) for c, v in by_cat.items()})
    table = evaluate.markdown_table({"splits": {"seen": split}})
    assert "Per category" in table and "| seen | all | 4 | 50.0 |" in table


# --- episodes ------------------------------------------------------------------------------

def test_evaluation_seeds_are_disjoint_from_every_demo_seed():
    assert max(evaluate.eval_seed(999, evaluate.EVAL_SEED_STRIDE - 1), evaluate.eval_seed(0, 0)) < demos.DEMO_SEEDS[0]
    assert not any(demos.is_demo_seed(evaluate.eval_seed(s, i)) for s in (0, 1, 999) for i in (0, 1, 999_999))
    assert evaluate.eval_seed(1, 0) > evaluate.eval_seed(0, 999_999)  # seeds of different --seed never overlap
    with pytest.raises(ValueError):
        evaluate.eval_seed(1000, 0)


def test_validation_test_and_demo_seeds_are_three_disjoint_ranges():
    test = {evaluate.eval_seed(s, i, "seen") for s in (0, 999) for i in (0, evaluate.EVAL_SEED_STRIDE - 1)}
    val = {evaluate.eval_seed(s, i, "validation") for s in (0, 999) for i in (0, evaluate.EVAL_SEED_STRIDE - 1)}
    assert all(0 <= s < 10**9 for s in test) and all(2 * 10**9 <= s < 3 * 10**9 for s in val)
    assert not any(demos.is_demo_seed(s) for s in test | val) and not test & val
    assert evaluate.eval_seed(0, 5, "unseen") == evaluate.eval_seed(0, 5, "seen") == 5  # the test episodes as before
    assert evaluate.eval_seed(3, 5, "validation") == 2_000_000_000 + 3_000_000 + 5


def test_a_curve_on_test_seeds_or_unseen_variations_is_refused():
    config = {"variations": {"push_buttons": [0, 5, 12]}, "trained_tasks": ["push_buttons"]}
    val = evaluate.plan_episodes(config, "push_buttons", "validation", 6, seed=0, kind="synthetic")
    evaluate.check_validation_plan(config, val)  # the split "validation" passes its own guard
    assert sorted(p["variation"] for p in val) == [0, 0, 5, 5, 12, 12]
    assert all(evaluate.is_validation_seed(p["seed"]) for p in val)
    seen = evaluate.plan_episodes(config, "push_buttons", "seen", 6, seed=0, kind="synthetic")
    assert {p["seed"] for p in seen}.isdisjoint(p["seed"] for p in val)
    with pytest.raises(AssertionError, match="validation seeds"):  # test episodes of the training variations
        evaluate.check_validation_plan(config, seen)
    unseen = [{**p, "variation": 7} for p in val]  # validation seeds but a variation not trained on
    with pytest.raises(AssertionError, match="training variations"):
        evaluate.check_validation_plan(config, unseen)


def test_plan_covers_the_split_and_draws_instructions_of_the_variation():
    config = {"variations": {"push_buttons": [0, 5, 12]}}
    plan = evaluate.plan_episodes(config, "push_buttons", "seen", 6, seed=0, kind="synthetic")
    assert sorted(p["variation"] for p in plan) == [0, 0, 5, 5, 12, 12]
    for p in plan:
        assert p["instruction"] in sim.instructions("push_buttons", sim.variation_spec("push_buttons", p["variation"]))
    unseen = evaluate.plan_episodes(config, "push_buttons", "unseen", 4, seed=0, kind="corrupted")
    test_ids = set(sim.variation_ids("push_buttons", "test"))
    assert all(p["variation"] in test_ids for p in unseen)
    assert all(p["instruction"] in sim.instructions("push_buttons", p["variation"], kind="corrupted") for p in unseen)


@pytest.mark.parametrize("task,least", [("push_buttons", 40), ("tower", 30)])
def test_held_out_instruction_files_parse_and_name_only_unseen_variations(task, least):
    rows = evaluate.read_instruction_file(REPO / f"docs/instructions_heldout_{task}.jsonl", [task])
    test_ids = set(sim.variation_ids(task, "test"))
    assert len(rows) >= least and all(r["task"] == task and r["variation_id"] in test_ids for r in rows)
    assert len({r["instruction"] for r in rows}) == len(rows)  # no instruction twice


@pytest.mark.parametrize("line,message", [
    ('{"task": "push_buttons", "variation": {"buttons": ["red"]}, "instruction": "push red"',
     r"bad\.jsonl:2: not valid JSON"),
    ('{"task": "push_buttons", "instruction": "push red"}', r"bad\.jsonl:2: missing key\(s\) \['variation'\]"),
    ('{"task": "push_butons", "variation": {"buttons": ["red"]}, "instruction": "x"}',
     r"bad\.jsonl:2: unknown task 'push_butons'"),
    ('{"task": "push_buttons", "variation": {"buttons": ["reddish"]}, "instruction": "x"}',
     r"bad\.jsonl:2: .*'reddish'"),
    ('{"task": "tower", "variation": {"blocks": ["red"]}, "instruction": "x"}',
     r"bad\.jsonl:2: task 'tower' is not one"),
    ('["push_buttons"]', r"bad\.jsonl:2: expected a JSON object"),
])
def test_instruction_file_errors_name_the_line_and_the_bad_value(tmp_path, line, message):
    path = tmp_path / "bad.jsonl"
    path.write_text('{"task": "push_buttons", "variation": {"buttons": ["red"]}, "instruction": "push red"}\n'
                    + line + "\n")
    with pytest.raises(ValueError, match=message):
        evaluate.read_instruction_file(path, ["push_buttons"])


# --- the policy ----------------------------------------------------------------------------

def test_policy_incremental_rollout_equals_the_training_forward_on_a_demo(ckpt):
    """load_policy + act() step by step (what evaluation and robot.py run) gives the outputs of
    the full training forward on the same episode: same preprocessing, same history."""
    config = json.loads((ckpt / "config.json").read_text())
    policy = evaluate.load_policy(ckpt, "cpu")
    ep = demos.load_episode(next(Path(config["data"]).glob("push_buttons/1/episode_*.npz")))
    policy.reset(ep["instructions"][0])
    actions, heat = [], []
    for t in range(len(ep["action"])):
        obs = {k: ep[k][t] for k in ("rgb", "pcd", "gripper_pose", "intrinsics", "extrinsics")}
        actions.append(policy.act(obs))
        heat.append(policy.last_heatmap)
    raw = {k: torch.as_tensor(np.asarray(ep[k]))[None] for k in train.TrainEpisodes.KEYS if k != "step_mask"}
    raw.update(step_mask=torch.ones(1, len(ep["action"]), dtype=torch.bool), task_id=torch.zeros(1, dtype=torch.long),
               instruction=[ep["instructions"][0]], iteration=torch.zeros(1), slot=torch.zeros(1))
    bank = train.InstructionBank(policy.text_encoder, torch.device("cpu"))
    batch = train.training_batch(raw, bank, train.TrainConfig(), torch.device("cpu"), augment=False)
    with torch.no_grad():
        out = policy.model.eval()(batch)
    actions = np.stack(actions)
    assert np.allclose(actions[:, :3], out["position"][0].numpy(), atol=1e-5)
    assert np.allclose(actions[:, 3:7], out["rotation"][0].numpy(), atol=1e-5)
    assert np.array_equal(actions[:, 7], (out["gripper"][0] > 0.5).float().numpy())
    assert np.allclose(np.stack(heat), out["heatmap"][0].numpy(), atol=1e-6)


def test_training_batch_and_rollout_preprocess_a_demo_observation_to_identical_tensors(ckpt):
    """train.training_batch (augmentation off) and the rollout path (HiveformerPolicy.act ->
    model.prepare_observations on one observation dict) give bit-identical model inputs for
    every step of a demonstration, through the episode loader the training uses."""
    config = json.loads((ckpt / "config.json").read_text())
    path = next(Path(config["data"]).glob("push_buttons/1/episode_*.npz"))
    ep = demos.load_episode(path)
    T = len(ep["action"])
    raw = {k: torch.as_tensor(np.asarray(ep[k]))[None] for k in train.TrainEpisodes.KEYS if k != "step_mask"}
    raw.update(step_mask=torch.ones(1, T, dtype=torch.bool), task_id=torch.zeros(1, dtype=torch.long),
               instruction=[ep["instructions"][0]], iteration=torch.zeros(1), slot=torch.zeros(1))
    bank = train.InstructionBank(hive.TextEncoder("onehot", vocabulary={ep["instructions"][0]: 0}), torch.device("cpu"))
    batch = train.training_batch(raw, bank, train.TrainConfig(), torch.device("cpu"), augment=False)
    for t in range(T):
        obs = {k: ep[k][t] for k in ("rgb", "pcd", "gripper_pose", "intrinsics", "extrinsics")}  # as sim.Env gives it
        x = hive.prepare_observations(obs["rgb"], obs["pcd"], obs["gripper_pose"], obs["intrinsics"], obs["extrinsics"])
        for key in ("rgb", "pcd", "gripper_map"):
            assert batch[key][0, t].dtype == x[key].dtype == torch.float32, key
            assert torch.equal(batch[key][0, t], x[key]), (key, t)
        # the rgb is the stored uint8 image mapped to [-1, 1] (independent of both paths)
        expected = torch.from_numpy(np.moveaxis(ep["rgb"][t].astype(np.float64) / 127.5 - 1.0, -1, -3))
        assert torch.allclose(batch["rgb"][0, t].double(), expected, atol=1e-6)
    assert batch["gripper_map"].sum() > 0  # the gripper is seen: the compared maps are not all zeros


def test_policy_rejects_observations_from_other_cameras(ckpt):
    policy = evaluate.load_policy(ckpt, "cpu")
    policy.reset("push the red button")
    obs = {"rgb": np.zeros((3, 32, 32, 3), np.uint8)}  # three cameras; the checkpoint has two
    with pytest.raises(ValueError, match=r"cameras \['left_shoulder', 'right_shoulder'\]"):
        policy.act(obs)


# --- the CLI's modes ----------------------------------------------------------------------

def test_instruction_file_mode_reports_every_instruction_with_its_line(ckpt, tmp_path):
    path = tmp_path / "human.jsonl"
    path.write_text("# human-written instructions\n"
                    '{"task": "push_buttons", "variation": {"buttons": ["'
                    + sim.variation_spec("push_buttons", 1)["buttons"][0]
                    + '"]}, "instruction": "tap the button"}\n\n'
                    '{"task": "push_buttons", "variation": {"buttons": ["maroon", "azure"]}, '
                    '"instruction": "press the dark red one and then the light blue one"}\n')
    res = evaluate.main(["--checkpoint", str(ckpt), "--instructions", str(path), "--episodes-per-instruction", "1",
                         "--out", str(tmp_path / "r.json"), "--no-progress"])
    rows = res["splits"]["instructions"]["instructions"]
    assert [(r["line"], r["seen"], r["n_episodes"]) for r in rows] == [(2, True, 1), (4, False, 1)]
    assert res["splits"]["instructions"]["overall"]["n_episodes"] == 2
    # one record per episode, its instruction named by its line in the file (not its text)
    eps = res["splits"]["instructions"]["episodes"]
    assert [(e["line"], e["seed"]) for e in eps] == [(2, 0), (4, 1)] and all("instruction" not in e for e in eps)


def test_mean_and_std_over_seeds(ckpt, tmp_path):
    res = evaluate.main(["--checkpoint", str(ckpt), "--episodes", "1", "--seeds", "0,1",
                         "--out", str(tmp_path / "r.json"), "--no-progress"])
    st = res["splits"]["seen"]["tasks"]["push_buttons"]
    assert st["n_episodes"] == 2 and len(st["per_seed"]) == 2
    assert st["mean"] == pytest.approx(np.mean(st["per_seed"])) and res["seeds"] == [0, 1]
    assert set(st) >= {"n_episodes", "successes", "success_rate", "ci95", "failures", "seconds"}
    eps = res["splits"]["seen"]["episodes"]  # in plan order: seed group 0, then 1
    assert [e["seed"] for e in eps] == [evaluate.eval_seed(0, 0), evaluate.eval_seed(1, 0)]
    assert sum(e["success"] for e in eps) == st["successes"]
    assert json.loads((tmp_path / "r.json").read_text())["splits"]["seen"]["episodes"] == eps


def test_summarise_writes_one_compact_record_per_episode_in_plan_order(tmp_path):
    plan = [("push_buttons", 0, 3, True), ("reach_target", 0, 0, False), ("push_buttons", 1, 5, False),
            ("reach_target", 1, 0, True)]  # the tasks interleaved, as a plan over several seed groups is
    results = [{"task": t, "seed": s, "variation": v, "instruction": "push the red button", "seed_group": 0,
                "success": ok, "failure": None if ok else "max_steps", "steps": 4, "seconds": 0.5}
               for t, s, v, ok in plan]
    split = evaluate.summarise(results, ["push_buttons", "reach_target"])
    assert split["episodes"] == [{"task": t, "seed": s, "variation": v, "success": ok,
                                  "failure": None if ok else "max_steps", "steps": 4} for t, s, v, ok in plan]
    path = tmp_path / "results.json"
    evaluate.write_results(path, {"checkpoint": "x", "splits": {"seen": split}})
    text = path.read_text()
    assert json.loads(text) == {"checkpoint": "x", "splits": {"seen": split}}
    record_lines = [line for line in text.splitlines() if '"seed": ' in line]
    assert len(record_lines) == len(plan) and all(line.strip().startswith('{"task"') for line in record_lines)


def test_heatmap_overlay_shows_a_one_pixel_peak_on_its_3x3_neighbourhood_only():
    rgb = np.full((9, 9, 3), 100, np.uint8)
    heat = np.zeros((9, 9))
    heat[4, 4] = 1.0
    heat[0, 0] = 0.01  # 1% of the peak: alpha sqrt(0.01) * 0.8 = 0.08, still visible
    out = evaluate.heatmap_overlay(rgb, heat, vmax=1.0).astype(int)
    red = out[..., 0] - out[..., 1]  # > 0 where red was blended in
    assert (np.abs(red[3:6, 3:6] - 0.8 * 255) <= 1).all()  # alpha 0.8 on the dilated peak: (255 - 0) * 0.8 + 0
    assert red[0, 0] > 0 and red[1, 1] > 0 and red[2, 2] == 0 and red[8, 8] == 0
    assert (evaluate.heatmap_overlay(rgb, None, 1.0) == rgb).all()


def test_learning_curve_table_from_metrics_jsonl(tmp_path, capsys):
    lines = [{"iteration": 480, "loss": 0.5, "position_error_m": 0.05, "wall_seconds": 200.0},
             {"iteration": 500, "loss": 0.4, "position_error_m": 0.04, "wall_seconds": 210.0},
             {"iteration": 500, "wall_seconds": 240.0, "eval": {
                 "seen": {"success_rate": 0.5, "n_episodes": 20, "ci95": list(evaluate.wilson_interval(10, 20))},
                 "unseen": {"success_rate": 0.25, "n_episodes": 20, "ci95": list(evaluate.wilson_interval(5, 20))}}}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    evaluate.main(["--curve", str(tmp_path)])
    row = capsys.readouterr().out.strip().splitlines()[-1]
    lo, hi = evaluate.wilson_interval(10, 20)
    assert row.startswith("| 500 | 4.0 min | 40.0 mm | 0.4000 | 50.0 (")
    assert f"50.0 ({100 * lo:.1f}-{100 * hi:.1f}, 20)" in row and "| 25.0 (" in row
    (tmp_path / "metrics.jsonl").write_text("{not json\n")
    with pytest.raises(ValueError, match=r"metrics.jsonl:1"):
        evaluate.learning_curve(tmp_path)


FINDINGS_HEADER = "| claim | split | test | difference, points (95% CI) | p (raw) | p (Holm) | verdict |"


def _findings_table(text: str) -> dict:
    """{claim: [test, difference, p raw, p Holm, verdict]} from a generated document's findings table."""
    lines = text.splitlines()
    rows = {}
    for line in lines[lines.index(FINDINGS_HEADER) + 2:]:
        if not line.startswith("| "):
            break
        cols = [c.strip() for c in line.strip().strip("|").split("|")]
        rows[cols[0]] = cols[2:]
    return rows


def test_report_tables_come_from_the_results_files_and_verdicts_from_the_intervals(tmp_path):
    """evaluate.py --report: every cell is a results.json's rate with its Wilson interval (recomputed
    here), rows without results read 'not made', claims are judged by a test (these files have no
    episode records: Fisher's, unpaired) with Holm over the tested findings, and only the text between
    the markers is rewritten."""
    def results(successes, n=100, task="push_buttons"):
        lo, hi = evaluate.wilson_interval(successes, n)
        return {"splits": {"seen": {"tasks": {task: {"n_episodes": n, "successes": successes,
                                                               "success_rate": successes / n, "ci95": [lo, hi]}}}}}
    (tmp_path / "a.json").write_text(json.dumps(results(90)))
    (tmp_path / "b.json").write_text(json.dumps(results(10)))
    (tmp_path / "c.json").write_text(json.dumps(results(85)))
    (tmp_path / "d.json").write_text(json.dumps(results(40, task="tower")))
    rows = [{"label": "full", "command": "python train.py --task push_buttons", "results": "a.json", "paper": [100]},
            {"label": "no history", "command": "x", "results": "b.json", "paper": [8.6]},
            {"label": "close", "command": "y", "results": "c.json", "paper": [None]},
            {"label": "later", "command": "z", "results": None},
            {"label": "other task", "command": "w", "results": "d.json", "task": "tower"},
            {"label": "pooled", "command": "v", "pooled": [["a.json", "push_buttons"], ["d.json", "tower"]]},
            {"label": "pooled, one missing", "command": "u", "pooled": [["a.json", "push_buttons"], [None, "x"]]}]
    title = "T7"
    findings = [{"claim": c, "table": title, "better": a, "worse": b, "split": "seen"}
                for c, a, b in (("h", "full", "no history"), ("o", "no history", "full"), ("n", "full", "close"),
                                ("m", "full", "later"))]
    reg = {"document": "doc.md", "tables": [{"title": title, "task": "push_buttons", "splits": ["seen"], "rows": rows}],
           "findings": findings}
    (tmp_path / "runs.json").write_text(json.dumps(reg))
    (tmp_path / "doc.md").write_text(f"# top\n{evaluate.REPORT_BEGIN}\nSTALE TABLE\n{evaluate.REPORT_END}\nbottom\n")
    evaluate.main(["--report", str(tmp_path / "runs.json")])
    text = (tmp_path / "doc.md").read_text()
    assert text.startswith("# top\n") and text.endswith("bottom\n") and "STALE" not in text
    lo, hi = evaluate.wilson_interval(90, 100)
    assert f"| full | 90.0 ({100 * lo:.1f}-{100 * hi:.1f}), n=100 | 100 |" in text
    assert "| later | not made | - |" in text
    lo, hi = evaluate.wilson_interval(40, 100)
    assert f"| other task | 40.0 ({100 * lo:.1f}-{100 * hi:.1f}), n=100 | - |" in text  # the row's own task
    lo, hi = evaluate.wilson_interval(90 + 40, 200)  # episodes added up, not rates averaged with their intervals
    assert f"| pooled | 65.0 ({100 * lo:.1f}-{100 * hi:.1f}), n=200 | - |" in text
    assert "| pooled, one missing | not made | - |" in text
    table = _findings_table(text)
    assert {claim: cols[-1] for claim, cols in table.items()} == {
        "h": "holds", "o": "contradicted", "n": "not distinguishable", "m": "not measured"}
    assert all(table[c][0] == "Fisher (unpaired)" for c in "hon") and table["m"][:4] == ["-"] * 4
    assert "alpha = 0.05, with Holm's correction over the family of the 3 findings" in text
    (tmp_path / "doc.md").write_text("no markers\n")
    with pytest.raises(ValueError, match="markers"):
        evaluate.update_report(tmp_path / "runs.json")


def _small_results(path: Path, outcomes, task="push_buttons", seeds=None, records=True, variation=0) -> None:
    """A results.json of one task on the split seen, one episode per outcome (env seeds 0, 1, ... unless
    given), its stored ci95 deliberately wrong: the report must recompute every interval from the counts."""
    seeds = range(len(outcomes)) if seeds is None else seeds
    eps = [{"task": task, "seed": s, "variation": variation, "success": bool(o), "failure": None if o else "max_steps",
            "steps": 2} for s, o in zip(seeds, outcomes)]
    st = {"n_episodes": len(eps), "successes": int(sum(outcomes)), "success_rate": sum(outcomes) / len(eps),
          "ci95": [0.0, 1.0]}
    path.write_text(json.dumps({"splits": {"seen": {"tasks": {task: st}, **({"episodes": eps} if records else {})}}}))


def _report(tmp_path: Path, rows: list[dict], findings: list[dict]) -> str:
    """The generated document of a one-table registry (title T, split seen) written to tmp_path."""
    reg = {"document": "doc.md", "tables": [{"title": "T", "task": "push_buttons", "splits": ["seen"], "rows": rows}],
           "findings": [{"table": "T", "split": "seen", **f} for f in findings]}
    (tmp_path / "runs.json").write_text(json.dumps(reg))
    (tmp_path / "doc.md").write_text(f"{evaluate.REPORT_BEGIN}\n{evaluate.REPORT_END}\n")
    return evaluate.update_report(tmp_path / "runs.json").read_text()


def test_verdicts_holds_contradicted_excludes_the_papers_effect_not_distinguishable(tmp_path):
    for name, k in (("a", 90), ("b", 10), ("c", 50), ("d", 48), ("e", 60), ("f", 45)):
        _small_results(tmp_path / f"{name}.json", [1] * k + [0] * (100 - k), records=False)
    rows = [{"label": "A", "results": "a.json", "paper": [None]}, {"label": "B", "results": "b.json", "paper": [None]},
            {"label": "C", "results": "c.json", "paper": [55]}, {"label": "D", "results": "d.json", "paper": [50]},
            {"label": "C, paper 100", "results": "c.json", "paper": [100]},
            {"label": "C, paper 8.6", "results": "c.json", "paper": [8.6]},
            {"label": "E", "results": "e.json"}, {"label": "F", "results": "f.json"}, {"label": "L", "results": None}]
    findings = [{"claim": "90 > 10", "better": "A", "worse": "B"}, {"claim": "10 > 90", "better": "B", "worse": "A"},
                {"claim": "50 > 48, paper gap 30 given", "better": "C", "worse": "D", "paper_gap": 30},
                {"claim": "50 > 48, paper 55 vs 50", "better": "C", "worse": "D"},
                {"claim": "50 > 50, paper 100 vs 8.6", "better": "C, paper 100", "worse": "C, paper 8.6"},
                {"claim": "60 > 45", "better": "E", "worse": "F"},
                {"claim": "90 > unmade", "better": "A", "worse": "L"}]
    text = _report(tmp_path, rows, findings)
    table = _findings_table(text)
    assert {claim: cols[-1] for claim, cols in table.items()} == {
        "90 > 10": "holds", "10 > 90": "contradicted",
        "50 > 48, paper gap 30 given": "excludes the paper's effect",  # the finding's paper_gap wins over 55 - 50
        "50 > 48, paper 55 vs 50": "not distinguishable",  # the interval reaches above a 5-point gap
        "50 > 50, paper 100 vs 8.6": "excludes the paper's effect",  # the gap from the rows' paper figures
        "60 > 45": "not distinguishable",  # p < 0.05, but not after Holm over the 6 tested findings
        "90 > unmade": "not measured"}
    assert "family of the 6 findings" in text
    _, lo, hi = evaluate.difference_interval(50, 100, 48, 100)  # checked against Newcombe's Table II above
    assert table["50 > 48, paper 55 vs 50"][1] == f"+2.0 ({100 * lo:+.1f} to {100 * hi:+.1f})" and 100 * hi < 30
    raw, adjusted = float(table["60 > 45"][2]), float(table["60 > 45"][3])
    assert raw == pytest.approx(evaluate.fisher_exact(60, 100, 45, 100), abs=5e-4) and raw < 0.05
    # Holm by hand: 60 > 45 has the third smallest of 6 p-values (the two 90 / 10 comparisons are ~1e-30)
    assert adjusted == pytest.approx(4 * evaluate.fisher_exact(60, 100, 45, 100), abs=5e-4) and adjusted > 0.05
    lo, hi = evaluate.wilson_interval(90, 100)  # the cell, recomputed: the file's ci95 says [0, 1]
    assert f"| A | 90.0 ({100 * lo:.1f}-{100 * hi:.1f}), n=100 | - |" in text


def test_same_episodes_are_judged_by_mcnemar_and_other_episodes_fall_back_to_unpaired(tmp_path):
    # 20 episodes: both succeed 10, only a 6, only b 1, neither 3
    a, b = [1] * 16 + [0] * 4, [1] * 10 + [0] * 6 + [1] + [0] * 3
    _small_results(tmp_path / "a.json", a)
    _small_results(tmp_path / "b.json", b)
    _small_results(tmp_path / "b_seeds.json", b, seeds=range(100, 120))  # other env seeds
    _small_results(tmp_path / "b_old.json", b, records=False)  # a results file from before the records
    _small_results(tmp_path / "b_variation.json", b, variation=1)  # the same seeds, another variation
    _small_results(tmp_path / "a_tower.json", a, task="tower")
    _small_results(tmp_path / "b_tower.json", b, task="tower")
    rows = [{"label": label, "results": f"{label}.json"} for label in ("a", "b", "b_seeds", "b_old", "b_variation")]
    rows += [{"label": "a pooled", "pooled": [["a.json", "push_buttons"], ["a_tower.json", "tower"]]},
             {"label": "b pooled", "pooled": [["b.json", "push_buttons"], ["b_tower.json", "tower"]]}]
    findings = [{"claim": other, "better": "a", "worse": other} for other in ("b", "b_seeds", "b_old", "b_variation")]
    findings.append({"claim": "pooled", "better": "a pooled", "worse": "b pooled"})
    table = _findings_table(_report(tmp_path, rows, findings))
    assert table["b"][0] == "McNemar (paired)"
    assert float(table["b"][2]) == pytest.approx(2 * (1 + 7) / 2 ** 7, abs=5e-4)  # b = 6, c = 1, by hand: 0.125
    d, lo, hi = evaluate.paired_difference_interval(10, 6, 1, 3)
    assert table["b"][1] == f"+25.0 ({100 * lo:+.1f} to {100 * hi:+.1f})" and d == pytest.approx(0.25)
    for other in ("b_seeds", "b_old", "b_variation"):
        assert table[other][0] == "Fisher (unpaired)", other
        assert float(table[other][2]) == pytest.approx(evaluate.fisher_exact(16, 20, 11, 20), abs=5e-4)
        _, lo, hi = evaluate.difference_interval(16, 20, 11, 20)
        assert table[other][1] == f"+25.0 ({100 * lo:+.1f} to {100 * hi:+.1f})"
    # pooled rows over the same episodes of two tasks stay paired: b = 12, c = 2
    assert table["pooled"][0] == "McNemar (paired)"
    assert float(table["pooled"][2]) == pytest.approx(2 * (1 + 14 + 91) / 2 ** 14, abs=5e-4)
    # records that disagree with the counts are refused, naming the file
    damaged = json.loads((tmp_path / "b.json").read_text())
    damaged["splits"]["seen"]["episodes"][0]["success"] = False
    (tmp_path / "b.json").write_text(json.dumps(damaged))
    with pytest.raises(ValueError, match=r"b\.json: split 'seen', task 'push_buttons': 20 episode records with 10"):
        _report(tmp_path, rows, findings)


def test_committed_results_document_is_what_its_registry_generates(tmp_path):
    # docs/results.md's tables are never typed by hand: regenerating them from docs/runs.json and the
    # results files in docs/runs/ reproduces the committed document exactly
    docs = Path(__file__).resolve().parents[1] / "docs"
    copy = tmp_path / "docs"
    shutil.copytree(docs, copy)
    evaluate.update_report(copy / "runs.json")
    assert (copy / "results.md").read_text() == (docs / "results.md").read_text(), \
        "docs/results.md is stale: run python evaluate.py --report docs/runs.json"


def test_a_typed_instruction_runs_one_episode_and_writes_its_gif(tmp_path, capsys):
    """--instruction: the scene has the colours the text names, in order; the GIF holds every step."""
    from PIL import Image
    ckpt = REPO / "checkpoints" / "push_buttons"
    rec = evaluate.main(["--checkpoint", str(ckpt), "--instruction", "push the maroon button, then push the lime one",
                         "--out", str(tmp_path / "r.json")])
    assert json.loads(rec["variation"]) == {"buttons": ["maroon", "lime"]} and isinstance(rec["success"], bool)
    with Image.open(rec["video"]) as gif:
        assert Path(rec["video"]).parent == tmp_path / "videos" and gif.n_frames == rec["steps"] + 1
    assert evaluate.parse_variation("push_buttons", "", "Press RED, then azure!") == {"buttons": ["red", "azure"]}
    assert evaluate.parse_variation("tower", "7", "anything") == 7
    with pytest.raises(SystemExit):  # no colour named and no --variation: one line, exit 2
        evaluate.main(["--checkpoint", str(ckpt), "--instruction", "press it", "--out", str(tmp_path / "r.json")])
    assert "no colour of sim.PALETTE in the instruction 'press it'" in capsys.readouterr().err
