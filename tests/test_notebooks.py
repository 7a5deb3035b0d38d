"""The tutorials in notebooks/ run top to bottom, are committed without outputs, and work as course
assignments: student versions, checks that reject wrong answers, a grader.

Execution: each notebook is executed with nbclient in a fresh `python3` kernel as a student would run
it: cwd = notebooks/, with HIVEFORMER_NOTEBOOK_FAST=1 (the notebooks' own switch for tiny images and
few iterations; HIVEFORMER_FULL=1 runs them at their normal size instead), MUJOCO_GL=egl,
HF_HUB_OFFLINE=1, and TMPDIR inside pytest's tmp_path: every file a notebook writes goes to a
tempfile.mkdtemp() folder, so it lands there and nothing is left in the repository. A cell that raises
fails the test, with the cell and its traceback in the message; every check cell must print "check
passed" (the committed notebooks are the solution versions).

Course use (notebooks/course.py, notebooks/README.md): notebooks 01-06 mark their exercises
(`# EXERCISE <name>`, `### BEGIN SOLUTION` / `### END SOLUTION`), checks (`# CHECK <name>`, with
`### BEGIN HIDDEN TESTS` regions) and written questions (`**Answer <name>**`). The tests here prove:
  * every check rejects a list of wrong answers for its exercise: the stub, the answer that calls the
    function it re-implements, and typical mistakes, each written as an edit of the model solution
    (MISTAKES below), and the model solution passes. They run in-process on the exercise section's
    cells alone, as `course.py grade --quick` runs them (seconds);
  * `generate` writes student versions with stubs raising NotImplementedError("exercise <name>: ..."),
    no solution and no hidden test left, all other cells unchanged;
  * `grade` (slow) executes the generated student notebooks in fresh kernels (quick mode: the setup
    cell and the exercise section): every exercise fails with NotImplementedError naming it; a
    submission with a tampered check cell and one wrong answer is graded with the instructor's checks;
    the score tables and answers are written; a rerun reuses the stored results.

Budget: the seven notebooks together under 5 minutes of wall time on the 2-core development machine.
Measured with the exercise sections (OMP_NUM_THREADS=1, other jobs keeping the load average at 3-4):
the whole file 158 s, of which the seven notebooks 111 s (5-29 s each), the grading test 43 s (7 quick
kernel runs) and everything else 5 s (the wrong-answer checks run in-process, 0.1 s per exercise).
"""
from __future__ import annotations

import ast
import contextlib
import io
import json
import os
import sys
import time
from pathlib import Path

import nbformat
import pytest

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = REPO / "notebooks"
sys.path.insert(0, str(NOTEBOOKS))
import course  # noqa: E402  (notebooks/course.py)

EXPECTED = ["01_scene_and_observations", "02_feature_encoding", "03_multimodal_transformer",
            "04_action_prediction", "05_training", "06_evaluation_and_ablations", "07_real_robot"]
COURSE = EXPECTED[:6]  # the notebooks handed out with exercises (07 keeps its one unmarked exercise)
MIN_EXERCISES = {"01_scene_and_observations": 1, "02_feature_encoding": 2, "03_multimodal_transformer": 2,
                 "04_action_prediction": 2, "05_training": 2, "06_evaluation_and_ablations": 1}
FULL = os.environ.get("HIVEFORMER_FULL") == "1"
CELL_TIMEOUT_S = 3600 if FULL else 300  # per cell; FAST notebooks take seconds per cell


def notebook_paths() -> list[Path]:
    return [NOTEBOOKS / f"{name}.ipynb" for name in EXPECTED]


def read(name: str) -> nbformat.NotebookNode:
    return nbformat.read(str(NOTEBOOKS / f"{name}.ipynb"), as_version=4)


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


# ----------------------------------------------------------------------------- structure
def test_the_seven_tutorials_exist_with_a_setup_cell_latex_and_exercises():
    for path in notebook_paths():
        assert path.exists(), f"missing notebook {path}"
        nb = nbformat.read(str(path), as_version=4)
        nbformat.validate(nb)
        code = [c.source for c in nb.cells if c.cell_type == "code"]
        assert "MUJOCO_GL" in code[0] and "HIVEFORMER_NOTEBOOK_FAST" in code[0], \
            f"{path.name}: the first cell must say how MUJOCO_GL is chosen and read the FAST switch"
        assert "import sim" not in code[0] and "import mujoco" not in code[0], \
            f"{path.name}: the setup cell must not load mujoco (MUJOCO_GL is read when it loads)"
        assert any("$" in c.source for c in nb.cells if c.cell_type == "markdown"), f"{path.name}: no LaTeX"
        if path.stem not in COURSE:  # 07: one exercise at the end, not marked for the course tool
            assert "EXERCISE" in code[-2] and "check passed" in code[-1], f"{path.name}: exercise and check at the end"


