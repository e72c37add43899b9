"""Helpers for integration tests that use the colcon-built workspace and real DDS."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
INSTALL = REPO / "install"


def require_workspace() -> None:
    """Fail (not skip) when the workspace is not built or not sourced: `make test` always builds and sources it."""
    if not (INSTALL / "snd_msgs").is_dir():
        pytest.fail("install/snd_msgs missing: run `make test` (it bootstraps and builds the workspace)")
    try:
        import snd_msgs.msg  # noqa: F401
    except ImportError as err:  # pragma: no cover - a broken environment
        pytest.fail(f"snd_msgs not importable ({err}); run tests through `make test` or after `. scripts/env.sh`")


def ros_env(**extra: str) -> dict[str, str]:
    """The current environment (loopback DDS, this run's domain id) plus ``extra``."""
    env = dict(os.environ)
    env.update(extra)
    return env


def executable(name: str) -> Path:
    """Path of an installed executable found the way `ros2 run` finds it: ament index prefix + lib/<pkg>/."""
    from ament_index_python.packages import get_package_prefix

    path = Path(get_package_prefix("snd_monitor")) / "lib" / "snd_monitor" / name
    if not (path.is_file() and os.access(path, os.X_OK)):
        pytest.fail(f"executable {path} missing or not executable")
    return path


class Proc:
    """A child process in its own process group, killed with its children at the end of a test."""

    def __init__(self, args: list[str], log: Path | None = None, **env: str):
        self.log_path = log
        out = open(log, "wb") if log else subprocess.DEVNULL  # noqa: SIM115 - closed in stop()
        self._out = out
        self.popen = subprocess.Popen(
            [str(a) for a in args], env=ros_env(**env), stdout=out, stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def interrupt(self, timeout: float = 10.0) -> int:
        """SIGINT the process group and wait; returns the exit code (kills after ``timeout``)."""
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, signal.SIGINT)
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return self.popen.wait(5)

    def kill(self) -> None:
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.popen.wait(5)

    def output(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path and self.log_path.exists() else ""

    def stop(self) -> None:
        self.kill()
        if self._out is not subprocess.DEVNULL:
            self._out.close()


def wait_for(condition: Callable[[], bool], timeout: float, spin: Callable[[], None] | None = None,
             what: str = "condition") -> None:
    """Spin (or sleep) until ``condition()`` holds; fail the test with ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        if spin is not None:
            spin()
        else:
            time.sleep(0.05)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


PYTHON = sys.executable
