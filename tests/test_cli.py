"""The scripts as a user runs them: bad input, aliases, smoke runs, determinism, checkpoints,
resume and evaluation. Parametrised over every algorithm script where the behaviour is shared."""
import numpy as np
import pytest
import torch

from conftest import RL_SCRIPTS, TINY, load, only_run_dir, read_progress, run_in_process, run_script

TIMING = {"wall_s", "rollout_s", "update_s", "eval_s"}


def assert_clean_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr
    assert "error:" in proc.stderr
    for needle in needles:
        assert needle in proc.stderr, (needle, proc.stderr)


@pytest.mark.parametrize("script", RL_SCRIPTS)
@pytest.mark.parametrize("args, needles", [
    (["--env-id", "FetchPsh-v4"], ["not a registered environment", "FetchPush-v4"]),
    (["--env-id", "CartPole-v1"], ["not goal-conditioned"]),
    (["--env-id", "Hopper-v5"], ["not goal-conditioned"]),
    (["--num-envs", "0"], ["--num-envs must be a positive integer"]),
    (["--relabel-ratio", "1.5"], ["--relabel-ratio", "[0, 1]"]),
    (["--resume", "missing.pt"], ["no such file"]),
])
def test_bad_input_exits_before_work(script, args, needles, tmp_path):
    """In this process (the script's `__main__` line); the next test runs one case from the shell."""
    proc = run_in_process(script, args, tmp_path)
    assert_clean_error(proc, *needles)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("progress.csv"))


@pytest.mark.parametrize("script", RL_SCRIPTS)
def test_bad_input_from_the_shell(script, tmp_path):
    proc = run_script(script, ["--env-id", "FetchPsh-v4"], tmp_path, timeout=120)
    assert_clean_error(proc, "not a registered environment", "FetchPush-v4")
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script", RL_SCRIPTS)
@pytest.mark.parametrize("field, value, needle", [
    ("n_epochs", 0, "positive integer"), ("batch_size", -1, "positive integer"),
    ("buffer_size", 0, "positive integer"), ("n_test_rollouts", 0, "positive integer"),
    ("random_eps", -0.1, "[0, 1]"), ("random_eps", 1.1, "[0, 1]"), ("gamma", 1.0, "[0, 1)"),
    ("noise_eps", -0.2, ">= 0"), ("actor_lr", 0.0, "> 0"),
])
def test_validate_args_rejects(script, field, value, needle, capsys):
    m = load(script)
    with pytest.raises(SystemExit) as exc:
        m.validate_args(m.Args(**{field: value}))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"--{field.replace('_', '-')}" in err and needle in err