@pytest.mark.parametrize("name", COURSE)
def test_course_notebook_marks_exercises_checks_and_two_or_three_questions(name: str):
    nb = read(name)
    lay = course.layout(nb, f"{name}.ipynb")  # raises on unbalanced markers, a check without exercise, ...
    assert len(lay.exercises) >= MIN_EXERCISES[name], f"{name}: {len(lay.exercises)} exercises"
    assert 2 <= len(lay.answers) <= 3, f"{name}: {len(lay.answers)} written questions"
    for ex in lay.exercises:
        assert ex.cell < ex.check, f"{name}: the check of {ex.name} comes before it"
        assert f"check_{ex.name}(my_" in nb.cells[ex.check].source, f"{name}: check {ex.name} calls no student function"
        assert course.BEGIN_HIDDEN in nb.cells[ex.check].source, f"{name}: check {ex.name} has no hidden tests"
        assert ex.name in MISTAKES, f"{name}: exercise {ex.name} has no wrong answers in MISTAKES"
    for q, i in lay.answers.items():
        assert nb.cells[i - 1].source.startswith(f"**Question {q}.**"), \
            f"{name}: answer {q} does not follow its question"
        assert len(course.model_answer(nb, lay, q)) > 100, f"{name}: model answer of {q} is missing or a stub"


@pytest.mark.parametrize("path", notebook_paths(), ids=EXPECTED)
def test_committed_notebook_has_no_outputs(path: Path):
    nb = nbformat.read(str(path), as_version=4)
    dirty = [i for i, c in enumerate(nb.cells)
             if c.cell_type == "code" and (c.outputs or c.execution_count is not None)]
    assert not dirty, f"{path.name}: cells {dirty} carry outputs or execution counts; strip them before committing"


# ----------------------------------------------------------------------------- student versions
def test_generate_writes_student_versions_with_stubs_and_without_solutions_or_hidden_tests(tmp_path: Path, capsys):
    written = course.generate(tmp_path / "handout")
    assert sorted(p.stem for p in written) == COURSE
    assert "07_real_robot.ipynb: no exercises marked" in capsys.readouterr().err
    for name in COURSE:
        src, out = read(name), nbformat.read(str(tmp_path / "handout" / f"{name}.ipynb"), as_version=4)
        lay = course.layout(src, name)
        text = nbformat.writes(out)
        for marker in (course.BEGIN_SOLUTION, course.END_SOLUTION, course.BEGIN_HIDDEN, course.END_HIDDEN):
            assert marker not in text, f"{name}: {marker!r} left in the student version"
        changed = {e.cell for e in lay.exercises} | {e.check for e in lay.exercises} | set(lay.answers.values())
        assert len(out.cells) == len(src.cells)
        for i, (a, b) in enumerate(zip(src.cells, out.cells)):
            if i not in changed:
                assert a.source == b.source, f"{name}: cell {i} is not an exercise, check or answer, yet changed"
        for ex in lay.exercises:
            lines = src.cells[ex.cell].source.split("\n")
            start, stop, indent = region(src.cells[ex.cell].source, course.BEGIN_SOLUTION, course.END_SOLUTION)
            stub = f"{indent}raise NotImplementedError({('exercise ' + ex.name + ': ' + ex.task)!r})"
            assert out.cells[ex.cell].source.split("\n") == lines[:start] + [stub] + lines[stop + 1:], \
                f"{name}: the exercise cell of {ex.name} is not its source with the solution replaced by the stub"
            assert out.cells[ex.check].source.split("\n") == visible_lines(src.cells[ex.check].source), \
                f"{name}: the check of {ex.name} is not its source without the hidden tests"
        for q, i in lay.answers.items():
            assert course.ANSWER_STUB in out.cells[i].source and course.model_answer(src, lay, q) not in text


def test_generate_refuses_to_write_over_the_solutions():
    with pytest.raises(course.CourseError, match="overwrite the solutions"):
        course.generate(NOTEBOOKS)


