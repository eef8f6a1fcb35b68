"""What a person reads: no progress bar in a log file, the goals table and exit status kept under
``| tee`` and Ctrl-C, per-robot health folded into one line unless ``-v``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

from helpers import CLI, until, zflock

from zflock.tools.analysis.report import health_lines


def test_sim_writes_no_progress_bar_when_stderr_is_a_file(tmp_path):
    r = zflock("sim", "paper-free", "--duration", "2", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert r.stderr == "", f"stderr is a pipe here, yet: {r.stderr[-500:]!r}"
    assert "min distance" in r.stdout and "recorded to" in r.stdout, r.stdout


def test_ctrl_c_under_tee_keeps_the_goals_table_and_exit_status(tmp_path):
    """`zflock run | tee`: the terminal's Ctrl-C reaches the whole pipeline, so tee is gone when the
    run has stopped; the table must still reach the person (on stderr) and the status stay 130."""
    rc_file, out, err = tmp_path / "rc", tmp_path / "tee.out", tmp_path / "stderr"
    cmd = " ".join([*CLI, "run", "paper-free", "--robots", "4", "--duration", "600", "--out", str(tmp_path / "runs")])
    shell = subprocess.Popen(["bash", "-c", f"({cmd}; echo $? > {rc_file}) 2> {err} | tee {out}"], start_new_session=True)
    try:
        until(lambda: any((tmp_path / "runs").glob("*/logs/world.log")) and "start:" in next((tmp_path / "runs").glob("*/logs/world.log")).read_text(),
              120, "the world's start")
        os.killpg(shell.pid, signal.SIGINT)  # as the terminal does: every process of the pipeline
        shell.wait(timeout=180)
    finally:
        if shell.poll() is None:
            os.killpg(shell.pid, signal.SIGKILL)
            shell.wait()
    text = err.read_text()
    assert rc_file.read_text().strip() == "130", f"exit status {rc_file.read_text()!r}; stderr {text[-2000:]}"
    assert "min distance" in text + out.read_text(), f"no goals table anywhere: stderr {text[-2000:]!r}"
    assert "Traceback" not in text and "BrokenPipe" not in text, text[-2000:]


def test_health_is_one_line_for_all_robots_unless_verbose():
    health = {f"robot{i}": {"ticks": 100, "deadline_misses": i % 3} for i in range(12)} | {"world": {"ticks": 100}}
    folded = health_lines(health)
    assert folded == ["health world: ticks 100", "health 12 robots (sum; -v for each): deadline_misses 12 (max robot2 2), ticks 1200 (each 100)"], folded
    verbose = health_lines(health, verbose=True)
    assert [x.split(":")[0] for x in verbose[1:]] == [f"health robot{i}" for i in range(12)], verbose  # id order, not string order
    assert verbose[1] == "health robot0: ticks 100" and verbose[3] == "health robot2: deadline_misses 2, ticks 100", verbose


def test_run_takes_verbose():
    r = subprocess.run([*CLI, "run", "--help"], capture_output=True, text=True, timeout=60)
    assert "-v, --verbose" in r.stdout and "--live" in r.stdout, r.stdout
    assert sys.executable
