"""The tutorials in notebooks/ run top to bottom, and are committed without outputs.

Each notebook is executed with nbclient in a fresh `python3` kernel as a student would run it:
cwd = notebooks/, with HIVEFORMER_NOTEBOOK_FAST=1 (the notebooks' own switch for tiny images and few
iterations; HIVEFORMER_FULL=1 runs them at their normal size instead), MUJOCO_GL=egl, HF_HUB_OFFLINE=1,
and TMPDIR inside pytest's tmp_path: every file a notebook writes goes to a tempfile.mkdtemp() folder,
so it lands there and nothing is left in the repository. A cell that raises fails the test, with the
cell and its traceback in the message. Every notebook ends with an exercise whose check cell compares
the student's function with the project's implementation on random inputs.

Budget: the seven notebooks together under 5 minutes of wall time on the 2-core development machine;
measured 105-168 s for all seven (7-44 s each) while other jobs kept the load average at 4-5. Executing
them is the slow part (marked slow); HIVEFORMER_FULL=1 runs the normal sizes (about 2-4 minutes for
each of 05-07 alone).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import nbformat
import pytest

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = REPO / "notebooks"
EXPECTED = ["01_scene_and_observations", "02_feature_encoding", "03_multimodal_transformer",
            "04_action_prediction", "05_training", "06_evaluation_and_ablations", "07_real_robot"]
FULL = os.environ.get("HIVEFORMER_FULL") == "1"
CELL_TIMEOUT_S = 3600 if FULL else 300  # per cell; FAST notebooks take seconds per cell


def notebook_paths() -> list[Path]:
    return [NOTEBOOKS / f"{name}.ipynb" for name in EXPECTED]


def ensure_python3_kernelspec(tmp_root: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """The kernelspec nbclient will start: the installed `python3` one, or, when jupyter lists
    none, ipykernel's own spec written into a temporary JUPYTER_PATH entry. Returns where it is."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel
    try:
        return KernelSpecManager().get_kernel_spec("python3").resource_dir
    except NoSuchKernel:
        from ipykernel.kernelspec import install
        prefix = tmp_root / "jupyter-prefix"
        install(kernel_name="python3", prefix=str(prefix))  # -> prefix/share/jupyter/kernels/python3
        monkeypatch.setenv("JUPYTER_PATH", os.pathsep.join(filter(None, [str(prefix / "share" / "jupyter"),
                                                                         os.environ.get("JUPYTER_PATH")])))
        return KernelSpecManager().get_kernel_spec("python3").resource_dir


CACHES = {"__pycache__", ".pytest_cache", ".ipynb_checkpoints"}  # created by Python / Jupyter themselves, git-ignored


def top_level_entries() -> set[str]:
    """What a notebook could leave behind by writing to a default path (data/, runs/, ...) relative to
    its working directory notebooks/ or to the repository root."""
    return ({p.name for p in REPO.iterdir() if p.name not in CACHES}
            | {f"notebooks/{p.name}" for p in NOTEBOOKS.iterdir() if p.name not in CACHES})


def test_the_seven_tutorials_exist_each_ending_with_an_exercise_and_its_check():
    for path in notebook_paths():
        assert path.exists(), f"missing notebook {path}"
        nb = nbformat.read(str(path), as_version=4)
        nbformat.validate(nb)
        code = [c.source for c in nb.cells if c.cell_type == "code"]
        assert 'os.environ.setdefault("MUJOCO_GL", "egl")' in code[0] and "HIVEFORMER_NOTEBOOK_FAST" in code[0], \
            f"{path.name}: the first cell must set MUJOCO_GL and the FAST switch"
        head = code[0][:code[0].index("MUJOCO_GL")]
        assert "import sim" not in head and "mujoco" not in head, f"{path.name}: MUJOCO_GL must be set before mujoco loads"
        assert "EXERCISE" in code[-2], f"{path.name}: the second-to-last code cell must be the marked exercise"
        assert "check passed" in code[-1], f"{path.name}: the last code cell must be the exercise's check"
        assert any("$" in c.source for c in nb.cells if c.cell_type == "markdown"), f"{path.name}: no LaTeX"


@pytest.mark.parametrize("path", notebook_paths(), ids=EXPECTED)
def test_committed_notebook_has_no_outputs(path: Path):
    nb = nbformat.read(str(path), as_version=4)
    dirty = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and (c.outputs or c.execution_count is not None)]
    assert not dirty, f"{path.name}: cells {dirty} carry outputs or execution counts; strip them before committing"


@pytest.mark.slow
@pytest.mark.parametrize("path", notebook_paths(), ids=EXPECTED)
def test_notebook_runs_top_to_bottom(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    ensure_python3_kernelspec(tmp_path, monkeypatch)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the notebooks' scratch folders (tempfile.mkdtemp)
    if FULL:
        monkeypatch.delenv("HIVEFORMER_NOTEBOOK_FAST", raising=False)
    else:
        monkeypatch.setenv("HIVEFORMER_NOTEBOOK_FAST", "1")
    before = top_level_entries()
    nb = nbformat.read(str(path), as_version=4)
    client = NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT_S, startup_timeout=120,
                            resources={"metadata": {"path": str(NOTEBOOKS)}})
    t0 = time.perf_counter()
    try:
        client.execute()
    except CellExecutionError as e:
        pytest.fail(f"{path.name}: a cell failed\n{e}", pytrace=False)
    seconds = time.perf_counter() - t0
    print(f"{path.name}: executed in {seconds:.1f} s ({'full size' if FULL else 'FAST'})")
    record = os.environ.get("HIVEFORMER_NOTEBOOK_TIMES")  # optional: collect the timings in a JSON lines file
    if record:
        with open(record, "a") as fh:
            fh.write(json.dumps({"notebook": path.stem, "seconds": round(seconds, 1), "full": FULL}) + "\n")
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {}) for o in outputs), \
        f"{path.name}: no figure was drawn"
    assert "check passed" in "".join(o.get("text", "") for o in nb.cells[-1].outputs), f"{path.name}: exercise check"
    assert list(tmp_path.glob("hiveformer_nb*")), "the notebook did not write its scratch folder under TMPDIR"
    assert top_level_entries() == before, f"{path.name} left files in the repository: {top_level_entries() - before}"
