"""train.py / evaluate.py under a careless user and a kill -9 (issue #14): every user error ends in
one "PROG: error: ..." line naming the value (exit status 2, tracebacks only with --debug), and
--resume after a kill leaves clean logs, a consistent config.json and no stale temporary files.

Budget: about 40 s on 2 CPU cores: two tiny runs (test_train.py's TINY arguments, 4 iterations)
on one small generated dataset, one resume, two short subprocesses, a policy load.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import demos
import evaluate
import train
from test_train import TINY

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")


def tiny_run(out: Path, data_root: Path, *extra: str) -> Path:
    return train.main([*TINY, "--data-root", str(data_root), "--out", str(out), "--eval-episodes", "0", *extra])


@pytest.fixture(scope="module")
def run_a(tmp_path_factory, data_root) -> Path:
    """4 uninterrupted iterations (checkpoints at 2 and 4)."""
    return tiny_run(tmp_path_factory.mktemp("a") / "run", data_root)


def dead_pid() -> int:
    """The id of a process that has exited."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def one_error_line(capsys, call, prog: str) -> str:
    """call() must exit with status 2 after printing exactly one 'PROG: error: ...' line to stderr."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        call()
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2, e.value.code
    assert len(err) == 1 and err[0].startswith(f"{prog}: error: "), err
    assert str(e.value) == err[0]
    return err[0]


# --- resume after a kill -------------------------------------------------------------------------

def test_resume_after_a_kill_logs_every_iteration_once_and_removes_stale_temp_files(tmp_path, data_root, run_a, capsys):
    """The disk as a kill -9 leaves it after iteration 3 of 4: checkpoint 2, metrics lines 1..3 and
    half of line 4, the temporary files of the checkpoint-4 write. The resume logs 3 and 4 once
    (losses equal to the uninterrupted run's) and deletes the dead writer's temporary files only."""
    run = tiny_run(tmp_path / "b", data_root, "--stop-after", "2")
    metrics = run / "metrics.jsonl"
    lines = metrics.read_text().splitlines()
    assert [json.loads(s)["iteration"] for s in lines] == [1, 2]
    third = dict(json.loads(lines[-1]), iteration=3)
    with open(metrics, "a") as fh:
        fh.write(json.dumps(third) + "\n" + '{"iteration": 4, "lo')  # the kill cut line 4 short
    gone = dead_pid()
    stale = [run / f".weights_00000004.safetensors.{gone}.tmp", run / f".checkpoint.json.{gone}.tmp",
             run / "videos" / f".seen_push_buttons_00.gif.{gone}.tmp"]
    live = run / f".results.json.{os.getppid()}.tmp"  # a writer that is still running: left alone
    (run / "videos").mkdir()
    for path in [*stale, live]:
        path.write_bytes(b"partial")

    train.main(["--resume", str(run), "--eval-episodes", "0"])
    out = capsys.readouterr().out
    assert "dropped 2 line(s)" in out and all(str(p) in out for p in stale)
    records = [json.loads(s) for s in metrics.read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2, 3, 4]
    reference = [json.loads(s)["loss"] for s in (run_a / "metrics.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in records] == reference
    assert not any(p.exists() for p in stale) and live.exists()
    assert json.loads((run / "checkpoint.json").read_text())["iteration"] == 4
    assert sorted(run.glob(".*.tmp")) == [live]  # only the live writer's file is left


def test_truncate_metrics_keeps_foreign_lines_and_bytes_and_drops_only_later_records(tmp_path):
    path = tmp_path / "metrics.jsonl"
    body = [b'{"iteration": 1, "loss": 0.5}\n', b'{"iteration": 2, "eval": {"seen": {}}, "note": "caf\xc3\xa9"}\n',
            b"# a note the user added\n", b'{"iteration": 3, "loss": 0.4}\n', b'{"iteration": 2.5}\n']
    path.write_bytes(b"".join(body))
    assert train.truncate_metrics(path, 2) == 1
    assert path.read_bytes() == b"".join(body[:3] + body[4:])  # the float "iteration" is not a record of ours
    assert train.truncate_metrics(path, 2) == 0 and train.truncate_metrics(tmp_path / "none.jsonl", 0) == 0


def test_resume_with_fewer_iterations_than_done_is_refused_and_config_json_kept(run_a, capsys):
    config = (run_a / "config.json").read_bytes()
    line = one_error_line(capsys, lambda: train.main(["--resume", str(run_a), "--iterations", "3"]), "train.py")
    assert "--iterations 3 is fewer than the 4 iterations already done" in line and "--iterations 4 or more" in line
    assert (run_a / "config.json").read_bytes() == config


# --- one line per user error ---------------------------------------------------------------------

def test_train_user_errors_are_one_line_naming_the_value(tmp_path, run_a, capsys):
    data = str(tmp_path / "data")
    damaged = tmp_path / "damaged"
    shutil.copytree(run_a, damaged)
    (damaged / "checkpoint.json").write_text('{"iteration": 4, "weig')
    tiny = [*TINY, "--data-root", data]
    cases = [
        (["--preset", "tinyy", "--data-root", data], "unknown preset 'tinyy'"),
        ([*tiny, "--iterations", "many"], "--iterations: invalid literal for int() with base 10: 'many'"),
        ([*tiny, "--no-such-flag"], "Unrecognized options: --no-such-flag"),
        ([*tiny, "--log-every", "0"], "--log-every 0: must be at least 1"),
        ([*tiny, "--cameras", "left_shoulder,wirst"], "unknown camera(s) ['wirst']"),
        ([*tiny, "--model-args", "dim=abc"], "model override dim='abc': expected an int"),
        ([*tiny, "--model-args", "dimm=16"], "unknown ModelConfig field 'dimm'"),
        ([*tiny, "--model", "R99"], "unknown preset 'R99'"),
        (["--resume", str(tmp_path / "nowhere")], "nowhere"),
        (["--resume", str(run_a), "--lr", "0.1"], "['lr'] cannot change when resuming"),
        (["--resume", str(damaged)], "checkpoint.json is not valid JSON"),
    ]
    for argv, message in cases:
        line = one_error_line(capsys, lambda: train.main(argv), "train.py")
        assert message in line, (argv, line)
    assert not (tmp_path / "data").exists()  # every one stopped before generating a demonstration
    with pytest.raises(ValueError, match="unknown preset 'tinyy'"):  # --debug: the exception itself
        train.main(["--preset", "tinyy", "--debug"])


def test_model_args_the_model_config_refuses_stop_before_demo_generation(tmp_path, capsys):
    argv = [*TINY, "--model-args", "dim=30,heads=4", "--data-root", str(tmp_path / "data"),
            "--out", str(tmp_path / "run")]
    line = one_error_line(capsys, lambda: train.main(argv), "train.py")
    assert "dim=30 is not divisible by heads=4" in line
    assert not (tmp_path / "data").exists() and not (tmp_path / "run").exists()


def test_evaluate_zero_or_negative_episodes_is_refused_and_writes_nothing(tmp_path, run_a, capsys):
    for n in ("0", "-3"):
        out = tmp_path / f"results_{n}.json"
        line = one_error_line(capsys,
                              lambda: evaluate.main(["--checkpoint", str(run_a), "--episodes", n, "--out", str(out)]),
                              "evaluate.py")
        assert f"--episodes {n}: need at least 1" in line and not out.exists()
    line = one_error_line(capsys, lambda: evaluate.main(["--checkpoint", str(run_a),
                                                         "--instructions", str(tmp_path / "x.jsonl"),
                                                         "--episodes-per-instruction", "0"]), "evaluate.py")
    assert "--episodes-per-instruction 0" in line
    policy = evaluate.load_policy(run_a, "cpu")
    with pytest.raises(ValueError, match="--episodes 0"):  # the Python API refuses it too
        evaluate.evaluate_policy(policy, policy.config, "seen", 0)


def test_evaluate_user_errors_are_one_line_naming_the_value(tmp_path, run_a, capsys):
    bad_utf8 = tmp_path / "human.jsonl"
    second = b'{"task": "push_buttons", "variation": 0, "instruction": "push r\xe9d"}\n'  # Latin-1, not UTF-8
    bad_utf8.write_bytes(b'{"task": "push_buttons", "variation": 0, "instruction": "push red"}\n' + second)
    column = second.index(b"\xe9") + 1
    ck = ["--checkpoint", str(run_a)]
    cases = [
        (["--episodes", "many"], "--episodes: invalid literal for int() with base 10: 'many'"),
        ([*ck, "--seeds", "0,x"], "--seeds '0,x': not integers: ['x']"),
        ([*ck, "--seed", "1000"], "seeds [1000] are outside 0..999"),
        ([*ck, "--variations", "sideways"], "--variations 'sideways': use seen, unseen, both or validation"),
        ([*ck, "--instructions", "shouted"], "--instructions 'shouted'"),
        (["--checkpoint", str(tmp_path / "nowhere")], f"checkpoint folder {tmp_path / 'nowhere'} does not exist"),
        ([*ck, "--instructions", str(bad_utf8)], f"{bad_utf8}:2: not UTF-8 text (byte 0xe9 at column {column})"),
        (["--curve", str(tmp_path)], "metrics.jsonl does not exist"),
    ]
    for argv, message in cases:
        line = one_error_line(capsys, lambda: evaluate.main([*argv, "--out", str(tmp_path / "r.json")]), "evaluate.py")
        assert message in line, (argv, line)
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("script,argv,message", [
    ("train.py", ["--preset", "nope"], "unknown preset 'nope'"),
    ("evaluate.py", ["--checkpoint", "no/such/run", "--episodes", "0"], "--episodes 0"),
])
def test_cli_process_prints_one_error_line_and_exits_2(script, argv, message):
    proc = subprocess.run([sys.executable, str(REPO / script), *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1 and err[0].startswith(f"{script}: error: ") and message in err[0], \
        (proc.returncode, proc.stderr)
    debug = subprocess.run([sys.executable, str(REPO / script), *argv, "--debug"], cwd=REPO, capture_output=True,
                           text=True, timeout=120)
    assert debug.returncode == 1 and "Traceback (most recent call last)" in debug.stderr


def test_checkpoint_files_missing_an_entry_give_one_line_naming_the_file_not_a_keyerror(tmp_path, run_a, capsys):
    for name, drop in (("config.json", "text_encoder"), ("checkpoint.json", "weights"), ("config.json", "model"),
                       ("checkpoint.json", "iteration")):
        bad = tmp_path / f"{name}_{drop}"
        shutil.copytree(run_a, bad)
        data = json.loads((bad / name).read_text())
        del data[drop]
        (bad / name).write_text(json.dumps(data))
        line = one_error_line(capsys, lambda: evaluate.main(["--checkpoint", str(bad), "--episodes", "1",
                                                             "--out", str(tmp_path / "r.json")]), "evaluate.py")
        assert name in line and f'"{drop}"' in line, line


def test_results_record_the_iteration_of_the_weights_evaluated_not_a_later_checkpoint(tmp_path, run_a, monkeypatch):
    """A run still training writes checkpoints during the rollouts: results.json must name the
    iteration whose weights were loaded."""
    run = tmp_path / "run"
    shutil.copytree(run_a, run)
    loaded = evaluate.load_policy(run, "cpu").iteration
    real = evaluate.rollout

    def rollout_while_training(*a, **k):  # the trainer moves the pointer on while we evaluate
        pointer = json.loads((run / "checkpoint.json").read_text())
        pointer["iteration"] = loaded + 40
        (run / "checkpoint.json").write_text(json.dumps(pointer))
        return real(*a, **k)
    monkeypatch.setattr(evaluate, "rollout", rollout_while_training)
    res = evaluate.main(["--checkpoint", str(run), "--episodes", "1", "--out", str(tmp_path / "r.json"),
                         "--no-progress"])
    assert res["iteration"] == loaded


def test_init_from_a_foreign_config_fails_before_any_demo_is_generated(tmp_path, run_a, capsys):
    foreign = tmp_path / "foreign"
    shutil.copytree(run_a, foreign)
    config = json.loads((foreign / "config.json").read_text())
    del config["tasks"]
    (foreign / "config.json").write_text(json.dumps(config))
    argv = [*TINY, "--data-root", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--init-from", str(foreign)]
    line = one_error_line(capsys, lambda: train.main(argv), "train.py")
    assert "config.json lacks ['tasks']" in line and not (tmp_path / "data").exists()


def test_process_alive_on_windows_asks_the_kernel_and_never_sends_a_signal(monkeypatch):
    """os.kill(pid, 0) sends CTRL_C_EVENT on Windows: the Windows branch must use OpenProcess and
    GetExitCodeProcess instead (a fake kernel32 here: process 7 running, 8 exited, 9 unknown)."""
    import ctypes

    class Kernel32:
        def OpenProcess(self, access, inherit, pid):
            return {7: 70, 8: 80}.get(pid, 0)

        def GetExitCodeProcess(self, handle, code):
            code._obj.value = 259 if handle == 70 else 0  # STILL_ACTIVE, or an exit code
            return 1

        def CloseHandle(self, handle):
            return 1
    monkeypatch.setattr(ctypes, "WinDLL", lambda name, use_last_error=False: Kernel32(), raising=False)
    monkeypatch.setattr(ctypes, "get_last_error", lambda: 87, raising=False)  # ERROR_INVALID_PARAMETER
    monkeypatch.setattr(os, "kill", lambda *a: pytest.fail("os.kill called on Windows"))
    assert train._process_alive(7, windows=True)
    assert not train._process_alive(8, windows=True) and not train._process_alive(9, windows=True)


def test_dataset_lock_on_windows_locks_the_first_byte_and_refuses_a_second_holder(tmp_path, monkeypatch):
    """Without fcntl, demos._Lock uses msvcrt.locking on the lock file's first byte (a fake msvcrt
    that remembers who holds it): a second holder with wait=False gets BlockingIOError."""
    import types
    held = {}

    def locking(fd, mode, n):
        assert n == 1 and os.lseek(fd, 0, os.SEEK_CUR) == 0  # byte 0
        if mode == fake.LK_UNLCK:
            held.pop("byte0")
        elif "byte0" in held:
            raise OSError("locked")
        else:
            held["byte0"] = fd
    fake = types.SimpleNamespace(LK_NBLCK=2, LK_UNLCK=0, locking=locking)
    monkeypatch.setattr(demos, "fcntl", None)
    monkeypatch.setattr(demos, "msvcrt", fake)
    path = tmp_path / ".lock"
    with demos._Lock(path):
        assert "byte0" in held
        with pytest.raises(BlockingIOError, match="locked by another process"):
            with demos._Lock(path, wait=False):
                pass
    assert not held  # released on exit