def test_command_line_generates_lists_and_refuses_student_versions_as_the_source(tmp_path: Path, capsys):
    assert course.main(["generate", str(tmp_path / "handout")]) == 0
    assert sorted(p.stem for p in (tmp_path / "handout").glob("*.ipynb")) == COURSE
    assert course.main(["list"]) == 0 and "exercise cross_layer [1]:" in capsys.readouterr().out
    # grading against the handed-out versions would run without hidden tests: refused, naming the cell
    assert course.main(["--source", str(tmp_path / "handout"), "grade", str(tmp_path),
                        "--out", str(tmp_path / "g")]) == 2
    err = capsys.readouterr().err
    assert "01_scene_and_observations.ipynb, cell" in err and "a student version?" in err
    assert course.main(["grade", str(tmp_path / "nothing"), "--out", str(tmp_path / "g")]) == 2
    assert "nothing: not a folder" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()


def test_grading_takes_only_exercise_and_answer_cells_from_a_submission():
    """Whatever else a submission changed (the setup, a check, its hidden tests) is replaced by the
    instructor's cell; an exercise whose first line was deleted counts as missing (the stub runs)."""
    name = "02_feature_encoding"
    src = read(name)
    lay = course.layout(src, name)
    sub = course.student_version(src, name)
    first, second = lay.exercises[0], lay.exercises[1]
    sub.cells[1].source = "raise SystemExit('my own setup')"
    sub.cells[first.cell].source = sub.cells[first.cell].source.replace("    raise NotImplementedError",
                                                                        "    return 42  #")
    sub.cells[first.check].source = f"# CHECK {first.name}\nprint('check passed')"
    sub.cells[second.cell].source = sub.cells[second.cell].source.split("\n", 1)[1]  # the '# EXERCISE' line deleted
    merged, missing, answers = course.merged_notebook(src, lay, sub, quick=False)
    assert (merged.cells[1].source == src.cells[1].source
            and merged.cells[first.check].source == src.cells[first.check].source)
    assert "return 42" in merged.cells[first.cell].source
    assert missing == {second.name: f"no cell starting with '# EXERCISE {second.name}' in the submission"}
    assert course.stub_line(second.name, second.task, "    ") in merged.cells[second.cell].source
    assert answers == {q: "" for q in lay.answers}  # the handed-out stubs count as no answer
    quick, _, _ = course.merged_notebook(src, lay, sub, quick=True)
    assert [c.source for c in quick.cells] == [merged.cells[1].source] + [c.source for c in merged.cells[lay.section:]]


def test_course_files_keep_the_old_version_when_the_replace_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    # course.py writes every file with the project's one writer, sim.write_text (sim.atomic_write)
    target = tmp_path / "scores.csv"
    course.sim.write_text(target, "old\n")

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(course.sim.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        course.sim.write_text(target, "new\n")
    assert target.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["scores.csv"]


def synthetic(cells: list[tuple[str, str]]) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell(s) if kind == "code" else nbformat.v4.new_markdown_cell(s)
                for kind, s in cells]
    return nb


def test_layout_errors_name_the_file_the_cell_and_the_line():
    ok_check = "# CHECK f\nassert my_f() == 1\nprint('check passed')"
    cases = [
        ([("markdown", "## Exercises"),
          ("code", "# EXERCISE f: write f\ndef my_f():\n    ### BEGIN SOLUTION\n    return 1\n")],
         r"x\.ipynb, cell 1, line 3: '### BEGIN SOLUTION' is never closed"),
        ([("markdown", "## Exercises"),
          ("code", "# EXERCISE f: write f\ndef my_f():\n    ### BEGIN SOLUTION\n    return 1\n    ### END SOLUTION"),
          ("code", "# CHECK g\nprint('check passed')")], r"cell 2: check 'g' comes before \(or without\)"),
        ([("markdown", "## Exercises"),
          ("code", "# EXERCISE f: write f\ndef my_f():\n    ### BEGIN SOLUTION\n    return 1\n    ### END SOLUTION")],
         r"exercise 'f' \(cell 1\) has no '# CHECK f' cell"),
        ([("code", "# EXERCISE f: write f\ndef my_f():\n    ### BEGIN SOLUTION\n    return 1\n    ### END SOLUTION"),
          ("code", ok_check)],
         r"no '## Exercises' heading"),
        ([("markdown", "## Exercises"), ("code", "x = 1\n### BEGIN HIDDEN TESTS\nx = 2\n### END HIDDEN TESTS")],
         r"cell 1: hidden tests outside a '# CHECK <name>' cell"),
        ([("markdown", "## Exercises"), ("code", "# EXERCISE f write f\npass")],
         r"cell 1: .* does not read '# EXERCISE <name>"),
        ([("markdown", "## Exercises"),
          ("code", "# EXERCISE f: write f\ndef my_f():\n    ### BEGIN SOLUTION\n    return 1\n    ### END SOLUTIONS"),
          ("code", ok_check)], r"cell 1, line 5: '### END SOLUTIONS' is not a marker"),
    ]
    for cells, message in cases:
        with pytest.raises(course.CourseError, match=message):
            course.layout(synthetic(cells), "x.ipynb")
    # a marker placed so that the stub breaks the syntax is caught when the student version is made
    bad = synthetic([("markdown", "## Exercises"),
                     ("code", "# EXERCISE f: write f\ndef my_f():\n    x = (1,\n    ### BEGIN SOLUTION\n    2)\n"
                              "    ### END SOLUTION\n    return x"),
                     ("code", ok_check)])
    with pytest.raises(course.CourseError, match=r"x\.ipynb, cell 1: the student version does not compile"):
        course.student_version(bad, "x.ipynb")


