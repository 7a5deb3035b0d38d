"""The trained policies committed in checkpoints/ (push_buttons, tower) still work with today's code.

It was made by the main command (its COMMAND file); a change to sim.py, model.py, demos.py or
evaluate.py that silently breaks trained policies (a camera moved, a preprocessing step changed,
a weight renamed) or changes what they do episode by episode fails here. Budget: a few seconds
(22 episodes at 64 px).
"""
import json
from pathlib import Path

import evaluate

CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "push_buttons"


def test_committed_checkpoint_is_small_and_self_describing():
    files = {p.name for p in CHECKPOINT.iterdir()}
    assert {"COMMAND", "config.json", "checkpoint.json", "results.json"} <= files
    (weights,) = CHECKPOINT.glob("weights_*.safetensors")
    assert weights.stat().st_size <= 5 * 2**20
    config = json.loads((CHECKPOINT / "config.json").read_text())
    assert config["trained_tasks"] == ["push_buttons"] and len(config["variations"]["push_buttons"]) == 100
    assert (CHECKPOINT / "COMMAND").read_text().startswith("python train.py")


def test_committed_checkpoint_still_succeeds_on_at_least_8_of_10_seen_episodes():
    policy = evaluate.load_policy(CHECKPOINT, "cpu")
    res = evaluate.evaluate_policy(policy, policy.config, "seen", 10, seeds=[0], progress=False)
    assert res["overall"]["n_episodes"] == 10
    assert res["overall"]["successes"] >= 8, res["overall"]


def test_committed_checkpoint_replays_its_recorded_episodes_one_by_one():
    """The first episodes of each split, re-run with today's code, end exactly as the committed
    results.json (made by the committed COMMAND from a clean tree) recorded them: success, failure
    reason and macro-steps. A change to sim.py, model.py or evaluate.py that changes what the trained
    policy does fails here, not only one that makes it fail."""
    results = json.loads((CHECKPOINT / "results.json").read_text())
    assert "+dirty" not in results["code_version"]  # made from a committed tree
    policy = evaluate.load_policy(CHECKPOINT, "cpu")
    for split, n in (("seen", 8), ("unseen", 4)):
        recorded = results["splits"][split]["episodes"][:n]
        res = evaluate.evaluate_policy(policy, policy.config, split, n, seeds=results["seeds"], progress=False)
        keys = ("seed", "variation", "success", "failure", "steps")
        assert [{k: e[k] for k in keys} for e in res["episodes"]] == [{k: e[k] for k in keys} for e in recorded]


# --- checkpoints/tower: the tower preset's policy (#25) ----------------------------------------
TOWER = CHECKPOINT.parent / "tower"


def test_committed_tower_checkpoint_is_small_and_succeeds_on_at_least_4_of_10_seen_episodes():
    """The tower preset's committed policy: small, made from a clean tree by its COMMAND, and still
    stacking: at least 4 of the first 10 seen test episodes succeed (its results.json: the rate of
    100), and those 10 end exactly as recorded (success, failure, macro-steps)."""
    (weights,) = TOWER.glob("weights_*.safetensors")
    assert weights.stat().st_size <= 5 * 2**20
    assert (TOWER / "COMMAND").read_text().startswith("python train.py --preset tower")
    results = json.loads((TOWER / "results.json").read_text())
    assert "+dirty" not in results["code_version"]
    policy = evaluate.load_policy(TOWER, "cpu")
    res = evaluate.evaluate_policy(policy, policy.config, "seen", 10, seeds=results["seeds"], progress=False)
    assert res["overall"]["successes"] >= 4, res["overall"]
    keys = ("seed", "variation", "success", "failure", "steps")
    recorded = results["splits"]["seen"]["episodes"][:10]
    assert [{k: e[k] for k in keys} for e in res["episodes"]] == [{k: e[k] for k in keys} for e in recorded]