@pytest.mark.parametrize("field, value, needle", [
    ("beta", -0.5, ">= 0"), ("bc_coef", -1.0, ">= 0"), ("subgoal_fraction", 0.0, "(0, 1]"),
    ("subgoal_fraction", 1.5, "(0, 1]"), ("env_action_noise", -1.0, ">= 0"),
    ("subgoal_merge_tol", -1e-6, ">= 0"), ("prior_chunk_rows", 0, "positive integer"),
    ("prior_eps", -1e-16, "[0, 1)"), ("prior_eps", 1.0, "[0, 1)"), ("prior_min_log_std", 3.0, "[-20, 2]"),
])
def test_validate_args_rejects_gcqs_only(field, value, needle, capsys):
    m = load("gcqs")
    with pytest.raises(SystemExit):
        m.validate_args(m.Args(**{field: value}))
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize("script", RL_SCRIPTS)
def test_smoke_alias_checkpoint_resume_evaluate(script, tmp_path):
    """One tiny run per script from the shell, then everything that reads its outputs (in this process):
    resume equals the uninterrupted run, the seed matters, checkpoints are refused with messages,
    --evaluate logs the test figures."""
    full, part = tmp_path / "full", tmp_path / "part"
    full.mkdir(), part.mkdir()
    proc = run_script(script, [*TINY, "--env-id", "FetchReach-v2", "--n-epochs", "2"], full)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "FetchReach-v2 is not registered" in proc.stdout and "using FetchReach-v4" in proc.stdout
    run_dir = only_run_dir(full)
    assert run_dir.name.startswith("FetchReach-v4__")
    rows = read_progress(run_dir)
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert int(rows[-1]["episodes"]) == 2 * 2 * 2 and int(rows[-1]["env_steps"]) == 2 * 2 * 2 * 50
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in rows)
    assert list((run_dir).glob("events.out.tfevents.*"))
    assert "epoch 2/2 | episodes 8" in proc.stdout
    assert "first cycle: 2 episodes in" in proc.stdout and "the 2 epoch(s) to go about" in proc.stdout

    # checkpoint: loadable with weights_only=True, complete
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert ckpt["script"] == script and ckpt["epoch"] == 2 and ckpt["buffer"]["size"] == 8
    assert ckpt["progress"][-1]["success_rate"] == float(rows[-1]["success_rate"])
    assert not list(run_dir.glob("*.tmp"))

    # resume after epoch 1 ends with the same progress.csv as the uninterrupted run
    proc = run_in_process(script, [*TINY, "--n-epochs", "1"], part)
    assert proc.returncode == 0, proc.stderr[-3000:]
    part_dir = only_run_dir(part)
    proc = run_in_process(script, ["--resume", part_dir / "checkpoint.pt", "--n-epochs", "2"], part)
    assert proc.returncode == 0, proc.stderr[-3000:]
    resumed = read_progress(part_dir)
    assert len(resumed) == 2
    for a, b in zip(rows, resumed):  # also: the same seed gives the same numbers, from the shell or not
        assert {k: v for k, v in a.items() if k not in TIMING} == {k: v for k, v in b.items() if k not in TIMING}

    # another seed, other numbers
    other = tmp_path / "other"
    other.mkdir()
    assert run_in_process(script, [*TINY, "--n-epochs", "1", "--seed", "8"], other).returncode == 0
    first = read_progress(only_run_dir(other))[0]
    assert {k: v for k, v in first.items() if k not in TIMING} != {k: v for k, v in rows[0].items() if k not in TIMING}

    # a finished checkpoint cannot be resumed to fewer epochs
    proc = run_in_process(script, ["--resume", part_dir / "checkpoint.pt", "--n-epochs", "2"], part)
    assert_clean_error(proc, "already finished 2 epochs")

    # truncated checkpoint and another script's file are refused with a message
    broken = tmp_path / "truncated.pt"
    broken.write_bytes((run_dir / "checkpoint.pt").read_bytes()[:5000])
    assert_clean_error(run_in_process(script, ["--resume", broken], tmp_path), "not a readable checkpoint")
    foreign = tmp_path / "foreign.pt"
    torch.save({"script": "something_else"}, foreign)
    assert_clean_error(run_in_process(script, ["--resume", foreign], tmp_path), f"not written by {script}.py")

    # evaluate a saved model: prints and logs a success rate, trains nothing
    proc = run_in_process(script, ["--evaluate", run_dir / "best_model.pt", "--n-test-rollouts", "6"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "success_rate" in proc.stdout
    evals = list((tmp_path / "runs").glob("*__eval__*/evaluation.csv"))
    assert len(evals) == 1 and "FetchReach-v4,6," in evals[0].read_text()


def test_save_is_atomic_under_a_crash(tmp_path, monkeypatch):
    m = load("gcqs")
    path = tmp_path / "checkpoint.pt"
    m.save_atomic({"script": "gcqs", "epoch": 1}, path)

    def crash(obj, f):
        f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(m.torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        m.save_atomic({"script": "gcqs", "epoch": 2}, path)
    assert torch.load(path, weights_only=True)["epoch"] == 1


class CtrlCWhilePickled:
    """Sends this process a SIGINT while torch.save is part-way through writing it."""

    def __reduce__(self):
        import os
        import signal
        os.kill(os.getpid(), signal.SIGINT)
        return int, (5,)


@pytest.mark.parametrize("script", [*RL_SCRIPTS, "antmaze_gcqs"])
def test_ctrl_c_during_a_save_waits_for_the_file(script, tmp_path):
    """A Ctrl-C that lands inside torch.save stops the run only once the new file is in place, with the
    run's own handler (exit 130); never torch's 'unexpected pos' error from a zip cut short."""
    import signal
    m = load(script)
    path = tmp_path / "checkpoint.pt"
    m.save_atomic({"script": script, "epoch": 1}, path)

    def stop(signum, frame):
        raise SystemExit(130)

    previous = signal.signal(signal.SIGINT, stop)
    try:
        with pytest.raises(SystemExit) as stopped:
            m.save_atomic({"script": script, "epoch": 2, "w": torch.arange(1000.0), "x": CtrlCWhilePickled()}, path)
        assert stopped.value.code == 130
        assert signal.getsignal(signal.SIGINT) is stop
    finally:
        signal.signal(signal.SIGINT, previous)
    ckpt = torch.load(path, weights_only=False)
    assert ckpt["epoch"] == 2 and ckpt["x"] == 5 and float(ckpt["w"].sum()) == 499500.0
    assert not (tmp_path / "checkpoint.pt.tmp").exists()


def test_non_finite_loss_stops_with_message(tmp_path):
    proc = run_in_process("gcqs", [*TINY, "--n-epochs", "1", "--critic-lr", "1e30", "--n-batches", "20"], tmp_path)
    assert_clean_error(proc, "non-finite", "epoch 1")


@pytest.mark.parametrize("script", RL_SCRIPTS)
def test_capture_video_headless(script, tmp_path):
    imageio = pytest.importorskip("imageio.v3")
    proc = run_script(script, [*TINY, "--n-epochs", "1", "--n-cycles", "1", "--n-test-rollouts", "2",
                               "--capture-video"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (gif,) = (only_run_dir(tmp_path) / "videos").glob("*.gif")
    frames = imageio.imread(gif, index=None)
    assert frames.shape[0] == 50 and frames.shape[-1] == 3  # one frame per step of a T=50 episode
    assert frames.std() > 10  # a rendered scene, not a blank image


@pytest.mark.parametrize("script", RL_SCRIPTS)
def test_time_estimate_from_first_cycle(script):
    m = load(script)
    args = m.Args(n_cycles=50, num_envs=20, n_test_rollouts=100)
    text = m.time_estimate(2.0, 3.0, 40, args, 20)  # epoch: 50 * (2 + 3) + 2 / 20 * 100 = 260 s
    assert "20 episodes in 2.0 s, 40 updates in 3.0 s" in text
    assert "one epoch takes about 4 min" in text and "the 20 epoch(s) to go about 87 min" in text
    assert "about 2.9 h" in m.time_estimate(2.0, 3.0, 40, args, 40)


def test_step2_goal_input_is_raw_only_with_the_flag():
    m = load("gcqs")
    norm = m.Normalizer(3)
    norm.update(np.array([[1.2, 0.6, 0.40], [1.4, 0.9, 0.44]], np.float32))
    goals = np.array([[1.3, 0.75, 0.42], [1.5, 0.6, 0.42]], np.float32)
    np.testing.assert_array_equal(m.step2_goal_input(goals, norm, raw=True), goals)
    np.testing.assert_allclose(m.step2_goal_input(goals, norm, raw=False), norm.normalize(goals))
    assert not np.allclose(norm.normalize(goals), goals)


def test_step2_raw_goals_changes_the_run(tmp_path):
    """--step2-raw-goals (the public code's inputs to Eqs. 14-15) reaches the update: same seed, other KL."""
    rows = {}
    for name, extra in (("normalised", []), ("raw", ["--step2-raw-goals"])):
        cwd = tmp_path / name
        cwd.mkdir()
        proc = run_in_process("gcqs", [*TINY, "--n-epochs", "1", "--seed", "3", *extra], cwd)
        assert proc.returncode == 0, proc.stderr[-2000:]
        rows[name] = read_progress(only_run_dir(cwd))[-1]
    assert np.isfinite(float(rows["raw"]["kl"])) and np.isfinite(float(rows["raw"]["kl_loss"]))
    assert rows["raw"]["kl"] != rows["normalised"]["kl"]
    assert rows["raw"]["kl_loss"] != rows["normalised"]["kl_loss"]


@pytest.mark.parametrize("script", RL_SCRIPTS)
def test_ctrl_c_ends_with_one_line_naming_the_checkpoint(script, tmp_path):
    """SIGINT (Ctrl-C) after the first checkpoint: exit 130, no traceback, one line that names the
    checkpoint and the command that continues the run; that command works."""
    import signal
    import subprocess
    import sys
    import time

    from conftest import ROOT

    proc = subprocess.Popen([sys.executable, str(ROOT / f"{script}.py"), *TINY, "--n-epochs", "200"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while not list(tmp_path.glob("runs/*/checkpoint.pt")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    time.sleep(1.0)  # inside a later epoch
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    (line,) = [line for line in err.splitlines() if "Ctrl-C" in line]
    (ckpt,) = tmp_path.glob("runs/*/checkpoint.pt")
    assert f"the last checkpoint is runs/{ckpt.parent.name}/checkpoint.pt" in line
    command = line.split("continue with: ")[1].split()
    assert command[:4] == ["python", f"{script}.py", "--resume", f"runs/{ckpt.parent.name}/checkpoint.pt"]
    done = torch.load(ckpt, weights_only=True)["epoch"]
    proc = run_in_process(script, [*command[2:4], "--n-epochs", str(done + 1)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(read_progress(ckpt.parent)) == done + 1


def test_a_checkpoint_from_before_the_kl_floors_resumes_without_them(tmp_path, monkeypatch):
    """gcqs.py's defaults bound Eq. (15)'s KL (--prior-eps 1e-16, --prior-min-log-std -0.5); a checkpoint whose
    settings predate the two flags was trained with the exact density and no floor, and resumes so."""
    gcqs = load("gcqs")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(gcqs, "stop_on_ctrl_c", lambda *a: None)  # no SIGINT handler in the test process
    settings = {k: v for k, v in vars(gcqs.Args()).items() if k not in ("prior_eps", "prior_min_log_std")}
    for saved, expected in ((settings, (0.0, None)),
                            ({**settings, "prior_eps": 1e-16, "prior_min_log_std": -0.5}, (1e-16, -0.5))):
        path = tmp_path / "runs" / "old" / "checkpoint.pt"
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"script": "gcqs", "args": saved, "epoch": 1, "buffer": {}, "run_name": "old"}, path)
        args = gcqs.prepare(gcqs.Args(resume=str(path), n_epochs=2))[0]
        assert (args.prior_eps, args.prior_min_log_std) == expected
    assert (gcqs.Args().prior_eps, gcqs.Args().prior_min_log_std) == (1e-16, -0.5)