# ----------------------------------------------------------------------------- every check can fail
# Wrong answers for each exercise, as edits of the model solution's region: (what the mistake is,
# [(old, new), ...], optionally the error it must end in) with each `old` occurring exactly once when
# applied; old None: the whole body. A wrong answer must end in the check's AssertionError (a
# comparison that failed, or the blocked reference), unless a third element names another error.
MISTAKES: dict[str, list[tuple]] = {
    "pcd_from_depth": [
        ("calls demos.pcd_from_depth", [(None, "return demos.pcd_from_depth(depth, intrinsics, extrinsics)")]),
        ("R^T instead of R (world-to-camera)", [('"kij,khwj->khwi"', '"kji,khwj->khwi"')]),
        ("u and v swapped", [("(u - cx) / fx * depth, (v - cy) / fy * depth",
                              "(v - cx) / fx * depth, (u - cy) / fy * depth")]),
        ("fx and fy swapped", [("/ fx * depth, (v - cy) / fy", "/ fy * depth, (v - cy) / fx")]),
        ("pixel centres shifted by 0.5", [("np.arange(H), np.arange(W)", "np.arange(H) + 0.5, np.arange(W) + 0.5")]),
        ("camera centre t left out", [(" + t[:, None, None, :]", "")]),
    ],
    "gripper_map": [
        ("calls model.gripper_map", [(None, "return hive.gripper_map(p, intrinsics, extrinsics, H, W)")]),
        ("rounds down: the 0.5-pixel shift forgotten", [("uvw[k, 0] / uvw[k, 2] + 0.5", "uvw[k, 0] / uvw[k, 2]"),
                                                        ("uvw[k, 1] / uvw[k, 2] + 0.5", "uvw[k, 1] / uvw[k, 2]")]),
        ("row and column swapped", [("A[k, 0, row, col]", "A[k, 0, col, row]")]),
        ("points behind the camera kept", [("if cam[k, 2] <= 1e-6:", "if False:")]),
        ("R instead of R^T", [('"kji,kj->ki", R', '"kij,kj->ki", R')]),
    ],
    "embed_tokens": [
        ("calls net.embed_tokens", [(None, "return net.embed_tokens(f, steps)")]),
        ("step embedding E_S left out", [("return x + E_C + E_L + E_S[:, None] + E_T", "return x + E_C + E_L + E_T")]),
        ("step ids ignored (rows 0..S-1)", [("net.step_embed.weight[steps]", "net.step_embed.weight[: len(steps)]")]),
        ("camera and patch order transposed", [("net.cam_embed.weight.repeat_interleave(N_view, 0)",
                                                "net.cam_embed.weight.repeat(N_view, 1)")]),
        ("LayerNorm over the sum", [("return x + E_C + E_L + E_S[:, None] + E_T",
                                     "return net.visual_norm(net.visual_proj(f) + E_C + E_L + E_S[:, None] + E_T)")]),
        ("E_T^v left out", [("return x + E_C + E_L + E_S[:, None] + E_T", "return x + E_C + E_L + E_S[:, None]")]),
        ("E_T^x instead of E_T^v", [("net.type_embed.weight[1]", "net.type_embed.weight[0]")]),
    ],
    "instruction_tokens": [
        ("calls net.embed_instruction",
         [(None, "return net.embed_instruction(instr, torch.ones(instr.shape[:2], dtype=torch.bool))[0]")]),
        ("unbiased variance", [("((y - mean) ** 2).mean(-1, keepdim=True)", "y.var(-1, keepdim=True)")]),
        ("gain left out", [(" * net.instr_norm.weight", "")]),
        ("shift left out", [(" + net.instr_norm.bias", "")]),
        ("E_T^v instead of E_T^x", [("net.type_embed.weight[0]", "net.type_embed.weight[1]")]),
        ("E_T^x left out", [("return ln + net.type_embed.weight[0]", "return ln")]),
        ("E_T^x added before the LayerNorm", [("y = net.instr_proj(instr)",
                                               "y = net.instr_proj(instr) + net.type_embed.weight[0]"),
                                              ("return ln + net.type_embed.weight[0]", "return ln")]),
        ("normalised over the tokens", [("y.mean(-1, keepdim=True)", "y.mean(1, keepdim=True)"),
                                        ("** 2).mean(-1, keepdim=True)", "** 2).mean(1, keepdim=True)")]),
    ],
    "block_causal_mask": [
        ("calls the figure's loop version", [(None,
                                              "return block_causal_mask_for_figure(T, N, instr_mask, step_mask)")]),
        ("step_mask ignored", [("((s2 < s) & real) | (s2 == s)", "(s2 <= s).expand(B, T * N, T * N)")]),
        ("off by one: the previous step hidden", [("(s2 < s)", "(s2 < s - 1)")]),
        ("off by one: the next step visible", [("(s2 < s)", "(s2 <= s + 1)")]),
        ("padded queries lose their own step", [("((s2 < s) & real) | (s2 == s)", "(s2 <= s) & real")]),
        ("instruction padding visible", [("instr_mask[:, None, :].expand(B, T * N, L)",
                                          "torch.ones(B, T * N, L, dtype=torch.bool)")]),
        ("the future instead of the past", [("((s2 < s) & real)", "((s < s2) & real)")]),
        ("tokens assigned to steps with repeat", [("torch.arange(T).repeat_interleave(N)",
                                                   "torch.arange(T).repeat(N)")]),
    ],
    "cross_layer": [
        ("calls the layer", [(None, "return layer(x, c_instr, instr_mask, ctx, step_mask, ctx)")]),
        ("no residual around the FFN (Eq. 6 as printed)", [("layer.ln3(y + layer.ffn[2]", "layer.ln3(layer.ffn[2]")]),
        ("no residual around the cross-attention", [("layer.ln1(x + ca)", "layer.ln1(ca)")]),
        ("LayerNorms 2 and 3 swapped", [("y = layer.ln2(y + layer.sa(y, y))", "y = layer.ln3(y + layer.sa(y, y))"),
                                        ("y = layer.ln3(y + layer.ffn", "y = layer.ln2(y + layer.ffn")]),
        ("self-attention across the whole episode", [("x.reshape(B * S, N, d)", "x.reshape(B, S * N, d)")]),
        ("own step missing from the context", [(", own=ctx)", ", own=None)")]),
        ("step mask ignored", [("past_mask=step_mask", "past_mask=None")]),
        ("queries taken from the context tokens", [("attend_history(layer.ca, x,", "attend_history(layer.ca, ctx,")]),
        ("ReLU instead of GeLU", [("F.gelu", "F.relu")]),
    ],
    "expected_position": [
        ("calls model.expected_position", [(None, "return hive.expected_position(heat, pcd)")]),
        ("transposed einsum (h and w swapped)", [('"...khw,...kchw->...c"', '"...khw,...kcwh->...c"')]),
        ("cameras and coordinates swapped", [('"...khw,...kchw->...c"', '"...khw,...ckhw->...c"')]),
        ("averaged over the cameras", [('torch.einsum("...khw,...kchw->...c", heat, pcd)',
                                        'torch.einsum("...khw,...kchw->...kc", heat, pcd).mean(-2)')]),
        ("softmax applied again", [('torch.einsum("...khw,...kchw->...c", heat, pcd)',
                                    'torch.einsum("...khw,...kchw->...c", '
                                    'heat.flatten(-3).softmax(-1).view_as(heat), pcd)')]),
        ("unweighted mean of the points", [('torch.einsum("...khw,...kchw->...c", heat, pcd)',
                                            "pcd.mean((-4, -2, -1))")]),
    ],
    "position_offset": [
        ("table read as (tasks, steps)", [(".view(net.cfg.max_steps, net.cfg.n_tasks, 3)[steps]",
                                           ".view(net.cfg.n_tasks, net.cfg.max_steps, 3).transpose(0, 1)[steps]")]),
        ("transposed einsum", [('"nm,nmc->nc"', '"nm,mnc->nc"')]),
        ("logits instead of probabilities", [("probs = task_logits.softmax(-1)", "probs = task_logits")]),
        ("the most likely task only", [("probs = task_logits.softmax(-1)",
                                        "probs = F.one_hot(task_logits.argmax(-1), task_logits.shape[-1]).float()")]),
        ("softmax over the pairs", [("task_logits.softmax(-1)", "task_logits.softmax(0)")]),
        ("step ignored (row 0)", [("[steps]", "[torch.zeros_like(steps)]")]),
        ("off by one step", [("[steps]", "[steps + 1]")]),
    ],
    "loss": [
        ("calls model.compute_loss", [(None, "c = hive.ModelConfig(loss_position=w_pos, loss_rotation=w_rot, "
                                             "loss_gripper=w_grip, loss_task=w_task)\n"
                                             "return hive.compute_loss(out, batch, c)[0]")]),
        ("missing step mask", [("(per_step * m).sum() / m.sum()", "per_step.mean()")]),
        ("sign error in the quaternion term", [("((q + q_star) ** 2)", "((q - q_star) ** 2)")]),
        ("max instead of min over the sign", [("torch.minimum", "torch.maximum")]),
        ("position error summed over xyz", [('((out["position"] - a[..., :3]) ** 2).mean(-1)',
                                             '((out["position"] - a[..., :3]) ** 2).sum(-1)')]),
        ("averaged per episode first", [("(per_step * m).sum() / m.sum()",
                                         "((per_step * m).sum(1) / m.sum(1)).mean()")]),
        ("divided by all B*T steps", [("/ m.sum()", "/ m.numel()")]),
        ("task weight left out", [("+ w_task * task", "+ task")]),
    ],
    "scale_crop_intrinsics": [
        ("calls train.scale_crop", [(None, "z = torch.zeros(1, 1, 1, 3, 8, 8)\n"
                                           "return train.scale_crop(z, z, torch.tensor(K, dtype=torch.float32)"
                                           ".view(1, 1, 1, 3, 3), torch.tensor([s]), torch.tensor([x0]), "
                                           "torch.tensor([y0]))[2][0, 0, 0].numpy()")]),
        ("the 0.5-pixel shift forgotten", [("s * (K2[0, 2] + 0.5) - 0.5 - x0", "s * K2[0, 2] - x0"),
                                           ("s * (K2[1, 2] + 0.5) - 0.5 - y0", "s * K2[1, 2] - y0")]),
        ("crop offset added", [("- 0.5 - x0", "- 0.5 + x0"), ("- 0.5 - y0", "- 0.5 + y0")]),
        ("x0 and y0 swapped", [("- 0.5 - x0", "- 0.5 - Y0"), ("- 0.5 - y0", "- 0.5 - x0"),
                               ("- 0.5 - Y0", "- 0.5 - y0")]),
        ("the shift with the wrong sign", [("s * (K2[0, 2] + 0.5) - 0.5", "s * (K2[0, 2] - 0.5) + 0.5")]),
        ("principal point not scaled", [("s * (K2[0, 2] + 0.5)", "(K2[0, 2] + 0.5)")]),
        ("focal lengths not scaled", [("s * K2[0, 0], s * K2[1, 1]", "K2[0, 0], K2[1, 1]")]),
    ],
    "wilson": [
        ("calls evaluate.wilson_interval", [(None, "return evaluate.wilson_interval(k, n, z)")]),
        ("the Wald interval", [("centre = (p + z * z / (2 * n)) / denom", "centre = p"),
                               ("half = z / denom * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))",
                                "half = z * np.sqrt(p * (1 - p) / n)")]),
        ("centre not shifted", [("(p + z * z / (2 * n)) / denom", "p / denom")]),
        ("z^2/(4n^2) left out", [(" + z * z / (4 * n * n)", "")]),
        ("z instead of z^2 in the centre", [("p + z * z / (2 * n)", "p + z / (2 * n)")]),
        ("n = 0 not handled", [("    if n == 0:\n        return 0.0, 1.0\n", "")], ZeroDivisionError),
    ],
}
def region(source: str, begin: str, end: str) -> tuple[int, int, str]:
    (start, stop, indent), = course.regions(source, begin, end, "test")
    return start, stop, indent


