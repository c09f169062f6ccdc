"""The console script's fast exit (``cli.exit_now``): the interpreter's teardown is skipped only when
nothing can be lost, in real processes."""

from __future__ import annotations

import subprocess
import sys


def _run(code: str, tmp_path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)


def test_exit_now_flushes_output_runs_atexit_and_keeps_the_code(tmp_path):
    done = tmp_path / "atexit.txt"
    r = _run("import atexit, sys\n"
             "from aerialmap.cli import exit_now\n"
             f"atexit.register(lambda: open({str(done)!r}, 'w').write('ran'))\n"
             "sys.stdout.write('x' * 200000)\n"  # more than a pipe holds: must be flushed, not lost
             "sys.stderr.write('error: the last line')\n"
             "exit_now(3)\n", tmp_path)
    assert r.returncode == 3
    assert r.stdout == "x" * 200000 and r.stderr == "error: the last line"
    assert done.read_text() == "ran"


def test_exit_now_waits_for_a_running_thread_and_a_child_process(tmp_path):
    late = tmp_path / "late.txt"
    r = _run("import threading, time\n"
             "from aerialmap.cli import exit_now\n"
             "def work():\n"
             "    time.sleep(0.5)\n"
             f"    open({str(late)!r}, 'w').write('written')\n"
             "threading.Thread(target=work).start()\n"
             "exit_now(0)\n", tmp_path)
    assert r.returncode == 0 and late.read_text() == "written"  # the usual exit: the thread finished
    child = tmp_path / "child.txt"
    r = _run("import multiprocessing as mp, time\n"
             "from aerialmap.cli import exit_now\n"
             "def work(p):\n"
             "    time.sleep(0.5)\n"
             "    open(p, 'w').write('child')\n"
             "if __name__ == '__main__':\n"
             f"    mp.Process(target=work, args=({str(child)!r},)).start()\n"
             "    exit_now(0)\n", tmp_path)
    assert r.returncode == 0 and child.read_text() == "child"


def test_console_script_exit_status_and_message(tmp_path):
    """The installed entry point: a bad input gives its one-line error and status 2."""
    from pathlib import Path

    exe = Path(sys.executable).with_name("aerialmap")
    r = subprocess.run([str(exe), "classify", str(tmp_path / "missing.laz"), "--model", "lidarhd", "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "missing.laz" in last and "Traceback" not in r.stderr
