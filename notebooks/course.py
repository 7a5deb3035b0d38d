"""Hand the tutorials out as course assignments and grade them: student versions and a score table.

The committed notebooks in notebooks/ are the *solution* versions, the one source of both. Their
exercises and written questions are marked with nbgrader's region syntax (no nbgrader needed: this
file uses only nbformat and nbclient, which requirements.txt already pins; notebooks/README.md says
why):

  code cell      "# EXERCISE <name> [<n> points]: <task>"   (the points part is optional: 1 point)
                 ... the function to write ...
                     ### BEGIN SOLUTION
                     ... the model solution ...
                     ### END SOLUTION
                 -> student version: the region becomes
                     raise NotImplementedError("exercise <name>: <task>")
  code cell      "# CHECK <name>" ... ### BEGIN HIDDEN TESTS ... ### END HIDDEN TESTS ...
                 -> student version: the hidden region is removed (the visible rest stays); the cell
                    must print "check passed" when the exercise is right
  markdown cell  "**Answer <name>**" ... ### BEGIN SOLUTION ... ### END SOLUTION
                 -> student version: the region becomes "_Write your answer here._"
  markdown cell  "## Exercises": where the exercise section starts (`--quick` runs only the setup
                 cell and this section; its cells must not need the rest of the notebook)

Commands (run from the repository root):
  python notebooks/course.py list                              # the exercises and questions of each notebook
  python notebooks/course.py generate OUT                      # student notebooks into the folder OUT
  python notebooks/course.py grade SUBMISSIONS --out GRADES    # SUBMISSIONS/<student>/<notebook>.ipynb
        [--quick] [--full] [--timeout 300] [--force] [--source notebooks]

`grade` builds, for every student and notebook, the instructor's notebook with the student's exercise
cells (and answers) put in: every other cell, the checks with their hidden tests included, is the
instructor's, whatever the submission did to it. It executes it with nbclient in a fresh kernel
(cwd notebooks/, a scratch TMPDIR, HIVEFORMER_NOTEBOOK_FAST=1 unless --full, a per-cell timeout that
interrupts the cell and goes on), and scores each exercise by its check cell: passed (all its points)
when the check printed "check passed" without an error, failed (0) otherwise, with the error's first
line as the message. It writes GRADES/<student>/<notebook>.ipynb (the executed notebook, for feedback)
and <notebook>.json (its rows, with the hashes of the submission, the source and the options: a rerun
reuses them, so an interrupted grading resumes), then GRADES/scores.csv, scores.md (one row per student
x exercise, then the totals) and answers.md (each written answer next to the model answer, for
grading by hand). Every file is written atomically. Exit status 0 when grading ran, whatever the scores.

The checks call the project's own implementation on random inputs; their hidden tests also block the
function an exercise re-implements (`forbid`), so an answer that just calls it fails.

Differences from nbgrader, whose marker syntax this borrows: no gradebook database, course folder
layout or cell metadata (cells are found by their first line); the stub names its exercise; an
exercise scores all or nothing (its check passes or not); written answers are collected for grading
by hand, not scored. The paper sections each exercise covers are in notebooks/README.md.
"""
from __future__ import annotations

import contextlib
import copy
import csv
import hashlib
import io
import json
import os
import re
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, Iterator

import ipykernel.kernelspec
import nbformat
import tyro
from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel
from nbclient import NotebookClient
from nbclient.exceptions import DeadKernelError

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root: the project's modules
import sim  # noqa: E402  (its one atomic writer and command-line parser)

HERE = Path(__file__).resolve().parent  # notebooks/
VERSION = 1  # of the grading procedure: part of each cached result's key

BEGIN_SOLUTION, END_SOLUTION = "### BEGIN SOLUTION", "### END SOLUTION"
BEGIN_HIDDEN, END_HIDDEN = "### BEGIN HIDDEN TESTS", "### END HIDDEN TESTS"
EXERCISE_RE = re.compile(r"^# EXERCISE (?P<name>[A-Za-z_][A-Za-z0-9_]*)"
                         r"(?: \[(?P<points>\d+) points?\])?: (?P<task>.+)$")
CHECK_RE = re.compile(r"^# CHECK (?P<name>[A-Za-z_][A-Za-z0-9_]*)\b")
ANSWER_RE = re.compile(r"^\*\*Answer (?P<name>[A-Za-z_][A-Za-z0-9_]*)\*\*")
SECTION_RE = re.compile(r"^## Exercises\b")
ANSWER_STUB = "_Write your answer here._"
PASSED = "check passed"