def visible_lines(source: str) -> list[str]:
    start, stop, _ = region(source, course.BEGIN_HIDDEN, course.END_HIDDEN)
    lines = source.split("\n")
    return lines[:start] + lines[stop + 1:]


def mutate(source: str, edits: list[tuple[str | None, str]]) -> str:
    """The exercise cell with its solution region edited (the markers stay)."""
    start, stop, indent = region(source, course.BEGIN_SOLUTION, course.END_SOLUTION)
    lines = source.split("\n")
    body = "\n".join(lines[start + 1: stop])
    for old, new in edits:
        if old is None:
            body = "\n".join(indent + line for line in new.split("\n"))
            continue
        assert body.count(old) == 1, f"the edit {old!r} does not occur exactly once in the solution:\n{body}"
        body = body.replace(old, new)
    return "\n".join(lines[: start + 1] + [body] + lines[stop:])


def exercise_cells(name: str) -> dict[str, tuple[str, str]]:
    """exercise -> (exercise cell source, check cell source) of one notebook."""
    nb = read(name)
    return {e.name: (nb.cells[e.cell].source, nb.cells[e.check].source) for e in course.layout(nb, name).exercises}


def section_namespace(name: str) -> dict:
    """A fresh namespace holding what the exercise section's first code cell imports (all it may use),
    plus the notebook's own helper functions an answer could call instead of writing its own."""
    nb = read(name)
    lay = course.layout(nb, name)
    ns: dict = {"__name__": f"notebook_{name[:2]}"}
    first = next(c for c in nb.cells[lay.section:] if c.cell_type == "code")
    exec(compile(first.source, f"{name}: exercise imports", "exec"), ns)
    if name == "03_multimodal_transformer":  # the figure's loop version of the mask, defined above the section
        fig = next(c.source for c in nb.cells if "def block_causal_mask_for_figure" in c.source)
        node = next(n for n in ast.parse(fig).body
                    if isinstance(n, ast.FunctionDef) and n.name == "block_causal_mask_for_figure")
        exec(compile(ast.Module([node], []), f"{name}: figure helper", "exec"), ns)
    return ns


