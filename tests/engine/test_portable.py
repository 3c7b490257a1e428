"""engine/core/portable.py: the POSIX branch for real, the Windows branch with its system calls recorded
(the machines here are Linux), issue 35."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from engine.core import portable

POSIX_ONLY = pytest.mark.skipif(portable.WINDOWS, reason="the POSIX branch runs on Linux and macOS")


class Recorder:
    """Stands in for one system call: records its arguments, raises what it is told to."""

    def __init__(self, raises: BaseException | None = None, returns: object = None) -> None:
        self.calls: list[tuple] = []
        self.raises = raises
        self.returns = returns

    def __call__(self, *args, **kwargs):
        self.calls.append((args, kwargs))
        if self.raises is not None:
            raise self.raises
        return self.returns


@pytest.fixture
def windows():
    system = portable.Windows()
    system.locking, system.kill, system.run = Recorder(), Recorder(), Recorder()
    system.process_alive = Recorder(returns=True)
    return system


def test_windows_locks_a_byte_past_the_pid_and_gives_it_back(windows, tmp_path):
    with open(tmp_path / ".lock", "a+") as handle:
        handle.write("4242")
        assert windows.try_lock(handle) is True
        windows.unlock(handle)
        assert handle.tell() == 4  # where the file was, so the pid can be written and read
        fd = handle.fileno()
    assert windows.locking.calls == [((fd, portable.Windows.LK_NBLCK, 1), {}), ((fd, portable.Windows.LK_UNLCK, 1), {})]


def test_windows_reports_a_lock_held_elsewhere(windows, tmp_path):
    windows.locking.raises = PermissionError(13, "Permission denied")
    with open(tmp_path / ".lock", "a+") as handle:
        assert windows.try_lock(handle) is False


def test_windows_starts_a_group_asks_with_ctrl_break_and_ends_the_tree(windows):
    assert windows.group_options() == {"creationflags": 0x200}
    windows.ask_to_stop(4242)
    assert windows.kill.calls == [((4242, 1), {})]
    windows.end_group(4242)
    (argv,), options = windows.run.calls[0]
    assert argv == ["taskkill", "/T", "/F", "/PID", "4242"]
    assert options["check"] is False and options["capture_output"] is True


def test_windows_is_quiet_when_the_process_has_gone(windows):
    windows.kill.raises = OSError(87, "The parameter is incorrect")
    windows.run.raises = FileNotFoundError("taskkill")
    windows.ask_to_stop(1)
    windows.end_group(1)
    assert len(windows.kill.calls) == 1 and len(windows.run.calls) == 1


def test_windows_names_crashes_stops_on_break_and_finds_its_interpreter(windows):
    assert windows.how_it_ended(-1073741819) == "crashed with an access violation, 0xC0000005"
    assert windows.how_it_ended(0xC00000FD) == "crashed with a stack overflow, 0xC00000FD"
    assert windows.how_it_ended(1) is None
    assert windows.stop_signals()[-1] == getattr(signal, "SIGBREAK", 21)
    assert windows.venv_python(Path("env")) == Path("env") / "Scripts" / "python.exe"
    assert windows.split_options(r'--ipsa.weights "C:\My Weights\a.pt" --field.steps 300') == [
        "--ipsa.weights",
        r"C:\My Weights\a.pt",
        "--field.steps",
        "300",
    ]


def test_windows_sees_a_parent_that_has_ended(windows):
    assert windows.parent_gone(77) is False
    windows.process_alive.returns = False
    assert windows.parent_gone(77) is True
    assert windows.process_alive.calls == [((77,), {}), ((77,), {})]


@POSIX_ONLY
def test_posix_lock_is_exclusive_between_processes(tmp_path):
    lock_path = tmp_path / ".lock"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; sys.path.insert(0, sys.argv[2]); from engine.core import portable\n"
            "h = open(sys.argv[1], 'a+'); assert portable.try_lock(h); print('held', flush=True); time.sleep(30)",
            str(lock_path),
            str(Path(__file__).resolve().parents[2]),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with open(lock_path, "a+") as handle:
            assert portable.try_lock(handle) is False
            holder.kill()
            holder.wait()
            assert portable.try_lock(handle) is True
            portable.unlock(handle)
    finally:
        holder.kill()
        holder.wait()


@POSIX_ONLY
def test_posix_asks_one_process_and_ends_its_whole_group():
    # The child starts a grandchild and waits; SIGTERM reaches the child alone, end_group both.
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import signal, subprocess, sys, time\n"
            "g = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
            "print(g.pid, flush=True)\n"
            "signal.signal(signal.SIGTERM, lambda *a: print('asked', flush=True))\n"
            "time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
        **portable.group_options(),
    )
    grandchild = int(child.stdout.readline())
    portable.ask_to_stop(child.pid)
    assert child.stdout.readline().strip() == "asked" and child.poll() is None
    portable.end_group(child.pid)
    assert child.wait(timeout=10) == -signal.SIGKILL
    assert portable.how_it_ended(child.returncode) == "killed by SIGKILL"
    deadline = time.monotonic() + 10
    while _alive(grandchild) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(grandchild)
    portable.end_group(child.pid)  # again, once all have gone: quiet
    portable.ask_to_stop(child.pid)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"  # a zombie waiting for its reaper has ended


@POSIX_ONLY
def test_posix_names_signals_and_plain_exits():
    assert portable.how_it_ended(-signal.SIGTERM) == "killed by SIGTERM"
    assert portable.how_it_ended(-200) == "killed by signal 200"
    assert portable.how_it_ended(3) is None
    assert portable.stop_signals() == (signal.SIGTERM, signal.SIGINT)
    assert portable.venv_python(Path("env")) == Path("env") / "bin" / "python"
    assert portable.split_options("--sfm.matcher 'exhaustive' --a=\"b c\"") == [
        "--sfm.matcher",
        "exhaustive",
        "--a=b c",
    ]
    assert portable.parent_gone(os.getppid()) is False
    with pytest.raises(ValueError):
        portable.split_options("--a 'unclosed")