class CourseError(ValueError):
    """A notebook or a submission folder that the tool cannot use; the message names the file and cell."""


# ----------------------------------------------------------------------------- parsing
@dataclass
class Exercise:
    name: str
    points: int
    task: str
    cell: int  # index of the exercise cell
    check: int = -1  # index of its check cell


@dataclass
class Layout:
    """Where the marked cells of one notebook are."""
    path: str
    exercises: list[Exercise] = field(default_factory=list)
    answers: dict[str, int] = field(default_factory=dict)  # question name -> answer cell index
    section: int = -1  # index of the "## Exercises" markdown cell, -1 if none

    def exercise(self, name: str) -> Exercise:
        return next(e for e in self.exercises if e.name == name)


def first_line(source: str) -> str:
    return source.lstrip("\n").split("\n", 1)[0].rstrip()


def regions(source: str, begin: str, end: str, where: str) -> list[tuple[int, int, str]]:
    """(line of begin, line of end, indentation of the begin line) of each marked region; the markers
    stand alone on their lines, regions neither nest nor stay open. `where` names the cell in errors."""
    found, start, indent = [], None, ""
    for i, line in enumerate(source.split("\n")):
        text = line.strip()
        if text == begin:
            if start is not None:
                raise CourseError(f"{where}, line {i + 1}: {begin!r} inside the region opened on line {start + 1}")
            start, indent = i, line[: len(line) - len(line.lstrip())]
        elif text == end:
            if start is None:
                raise CourseError(f"{where}, line {i + 1}: {end!r} without {begin!r} before it")
            found.append((start, i, indent))
            start = None
        elif begin.split()[-1] in text and text.startswith("###"):
            raise CourseError(f"{where}, line {i + 1}: {text!r} is not a marker this tool knows ({begin!r} / {end!r})")
    if start is not None:
        raise CourseError(f"{where}, line {start + 1}: {begin!r} is never closed by {end!r}")
    return found


def replace_regions(source: str, begin: str, end: str, where: str, replacement: Callable[[str], list[str]]) -> str:
    """The source with each region (markers included) replaced by replacement(indent) lines."""
    lines = source.split("\n")
    for start, stop, indent in reversed(regions(source, begin, end, where)):
        lines[start: stop + 1] = replacement(indent)
    return "\n".join(lines)


def layout(nb: nbformat.NotebookNode, path: str | Path) -> Layout:
    """Find and validate the marked cells: unique names, one check cell after each exercise, solution
    regions only in exercise and answer cells, hidden tests only in check cells."""
    out = Layout(str(path))
    checks: dict[str, int] = {}
    for i, cell in enumerate(nb.cells):
        where = f"{Path(path).name}, cell {i}"
        head = first_line(cell.source)
        sol = regions(cell.source, BEGIN_SOLUTION, END_SOLUTION, where)
        hidden = regions(cell.source, BEGIN_HIDDEN, END_HIDDEN, where)
        if cell.cell_type == "markdown" and SECTION_RE.match(head):
            if out.section >= 0:
                raise CourseError(f"{where}: a second '## Exercises' heading (the first is cell {out.section})")
            out.section = i
        m_ex = EXERCISE_RE.match(head) if cell.cell_type == "code" else None
        m_ck = CHECK_RE.match(head) if cell.cell_type == "code" else None
        m_an = ANSWER_RE.match(head) if cell.cell_type == "markdown" else None
        if cell.cell_type == "code" and head.startswith("# EXERCISE") and not m_ex:
            raise CourseError(f"{where}: {head!r} does not read '# EXERCISE <name> [<n> points]: <task>'")
        if hidden and not m_ck:
            raise CourseError(f"{where}: hidden tests outside a '# CHECK <name>' cell")
        if sol and not (m_ex or m_an):
            raise CourseError(f"{where}: a solution region outside an '# EXERCISE' or '**Answer <name>**' cell")
        if (m_ex or m_an) and not sol:
            raise CourseError(f"{where}: {head!r} has no {BEGIN_SOLUTION!r} region (a student version? the source "
                              f"must be the solution notebooks)")
        if m_ex:
            name = m_ex["name"]
            if any(e.name == name for e in out.exercises):
                raise CourseError(f"{where}: exercise {name!r} is defined twice")
            out.exercises.append(Exercise(name, int(m_ex["points"] or 1), m_ex["task"].strip(), i))
        elif m_ck:
            name = m_ck["name"]
            ex = next((e for e in out.exercises if e.name == name), None)
            if ex is None:
                raise CourseError(f"{where}: check {name!r} comes before (or without) its '# EXERCISE {name}' cell")
            if name in checks:
                raise CourseError(f"{where}: exercise {name!r} has a second check (the first is cell {checks[name]})")
            if PASSED not in cell.source:
                raise CourseError(f"{where}: check {name!r} never prints {PASSED!r}")
            checks[name], ex.check = i, i
        elif m_an:
            name = m_an["name"]
            if name in out.answers:
                raise CourseError(f"{where}: answer {name!r} appears twice")
            out.answers[name] = i
    for ex in out.exercises:
        if ex.check < 0:
            raise CourseError(f"{Path(path).name}: exercise {ex.name!r} (cell {ex.cell}) has no "
                              f"'# CHECK {ex.name}' cell")
    if out.exercises and out.section < 0:
        raise CourseError(f"{Path(path).name}: exercises but no '## Exercises' heading before them")
    if (out.section >= 0
            and min([e.cell for e in out.exercises] + list(out.answers.values()), default=out.section) < out.section):
        raise CourseError(f"{Path(path).name}: an exercise or answer comes before the '## Exercises' heading "
                          f"(cell {out.section})")
    return out