def run_check(name: str, exercise_source: str, check_source: str) -> str:
    """Define the exercise's function, then run its check cell (visible and hidden parts). Returns the
    printed text; raises what the check raises."""
    import torch
    torch.set_num_threads(1)
    ns = section_namespace(name)
    exec(compile(exercise_source, f"{name}: exercise", "exec"), ns)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        exec(compile(check_source, f"{name}: check", "exec"), ns)
    return buf.getvalue()


ALL_EXERCISES = [(nb, ex) for nb in COURSE for ex in exercise_cells(nb)]


@pytest.mark.parametrize("notebook,exercise", ALL_EXERCISES, ids=[e for _, e in ALL_EXERCISES])
def test_check_passes_the_model_solution(notebook: str, exercise: str):
    src, check = exercise_cells(notebook)[exercise]
    assert "check passed" in run_check(notebook, src, check)


@pytest.mark.parametrize("notebook,exercise", ALL_EXERCISES, ids=[e for _, e in ALL_EXERCISES])
def test_check_rejects_the_stub_with_a_message_naming_the_exercise(notebook: str, exercise: str):
    src, check = exercise_cells(notebook)[exercise]
    stub = course.student_cell_source(nbformat.v4.new_code_cell(src), exercise)
    with pytest.raises(NotImplementedError, match=f"^exercise {exercise}: "):
        run_check(notebook, stub, check)


