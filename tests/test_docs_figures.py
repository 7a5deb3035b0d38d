"""No stale figure in the prose: every success rate typed in README.md and docs/results.md outside
the generated tables is checked against the committed results files (docs/runs/*.json, the
checkpoints' results.json, docs/runs/curves/*.metrics.jsonl) or the paper's figures in the
registry (docs/runs.json). Checked forms (independent of evaluate.py's report writer):
    "87 % ... (79.0-92.2)"          a rate with its Wilson interval: some committed (k, n) gives both
    "87 % seen" / "unseen" / "corrupted"   a committed rate, or a paper figure the registry lists
    "40 / 85 / 90 / 100 %"          a curve: every point in one committed metrics file's evaluations
and README's results block is the committed checkpoint's table. Figures of runs whose files were
not kept stand between <!-- unchecked: why --> and <!-- /unchecked --> and say so in the text.
Targets ("≥ 50 %", ">= 35 %") are not results."""
import json
import re
from pathlib import Path

import pytest

import evaluate

REPO = Path(__file__).resolve().parent.parent
DOCS = ("README.md", "docs/results.md")
INTERVAL = re.compile(r"(\d+(?:\.\d+)?)\s?%[^()\n]{0,60}?\((\d+(?:\.\d+)?)-(\d+(?:\.\d+)?)")
SPLIT_RATE = re.compile(r"(?<![≥>=]\s)(?<![≥>=])(\d+(?:\.\d+)?)\s?%\s(?:seen|unseen|corrupted)\b")
CURVE = re.compile(r"(\d+(?:\.\d+)?(?:\s/\s\d+(?:\.\d+)?){2,})\s?%")
UNCHECKED = re.compile(r"<!-- unchecked: [^>]*-->.*?<!-- /unchecked -->", re.S)


def committed_counts() -> set[tuple[int, int]]:
    """Every (successes, episodes) in the committed results files, and the registry's pooled sums."""
    counts: set[tuple[int, int]] = set()

    def walk(x):
        if isinstance(x, dict):
            if "successes" in x and "n_episodes" in x:
                counts.add((int(x["successes"]), int(x["n_episodes"])))
            for v in x.values():
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
    for f in [*REPO.glob("docs/runs/*.json"), *REPO.glob("checkpoints/*/results.json")]:
        walk(json.loads(f.read_text()))
    registry = json.loads((REPO / "docs/runs.json").read_text())
    for table in registry["tables"]:
        for row in table["rows"]:
            for split in table["splits"] if "pooled" in row else ():
                parts = [json.loads((REPO / "docs" / p).read_text())["splits"].get(split, {}).get("tasks", {}).get(t)
                         for p, t in row["pooled"]]
                if all(parts):
                    counts.add((sum(p["successes"] for p in parts), sum(p["n_episodes"] for p in parts)))
    return counts


def paper_figures() -> set[float]:
    registry = json.loads((REPO / "docs/runs.json").read_text())
    figures = {float(v) for t in registry["tables"] for row in t["rows"] for v in row.get("paper", []) if v is not None}
    return figures | {float(v) for v in registry.get("paper_figures", {})}


def committed_curves() -> list[set[float]]:
    curves = []
    for f in REPO.glob("docs/runs/curves/*.metrics.jsonl"):
        points = set()
        for line in f.read_text().splitlines():
            for e in json.loads(line).get("eval", {}).values():
                points.add(round(100 * e["success_rate"], 1))
        curves.append(points)
    return curves


def prose(text: str) -> list[tuple[int, str]]:
    """(line number, line) of the hand-written text: the generated section and unchecked blocks blanked."""
    a, b = text.find(evaluate.REPORT_BEGIN), text.find(evaluate.REPORT_END)
    if a >= 0 and b > a:
        text = text[:a] + re.sub(r"[^\n]", " ", text[a:b]) + text[b:]
    text = UNCHECKED.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), text)
    return list(enumerate(text.split("\n"), 1))


def stale_figures(name: str, text: str) -> list[str]:
    """Every figure of `text` (a document named `name`) that no committed file or paper figure backs."""
    counts = committed_counts()
    rates = {round(100 * k / n, 1) for k, n in counts if n}
    intervals = set()
    for k, n in counts:
        if n:
            lo, hi = evaluate.wilson_interval(k, n)
            intervals.add((round(100 * k / n, 1), round(100 * lo, 1), round(100 * hi, 1)))
    papers, curves = paper_figures(), committed_curves()
    near = lambda a, b: abs(a - b) < 0.051  # noqa: E731  (figures are typed to 0.1 or to 1)
    bad = []
    for i, line in prose(text):
        for m in INTERVAL.finditer(line):
            v, lo, hi = (float(g) for g in m.groups())
            if not any(near(v, a) and near(lo, b) and near(hi, c) for a, b, c in intervals):
                bad.append(f"{name}:{i}: {m.group(0)!r} is no committed count's rate and Wilson interval")
        for m in SPLIT_RATE.finditer(line):
            v = float(m.group(1))
            if not any(near(v, r) for r in rates | papers):
                bad.append(f"{name}:{i}: {m.group(0)!r} is no committed rate and no paper figure of the registry")
        for m in CURVE.finditer(line):
            points = [float(x) for x in m.group(1).split("/")]
            if not any(all(any(near(p, c) for c in curve) for p in points) for curve in curves):
                bad.append(f"{name}:{i}: curve {m.group(0)!r} is in no committed metrics file")
    return bad


@pytest.mark.parametrize("name", DOCS)
def test_every_figure_typed_in_the_prose_is_a_committed_result(name):
    bad = stale_figures(name, (REPO / name).read_text())
    assert not bad, "stale or unbacked figures:\n" + "\n".join(bad)


def missing_checkpoint_rows(readme: str) -> list[str]:
    """The committed checkpoint's result rows (evaluate.markdown_table) that `readme` does not show."""
    results = json.loads((REPO / "checkpoints/push_buttons/results.json").read_text())
    rows = [line for line in evaluate.markdown_table(results).splitlines() if line.startswith("| ")]
    return [row for row in rows if row not in readme]


def test_readme_results_block_is_the_committed_checkpoints_table():
    assert not missing_checkpoint_rows((REPO / "README.md").read_text())


def test_a_figure_changed_by_hand_is_caught():
    """Negative controls: the README's headline (87.0 % seen) and a prose figure of results.md
    (65.4 % with its interval) changed by hand, as a stale copy would be."""
    readme = (REPO / "README.md").read_text()
    assert "| seen | push_buttons | 100 | 87.0 | 79.0-92.2 |" in readme
    assert missing_checkpoint_rows(readme.replace("| 87.0 | 79.0-92.2 |", "| 97.0 | 79.0-92.2 |"))
    results = (REPO / "docs/results.md").read_text()
    figure = "**65.4 %** of 1000 test episodes (62.4-68.3"
    assert figure in results and not stale_figures("docs/results.md", results)
    assert stale_figures("docs/results.md", results.replace(figure, figure.replace("65.4", "67.4")))
    rates = {round(100 * k / n, 1) for k, n in committed_counts() if n} | paper_figures()
    unbacked = next(v for v in range(99, 0, -1) if not any(abs(v - r) < 0.051 for r in rates))
    assert stale_figures("x.md", f"the policy reaches {unbacked} % seen")  # a bare split rate no file has