def stub_line(ex_name: str, task: str, indent: str) -> str:
    return f"{indent}raise NotImplementedError({('exercise ' + ex_name + ': ' + task)!r})"


def student_cell_source(cell: nbformat.NotebookNode, where: str) -> str:
    """One cell of the student version: solutions -> stubs, hidden tests removed."""
    head = first_line(cell.source)
    if cell.cell_type == "code":
        m = EXERCISE_RE.match(head)
        src = cell.source
        if m:
            src = replace_regions(src, BEGIN_SOLUTION, END_SOLUTION, where,
                                  lambda indent: [stub_line(m["name"], m["task"].strip(), indent)])
        src = replace_regions(src, BEGIN_HIDDEN, END_HIDDEN, where, lambda indent: [])
        return src
    if cell.cell_type == "markdown" and ANSWER_RE.match(head):
        return replace_regions(cell.source, BEGIN_SOLUTION, END_SOLUTION, where, lambda indent: [ANSWER_STUB])
    return cell.source


def python_source(source: str) -> str:
    """A cell's source as Python: IPython's own transformation of magics (%..., !...) when there are any."""
    if not any(line.lstrip().startswith(("%", "!")) for line in source.split("\n")):
        return source
    from IPython.core.inputtransformer2 import TransformerManager
    return TransformerManager().transform_cell(source)


def student_version(nb: nbformat.NotebookNode, path: str | Path) -> nbformat.NotebookNode:
    """The notebook handed out: stubs for solutions, no hidden tests, no outputs. Every code cell of it
    compiles (checked, so that a marker placed mid-statement is caught here, not by the students)."""
    layout(nb, path)
    out = copy.deepcopy(nb)
    for i, cell in enumerate(out.cells):
        where = f"{Path(path).name}, cell {i}"
        cell.source = student_cell_source(cell, where)
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
            try:
                compile(python_source(cell.source), where, "exec")
            except SyntaxError as e:
                raise CourseError(f"{where}: the student version does not compile ({e.msg}, line {e.lineno}); "
                                  f"check where its markers stand") from e
    return out


# ----------------------------------------------------------------------------- files
def read_notebook(path: Path) -> nbformat.NotebookNode:
    try:
        return nbformat.read(str(path), as_version=4)
    except Exception as e:  # JSON errors, schema errors, unreadable files: name the file
        raise CourseError(f"{path}: not a readable notebook ({type(e).__name__}: {e})") from e


def marked_notebooks(source: Path) -> list[tuple[Path, nbformat.NotebookNode, Layout]]:
    """The notebooks of `source` that have at least one exercise or question, in name order."""
    if not source.is_dir():
        raise CourseError(f"--source {source}: not a folder")
    found = []
    for path in sorted(source.glob("*.ipynb")):
        nb = read_notebook(path)
        lay = layout(nb, path)
        if lay.exercises or lay.answers:
            found.append((path, nb, lay))
    if not found:
        raise CourseError(f"{source}: no notebook with '# EXERCISE' or '**Answer' cells")
    return found