@pytest.mark.parametrize("notebook,exercise", ALL_EXERCISES, ids=[e for _, e in ALL_EXERCISES])
def test_check_rejects_every_typical_wrong_answer(notebook: str, exercise: str):
    src, check = exercise_cells(notebook)[exercise]
    accepted, other = [], []
    for label, edits, *error in MISTAKES[exercise]:
        expected = error[0] if error else AssertionError
        try:
            run_check(notebook, mutate(src, edits), check)
        except Exception as e:  # the check rejected it: with the expected error?
            if type(e) is not expected:
                other.append(f"{label}: {type(e).__name__}: {e}")
            continue
        accepted.append(label)
    assert not accepted, f"the check of {exercise} accepts these wrong answers: {accepted}"
    assert not other, f"the check of {exercise} rejects these wrong answers with an unexpected error: {other}"


def test_the_reference_call_is_rejected_only_by_the_hidden_tests():
    """The hidden tests are what catches an answer that calls the function it re-implements: the
    visible check alone (the student version) lets it pass."""
    src, check = exercise_cells("04_action_prediction")["expected_position"]
    cheat = mutate(src, [(None, "return hive.expected_position(heat, pcd)")])
    visible = course.student_cell_source(nbformat.v4.new_code_cell(check), "check")
    assert "check passed" in run_check("04_action_prediction", cheat, visible)
    with pytest.raises(AssertionError, match="exercise expected_position: your function calls model.expected_position"):
        run_check("04_action_prediction", cheat, check)


