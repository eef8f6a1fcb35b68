"""What a person reads: no progress bar in a log file, the goals table and exit status kept under
``| tee`` and Ctrl-C, per-robot health folded into one line unless ``-v``."""

from __future__ import annotations

import os
import signal
import subprocess

from helpers import CLI, read_recording, until, zflock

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


def test_analyze_folds_robot_health_unless_verbose(tmp_path):
    """A real 3-robot run, analysed with and without -v. Mutants killed: -v not passed to the
    report, robots listed when folded, the fold missing."""
    r = zflock("run", "paper-free", "--robots", "3", "--duration", "1", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    mcap = next(tmp_path.glob("*/run.mcap"))
    folded = zflock("analyze", str(mcap))
    each = zflock("analyze", "-v", str(mcap))
    assert folded.returncode == each.returncode == 0, folded.stderr + each.stderr
    robot_lines = [x for x in each.stdout.splitlines() if x.startswith("health robot")]
    assert [x.split(":")[0] for x in robot_lines] == ["health robot0", "health robot1", "health robot2"], each.stdout
    assert "health 3 robots (sum; -v for each)" in folded.stdout and "health robot" not in folded.stdout, folded.stdout


def test_ctrl_c_to_zflock_sim_prints_the_goals_so_far_and_exits_130(tmp_path):
    """SIGINT mid-run: the goals table of the ticks simulated so far, said to be partial, a finished
    recording that ends "aborted", exit status 130. Mutants killed: the table lost (the old
    KeyboardInterrupt exit), exit 0, the goals claimed for the whole duration, a recording left
    without its summary."""
    from zflock.recording import open_recording

    out = tmp_path / "runs"
    proc = subprocess.Popen([*CLI, "sim", "paper-free", "--duration", "100000", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # The recorder writes a chunk every 0.5 s of wall time: a file that grows is a run under way.
        until(lambda: any(p.stat().st_size > 100_000 for p in out.glob("*/run.mcap")), 120, "the sim's recording growing")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, f"rc {proc.returncode}; stderr {stderr[-2000:]}"
    assert "min distance" in stdout and "Traceback" not in stderr, f"stdout {stdout[-2000:]!r} stderr {stderr[-2000:]!r}"
    ticks = int(stdout.split(" robots, ")[1].split(" ticks")[0])
    assert 0 < ticks < 10_000_000 and f"interrupted after {ticks} of 10000000 ticks" in stdout, stdout
    mcap = next(out.glob("*/run.mcap"))
    rec = open_recording(mcap)
    assert not rec.truncated, rec.note
    last = read_recording(mcap)["world/status"][-1]
    assert last.state == "aborted" and last.tick == ticks, last
