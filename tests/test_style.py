"""The linter CI runs: `ruff check` with the repository's ruff.toml (pyflakes' F rules: unused imports
and variables, undefined names; pycodestyle's E / W: line length 120, whitespace), over the modules,
the tests and the notebooks. A finding fails the test with ruff's own report. Budget: about a second.
"""
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_ruff_finds_nothing_in_the_repository():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise", "."],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_ruff_reports_a_planted_finding(tmp_path):
    # the check above can fail: the same command on a file with an unused import and a long line
    (tmp_path / "ruff.toml").write_text((REPO / "ruff.toml").read_text())
    (tmp_path / "bad.py").write_text("import os\n" + "x = 1  # " + "y" * 120 + "\n")
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise", "."],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "F401" in proc.stdout and "E501" in proc.stdout, proc.stdout