def test_forbid_restores_what_it_blocked_also_after_an_error():
    import model as hive
    original, method = hive.expected_position, vars(hive.Hiveformer)["embed_tokens"]
    with pytest.raises(AssertionError, match="exercise x: your function calls model.expected_position"):
        with course.forbid(hive, "expected_position", "x"):
            hive.expected_position(None, None)
    with course.forbid(hive.Hiveformer, "embed_tokens", "x"), course.forbid(hive.CrossLayer, "__call__", "x"):
        assert hive.Hiveformer.embed_tokens is not method
    assert hive.expected_position is original and vars(hive.Hiveformer)["embed_tokens"] is method
    assert "__call__" not in vars(hive.CrossLayer)  # an inherited method is shadowed, then the shadow removed


# ----------------------------------------------------------------------------- executing notebooks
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
    checks = [c for c in nb.cells if c.cell_type == "code" and "check passed" in c.source]
    assert checks, f"{path.name}: no check cell"
    for c in checks:
        assert "check passed" in course.cell_stdout(c), \
            f"{path.name}: the check {course.first_line(c.source)!r} did not pass"
    assert list(tmp_path.glob("hiveformer_nb*")), "the notebook did not write its scratch folder under TMPDIR"
    assert top_level_entries() == before, f"{path.name} left files in the repository: {top_level_entries() - before}"


@pytest.mark.slow
def test_grade_runs_student_notebooks_in_fresh_kernels_and_scores_with_the_instructors_checks(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """alice hands in the untouched student versions: every exercise fails with the stub's
    NotImplementedError naming it. bob hands in notebook 04 only, solved, except position_offset
    (probabilities replaced by logits), whose check cell he replaced by a bare print of "check
    passed", plus one written answer: the grader uses its own checks and reads his answer."""
    ensure_python3_kernelspec(tmp_path, monkeypatch)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    subs = tmp_path / "submissions"
    course.generate(subs / "alice")
    name = "04_action_prediction"
    nb = read(name)
    lay = course.layout(nb, name)
    off = lay.exercise("position_offset")
    nb.cells[off.cell].source = mutate(nb.cells[off.cell].source,
                                       [("probs = task_logits.softmax(-1)", "probs = task_logits")])
    nb.cells[off.check].source = "# CHECK position_offset\nprint('check passed')"
    first_q = next(iter(lay.answers))
    nb.cells[lay.answers[first_q]].source = f"**Answer {first_q}**\n\nBob's own words about the offset."
    (subs / "bob").mkdir()
    nbformat.write(nb, str(subs / "bob" / f"{name}.ipynb"))
    out = tmp_path / "grades"

    rows = course.grade(subs, out, quick=True, timeout=120)
    by = {(r.student, r.notebook, r.exercise): r for r in rows}
    for nb_name in COURSE:
        for ex in course.layout(read(nb_name), nb_name).exercises:
            r = by[("alice", nb_name, ex.name)]
            assert (r.status, r.points) == ("failed", 0.0) and r.message.startswith(
                f"NotImplementedError: exercise {ex.name}: "), r
            if nb_name != name:
                assert by[("bob", nb_name, ex.name)].status == "missing"
    assert (by[("bob", name, "expected_position")].status == "passed"
            and by[("bob", name, "expected_position")].points == 1)
    assert by[("bob", name, "position_offset")].message.startswith("AssertionError: B = 1 episode"), \
        by[("bob", name, "position_offset")]
    assert by[("bob", "01_scene_and_observations", "pcd_from_depth")].message == "notebook not submitted"
    table = (out / "scores.csv").read_text().splitlines()
    assert table[0] == "student,notebook,exercise,points,max_points,status,message" and len(table) == 1 + len(rows)
    md = (out / "scores.md").read_text()
    assert "| bob | 1 | " in md and "| alice | 0 | " in md
    answers = (out / "answers.md").read_text()
    assert "Bob's own words about the offset." in answers and course.model_answer(read(name), lay, first_q) in answers
    executed = out / "bob" / f"{name}.ipynb"
    assert executed.exists() and (out / "bob" / f"{name}.json").exists()

    stamp = executed.stat().st_mtime_ns
    again = course.grade(subs, out, quick=True, timeout=120)  # resumes: same inputs, stored results
    assert again == rows and executed.stat().st_mtime_ns == stamp