def generate(out_dir: Path, source: Path = HERE) -> list[Path]:
    """Write the student version of every marked notebook of `source` into out_dir; returns the paths.
    Notebooks without exercises are not handed out (listed on stderr)."""
    out_dir, source = Path(out_dir), Path(source)
    if out_dir.resolve() == source.resolve():
        raise CourseError(f"{out_dir}: is the source folder; the student versions would overwrite the solutions")
    written = []
    marked = marked_notebooks(source)
    names = {p.name for p, _, _ in marked}
    for path in sorted(source.glob("*.ipynb")):
        if path.name not in names:
            print(f"{path.name}: no exercises marked, not handed out", file=sys.stderr)
    for path, nb, _ in marked:
        target = out_dir / path.name
        sim.write_text(target, nbformat.writes(student_version(nb, path)) + "\n")
        written.append(target)
    return written


# ----------------------------------------------------------------------------- the check helper
@contextlib.contextmanager
def forbid(owner: Any, name: str, exercise: str) -> Iterator[None]:
    """Within the block, owner.name (a module function or a class's method) raises an AssertionError
    that names the exercise: the hidden tests wrap the student's function in it, so that an answer
    which calls the very function it is meant to write fails. owner may also be a namespace dict (a
    notebook's globals, `fn.__globals__`); a name it lacks is then nothing to block."""
    if isinstance(owner, dict):
        if name not in owner:
            yield
            return
        original = owner[name]

        def blocked_name(*args: Any, **kwargs: Any) -> Any:
            raise AssertionError(f"exercise {exercise}: your function calls the notebook's {name}; write it yourself")

        owner[name] = blocked_name
        try:
            yield
        finally:
            owner[name] = original
        return
    if not hasattr(owner, name):
        raise AttributeError(f"forbid: {owner!r} has no attribute {name!r}")
    own = name in vars(owner)  # a method inherited by a class is shadowed, then the shadow removed
    original = vars(owner)[name] if own else None
    label = f"{getattr(owner, '__name__', type(owner).__name__)}.{name}"

    def blocked(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError(f"exercise {exercise}: your function calls {label}, the function this exercise asks "
                             f"you to write; compute it from the formula instead")

    setattr(owner, name, blocked)
    try:
        yield
    finally:
        if own:
            setattr(owner, name, original)
        else:
            delattr(owner, name)


# ----------------------------------------------------------------------------- grading
@dataclass
class Row:
    student: str
    notebook: str
    exercise: str
    points: float
    max_points: int
    status: str  # passed | failed | missing | timeout | not run
    message: str = ""


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def students_in(submissions: Path) -> list[Path]:
    if not submissions.is_dir():
        raise CourseError(f"{submissions}: not a folder (expected SUBMISSIONS/<student>/<notebook>.ipynb)")
    folders = sorted(p for p in submissions.iterdir() if p.is_dir() and not p.name.startswith("."))
    loose = sorted(p.name for p in submissions.glob("*.ipynb"))
    if loose:
        raise CourseError(f"{submissions}: notebooks {loose} lie directly in it; put each student's notebooks in a "
                          f"folder named after the student (SUBMISSIONS/<student>/<notebook>.ipynb)")
    if not folders:
        raise CourseError(f"{submissions}: no student folders")
    return folders


def merged_notebook(source_nb: nbformat.NotebookNode, lay: Layout, submitted: nbformat.NotebookNode | None,
                    quick: bool) -> tuple[nbformat.NotebookNode, dict[str, str], dict[str, str]]:
    """The instructor's notebook with the student's exercise cells and answers in it.
    Returns (notebook, {exercise: why it is missing}, {question: the student's answer text})."""
    nb = copy.deepcopy(source_nb)
    theirs_code: dict[str, str] = {}
    theirs_answer: dict[str, str] = {}
    for cell in (submitted.cells if submitted is not None else []):
        head = first_line(cell.source)
        m = EXERCISE_RE.match(head) if cell.cell_type == "code" else None
        if m and m["name"] not in theirs_code:
            theirs_code[m["name"]] = cell.source
        m = ANSWER_RE.match(head) if cell.cell_type == "markdown" else None
        if m and m["name"] not in theirs_answer:
            theirs_answer[m["name"]] = cell.source
    missing: dict[str, str] = {}
    for ex in lay.exercises:
        cell = nb.cells[ex.cell]
        if submitted is None:
            missing[ex.name] = "notebook not submitted"
        elif ex.name not in theirs_code:
            missing[ex.name] = f"no cell starting with '# EXERCISE {ex.name}' in the submission"
        if ex.name in missing:  # the stub stands in, so the check fails
            cell.source = student_cell_source(cell, f"{lay.path}, cell {ex.cell}")
        else:
            cell.source = theirs_code[ex.name]
    answers: dict[str, str] = {}
    for name, i in lay.answers.items():
        text = theirs_answer.get(name, "")
        body = text.split("\n", 1)[1].strip() if "\n" in text else ""
        answers[name] = "" if body == ANSWER_STUB else body
        nb.cells[i].source = text if text else f"**Answer {name}** (not submitted)"
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    if quick:
        first_code = next(i for i, c in enumerate(nb.cells) if c.cell_type == "code")
        keep = {first_code} | set(range(lay.section, len(nb.cells)))
        nb.cells = [c for i, c in enumerate(nb.cells) if i in keep]
    return nb, missing, answers


def cell_error(cell: nbformat.NotebookNode) -> dict[str, str] | None:
    for o in cell.get("outputs", []):
        if o.get("output_type") == "error":
            return {"ename": o.get("ename", ""), "evalue": o.get("evalue", "")}
    return None


def cell_stdout(cell: nbformat.NotebookNode) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("output_type") == "stream")


