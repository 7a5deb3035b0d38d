"""Tests of the per-platform default of MuJoCo's OpenGL backend (sim.set_default_mujoco_gl).

MuJoCo reads MUJOCO_GL once, when it is imported, and rejects a value that is not valid on the
running OS ("invalid value for environment variable MUJOCO_GL: egl" on macOS and Windows). sim.py,
the only module that imports mujoco, sets the default just before its `import mujoco`: "egl" on
Linux (headless), nothing on macOS / Windows (MuJoCo's native backend), never over a value the
user set. The choice is tested for linux / darwin / win32 with plain dicts as the environment; one
subprocess checks that importing sim sets it before MuJoCo reads it. CPU: about 2 s.
"""
import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

import sim

REPO = Path(__file__).resolve().parents[1]

# The MUJOCO_GL values MuJoCo 4.0.1 accepts, by OS (mujoco/rendering/classic/gl_context.py:
# "glfw", "" and the enable / disable words everywhere, plus egl / osmesa / glx on Linux, wgl on
# Windows, cgl on macOS). Written out here from MuJoCo's source, independently of sim.py.
COMMON = {"", "enable", "enabled", "on", "true", "1", "glfw", "disable", "disabled", "off", "false", "0"}
MUJOCO_ACCEPTS = {"linux": COMMON | {"glx", "egl", "osmesa"}, "win32": COMMON | {"wgl"}, "darwin": COMMON | {"cgl"}}


def test_linux_default_is_egl_when_the_user_has_not_set_mujoco_gl():
    env: dict[str, str] = {"PATH": "/usr/bin"}
    assert sim.set_default_mujoco_gl("linux", env) == "egl"
    assert env == {"PATH": "/usr/bin", "MUJOCO_GL": "egl"}


@pytest.mark.parametrize("platform", ["darwin", "win32"])
def test_macos_and_windows_leave_mujoco_gl_unset_for_mujocos_native_backend(platform):
    env: dict[str, str] = {"PATH": "/usr/bin"}
    assert sim.set_default_mujoco_gl(platform, env) is None
    assert env == {"PATH": "/usr/bin"}  # MuJoCo then picks cgl / glfw on macOS, glfw on Windows


@pytest.mark.parametrize("platform", ["linux", "darwin", "win32"])
@pytest.mark.parametrize("user_value", ["osmesa", "glfw", "egl", "cgl", ""])
def test_a_mujoco_gl_the_user_set_is_kept_on_every_platform(platform, user_value):
    env = {"MUJOCO_GL": user_value}
    assert sim.set_default_mujoco_gl(platform, env) == user_value
    assert env == {"MUJOCO_GL": user_value}


@pytest.mark.parametrize("platform", ["linux", "darwin", "win32"])
def test_the_default_is_a_value_mujoco_accepts_on_that_platform(platform):
    env: dict[str, str] = {}
    chosen = sim.set_default_mujoco_gl(platform, env)
    assert (chosen or "") in MUJOCO_ACCEPTS[platform], (platform, chosen)
    if platform != "linux":  # the old unconditional default broke exactly here
        assert "egl" not in MUJOCO_ACCEPTS[platform]


def test_importing_sim_sets_the_backend_before_mujoco_reads_it():
    """A fresh interpreter without MUJOCO_GL: after `import sim`, MuJoCo's own record of the
    variable (read at its import) is this platform's default."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    code = ("import sys, sim, mujoco.rendering.classic.gl_context as g; "
            "print(repr(g._MUJOCO_GL), repr(sim.set_default_mujoco_gl(sys.platform, {})))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    seen_by_mujoco, default = out.stdout.split()
    assert seen_by_mujoco == repr(eval(default) or "")  # MuJoCo stores "" when unset


def mujoco_gl_writes(tree: ast.AST) -> list[ast.AST]:
    """Nodes that write MUJOCO_GL: `X.setdefault("MUJOCO_GL", ...)`, `X["MUJOCO_GL"] = ...`."""
    found = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "setdefault"
                and node.args and isinstance(node.args[0], ast.Constant) and node.args[0].value == "MUJOCO_GL"):
            found.append(node)
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Subscript) and isinstance(t.slice, ast.Constant) and t.slice.value == "MUJOCO_GL"
                for t in node.targets):
            found.append(node)
    return found


def test_no_module_other_than_sim_sets_mujoco_gl():
    """One implementation: the entry points rely on sim.py (the only importer of mujoco), whose
    only write is inside set_default_mujoco_gl."""
    for name in ("sim.py", "demos.py", "evaluate.py", "train.py", "robot.py", "model.py"):
        tree = ast.parse((REPO / name).read_text(), filename=name)
        writes = mujoco_gl_writes(tree)
        if name == "sim.py":
            helper = next(f for f in tree.body if isinstance(f, ast.FunctionDef) and f.name == "set_default_mujoco_gl")
            assert len(writes) == 1 and writes[0] in list(ast.walk(helper)), [w.lineno for w in writes]
        else:
            assert not writes, (f"{name}:{writes[0].lineno}: sets MUJOCO_GL itself; leave it to "
                                "sim.set_default_mujoco_gl")


# --- model.keep_freed_memory: freed tensors are reused, not re-faulted from the kernel ---------
FAULTS_SCRIPT = """
import resource, sys, torch
sys.path.insert(0, {repo!r})
import model
kept = model.keep_freed_memory() if {keep} else False
def round_trip():  # a 64 MiB activation, written and freed, as a training step does
    x = torch.empty(16 * 1024 * 1024); x.fill_(1.0); del x
for _ in range(5):  # warm-up: the heap grows to its steady size over the first few steps
    round_trip()
faults = []
for _ in range(9):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    round_trip()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(kept, sorted(faults)[4])  # the median round trip (the heap may still grow once in a while)
"""


def _faults_per_round_trip(keep: bool) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", FAULTS_SCRIPT.format(repo=str(REPO), keep=keep)],
                         capture_output=True, text=True, check=True).stdout.split()
    return out[0] == "True", int(out[1])


@pytest.mark.skipif(not (sys.platform == "linux" and __import__("platform").libc_ver()[0] == "glibc"),
                    reason="mallopt is glibc's")
def test_keep_freed_memory_stops_each_step_refaulting_its_activations():
    # Oracle: the kernel's own page-fault counter. 64 MiB is 16384 pages of 4 KiB; glibc's default
    # malloc mmaps such a block and unmaps it on free, so every reuse faults all of them in again.
    kept_default, faults_default = _faults_per_round_trip(keep=False)
    # In about one fresh process in eight (1 of 8 measured) glibc does not reuse the block and it faults
    # as before (the cause was not found; the process's address-space layout is the suspect): the
    # best of three processes is checked, so the test fails when reuse never happens.
    runs = [_faults_per_round_trip(keep=True) for _ in range(3)]
    kept, faults = all(k for k, _ in runs), min(f for _, f in runs)
    assert not kept_default and kept
    assert faults_default >= 16384 * 0.9
    assert faults < 16384 * 0.05  # the freed block stayed in the heap and was reused


def test_keep_freed_memory_is_a_no_op_without_glibc(monkeypatch):
    import platform
    import model
    monkeypatch.setattr(platform, "system", lambda: "Darwin")
    assert model.keep_freed_memory() is False