def one_line(text: str, limit: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def kernel_env(scratch: Path, full: bool) -> dict[str, str]:
    env = dict(os.environ)
    sim.set_default_mujoco_gl(environ=env)  # egl on Linux only: MuJoCo rejects it on macOS and Windows
    env.update({"TMPDIR": str(scratch), "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"})
    if full:
        env.pop("HIVEFORMER_NOTEBOOK_FAST", None)
    else:
        env["HIVEFORMER_NOTEBOOK_FAST"] = "1"
    return env


def execute(nb: nbformat.NotebookNode, cwd: Path, timeout: int, full: bool, kernel_name: str) -> str:
    """Run every cell in a fresh kernel, going on after errors and timeouts. Returns '' or why the run
    stopped early (the kernel died)."""
    with tempfile.TemporaryDirectory(prefix="hiveformer_grade_") as scratch:
        client = NotebookClient(nb, kernel_name=kernel_name, timeout=timeout, startup_timeout=120, allow_errors=True,
                                interrupt_on_timeout=True, resources={"metadata": {"path": str(cwd)}})
        try:
            client.execute(env=kernel_env(Path(scratch), full))
        except DeadKernelError as e:
            return f"the kernel died ({one_line(e, 120)})"
    return ""


def score(lay: Layout, nb: nbformat.NotebookNode, quick: bool, missing: dict[str, str], stopped: str,
          student: str, notebook: str, timeout: int) -> list[Row]:
    """One row per exercise from the executed merged notebook (cells found again by their first line)."""
    by_head = {first_line(c.source): c for c in nb.cells if c.cell_type == "code"}
    rows = []
    for ex in lay.exercises:
        ex_cell = next((c for c in nb.cells if c.cell_type == "code" and (m := EXERCISE_RE.match(first_line(c.source)))
                        and m["name"] == ex.name), None)
        check_cell = next((c for h, c in by_head.items() if (m := CHECK_RE.match(h)) and m["name"] == ex.name), None)
        row = Row(student, notebook, ex.name, 0.0, ex.points, "failed")
        err = None if check_cell is None else cell_error(check_cell)
        ex_err = None if ex_cell is None else cell_error(ex_cell)
        ran = check_cell is not None and (check_cell.get("execution_count") is not None or check_cell.get("outputs"))
        if ex.name in missing:
            row.status, row.message = "missing", missing[ex.name]
        elif not ran:
            row.status, row.message = "not run", stopped or "the check cell did not run"
        elif err and err["ename"] == "KeyboardInterrupt":
            row.status, row.message = "timeout", f"a cell ran past the {timeout} s limit and was interrupted"
        elif ex_err:
            row.message = one_line(f"the exercise cell raised {ex_err['ename']}: {ex_err['evalue']}")
        elif err:
            row.message = one_line(f"{err['ename']}: {err['evalue']}")
        elif PASSED not in cell_stdout(check_cell):
            row.message = f"the check did not print {PASSED!r}"
        else:
            row.points, row.status = float(ex.points), "passed"
        rows.append(row)
    return rows


def grade_one(student: Path, path: Path, source_nb: nbformat.NotebookNode, lay: Layout, out: Path, *, quick: bool,
              full: bool, timeout: int, force: bool, kernel_name: str) -> tuple[list[Row], dict[str, str]]:
    """Grade one student's notebook (or reuse the stored result of the same inputs)."""
    sub_path = student / path.name
    sub_bytes = sub_path.read_bytes() if sub_path.exists() else b""
    key = {"version": VERSION, "submission": sha256(sub_bytes), "source": sha256(path.read_bytes()),
           "quick": quick, "full": full, "timeout": timeout}
    record = out / student.name / f"{path.stem}.json"
    if record.exists() and not force:
        try:
            stored = json.loads(record.read_text())
            if stored.get("key") == key:
                return [Row(**r) for r in stored["rows"]], stored["answers"]
        except (json.JSONDecodeError, KeyError, TypeError):
            pass  # unreadable or older record: grade again
    submitted = read_notebook(sub_path) if sub_path.exists() else None
    nb, missing, answers = merged_notebook(source_nb, lay, submitted, quick)
    stopped = ""
    if submitted is not None:
        t0 = time.perf_counter()
        stopped = execute(nb, path.parent, timeout, full, kernel_name)
        print(f"{student.name}/{path.name}: executed in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        sim.write_text(out / student.name / path.name, nbformat.writes(nb) + "\n")
    rows = score(lay, nb, quick, missing, stopped, student.name, path.stem, timeout)
    sim.write_text(record, json.dumps({"key": key, "rows": [asdict(r) for r in rows], "answers": answers},
                                      indent=1) + "\n")
    return rows, answers


def markdown_scores(rows: list[Row]) -> str:
    esc = lambda s: str(s).replace("|", "\\|")
    lines = ["# Scores", "", "| student | notebook | exercise | points | of | status | message |",
             "| --- | --- | --- | ---: | ---: | --- | --- |"]
    lines += [f"| {esc(r.student)} | {esc(r.notebook)} | {esc(r.exercise)} | {r.points:g} | {r.max_points} | "
              f"{r.status} | {esc(r.message)} |" for r in rows]
    lines += ["", "## Totals", "", "| student | points | of |", "| --- | ---: | ---: |"]
    for s in sorted({r.student for r in rows}):
        mine = [r for r in rows if r.student == s]
        lines.append(f"| {esc(s)} | {sum(r.points for r in mine):g} | {sum(r.max_points for r in mine)} |")
    return "\n".join(lines) + "\n"


def csv_scores(rows: list[Row]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["student", "notebook", "exercise", "points", "max_points", "status", "message"])
    for r in rows:
        writer.writerow([r.student, r.notebook, r.exercise, f"{r.points:g}", r.max_points, r.status, r.message])
    return buf.getvalue()


def model_answer(nb: nbformat.NotebookNode, lay: Layout, name: str) -> str:
    src = nb.cells[lay.answers[name]].source.split("\n")
    (start, stop, _), = regions(nb.cells[lay.answers[name]].source, BEGIN_SOLUTION, END_SOLUTION, name)
    return "\n".join(src[start + 1: stop]).strip()


def question_text(nb: nbformat.NotebookNode, answer_cell: int) -> str:
    for i in range(answer_cell - 1, -1, -1):
        if nb.cells[i].cell_type == "markdown":
            return nb.cells[i].source.strip()
    return ""


def grade(submissions: Path, out: Path, source: Path = HERE, *, quick: bool = False, full: bool = False,
          timeout: int = 300, force: bool = False, kernel_name: str = "python3") -> list[Row]:
    """Grade SUBMISSIONS/<student>/<notebook>.ipynb against the marked notebooks of `source`; writes
    out/scores.csv, out/scores.md, out/answers.md and per-student results. Returns the rows."""
    submissions, out, source = Path(submissions), Path(out), Path(source)
    marked = marked_notebooks(source)
    known = {p.name for p, _, _ in marked}
    rows: list[Row] = []
    answers_md = ["# Written answers", "", "Each student's answer next to the model answer, to grade by hand.", ""]
    for student in students_in(submissions):
        extra = sorted(p.name for p in student.glob("*.ipynb") if p.name not in known)
        if extra:
            print(f"{student.name}: {extra} are not notebooks of {source}; ignored", file=sys.stderr)
        for path, nb, lay in marked:
            got, answers = grade_one(student, path, nb, lay, out, quick=quick, full=full, timeout=timeout,
                                     force=force, kernel_name=kernel_name)
            rows += got
            for name in lay.answers:
                answers_md += [f"## {student.name} · {path.stem} · {name}", "",
                               question_text(nb, lay.answers[name]), "",
                               "**Student:**", "", answers.get(name) or "_(no answer)_", "",
                               "**Model answer:**", "", model_answer(nb, lay, name), ""]
    sim.write_text(out / "scores.csv", csv_scores(rows))
    sim.write_text(out / "scores.md", markdown_scores(rows))
    sim.write_text(out / "answers.md", "\n".join(answers_md) + "\n")
    return rows


# ----------------------------------------------------------------------------- command line
def ensure_kernel(name: str) -> None:
    """When jupyter knows no kernel `name`, install ipykernel's spec for this interpreter into a
    temporary JUPYTER_PATH entry (what a bare pip install lacks)."""
    try:
        KernelSpecManager().get_kernel_spec(name)
    except NoSuchKernel:
        prefix = Path(tempfile.mkdtemp(prefix="hiveformer_kernel_"))
        ipykernel.kernelspec.install(kernel_name=name, prefix=str(prefix))
        os.environ["JUPYTER_PATH"] = os.pathsep.join(filter(None, [str(prefix / "share" / "jupyter"),
                                                                   os.environ.get("JUPYTER_PATH")]))


@dataclass
class ListCommand:
    """the exercises and written questions of each notebook"""


@dataclass
class GenerateCommand:
    """write the student notebooks into a folder"""
    out: tyro.conf.Positional[Path]  # folder for the student notebooks (not the source folder)


@dataclass
class GradeCommand:
    """grade SUBMISSIONS/<student>/<notebook>.ipynb into a score table"""
    submissions: tyro.conf.Positional[Path]  # one folder per student, holding their notebooks
    out: Path  # folder for scores.csv, scores.md, answers.md and feedback
    timeout: int = 300  # seconds per cell before it is interrupted
    quick: bool = False  # run only the setup cell and the '## Exercises' section
    full: bool = False  # normal sizes instead of HIVEFORMER_NOTEBOOK_FAST=1
    force: bool = False  # grade again even where a stored result matches
    kernel: str = "python3"  # jupyter kernel name


@dataclass
class CourseCLI:
    """course.py's command line (sim.parse_cli, as every program of the project): options, then a command."""
    command: tyro.conf.OmitSubcommandPrefixes[
        Annotated[ListCommand, tyro.conf.subcommand("list")]
        | Annotated[GenerateCommand, tyro.conf.subcommand("generate")]
        | Annotated[GradeCommand, tyro.conf.subcommand("grade")]]  # what to do
    source: Path = HERE  # folder of the solution notebooks


def main(argv: list[str] | None = None) -> int:
    """notebooks/README.md, 'Teaching with the notebooks', has the whole procedure."""
    args, _ = sim.parse_cli(CourseCLI, argv, "course.py", __doc__.split("\n\n")[0])
    cmd = args.command
    try:
        if isinstance(cmd, ListCommand):
            for path, nb, lay in marked_notebooks(args.source):
                print(f"{path.name}: {sum(e.points for e in lay.exercises)} points")
                for e in lay.exercises:
                    print(f"  exercise {e.name} [{e.points}]: {e.task}")
                for name in lay.answers:
                    print(f"  question {name}")
        elif isinstance(cmd, GenerateCommand):
            for p in generate(cmd.out, args.source):
                print(p)
        else:
            ensure_kernel(cmd.kernel)
            rows = grade(cmd.submissions, cmd.out, args.source, quick=cmd.quick, full=cmd.full,
                         timeout=cmd.timeout, force=cmd.force, kernel_name=cmd.kernel)
            print(markdown_scores(rows).split("## Totals", 1)[1].strip())
            print(f"\n{cmd.out / 'scores.csv'}, {cmd.out / 'scores.md'}, {cmd.out / 'answers.md'}")
    except CourseError as e:
        print(f"course.py: error: {e}", file=sys.stderr)
        return sim.USER_ERROR_STATUS
    return 0


if __name__ == "__main__":
    sys.exit(main())
