"""Ctrl-C exits 130 with its message at every point of a run (issue 32, point 3).

The quick HIV run is started in a subprocess and sent SIGINT during the experts' training, the
BNN's, and the test phase's compilations (where an interrupt used to crash JAX's teardown with a
139: experiments/shutdown.py); the later interrupts resume from the stages checkpointed by the
earlier runs. A few minutes on a 2-core CPU: slow.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments import shutdown

ROOT = Path(__file__).resolve().parents[1]
MESSAGE = "interrupted; finished stages are checkpointed and will be reused"

ENTRY = ["-m", "experiments.hiv"]  # its __main__ leaves through experiments.shutdown.run_cli


def _interrupt(out: Path, ready, delay_s: float, limit_s: float = 600) -> tuple[int, str, str]:
    """Start the quick HIV run into ``out``, wait until ``ready(stdout_so_far)`` holds, then
    ``delay_s`` more, send SIGINT, and return (exit status, stdout, stderr)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with open(out / "stdout.txt", "w") as so, open(out / "stderr.txt", "w") as se:
        proc = subprocess.Popen(
            [sys.executable, *ENTRY, "--quick", "--no-progress", "--out", str(out / "run")],
            cwd=ROOT, env=env, stdout=so, stderr=se, text=True,
        )
        t0 = time.monotonic()
        try:
            while not ready((out / "stdout.txt").read_text(), out / "run"):
                assert proc.poll() is None, "the run ended before the point to interrupt"
                assert time.monotonic() - t0 < limit_s, "the point to interrupt never came"
                time.sleep(0.5)
            time.sleep(delay_s)
            assert proc.poll() is None, "the run ended before the interrupt"
            proc.send_signal(signal.SIGINT)
            status = proc.wait(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return status, (out / "stdout.txt").read_text(), (out / "stderr.txt").read_text()


def _artifact(prefix: str):
    """Ready once ``prefix``'s checkpoint is written."""
    return lambda _, run: any((run / "artifacts").glob(f"{prefix}-*.json"))


def _line(text: str):
    return lambda stdout, _: text in stdout


def _check(result: tuple[int, str, str], where: str) -> None:
    status, _, stderr = result
    assert status == shutdown.INTERRUPTED, f"{where}: exit status {status}\n{stderr[-3000:]}"
    assert MESSAGE in stderr, f"{where}: no message\n{stderr[-3000:]}"
    assert "Traceback" not in stderr and "Fatal Python error" not in stderr, stderr[-3000:]


@pytest.mark.slow
def test_ctrl_c_exits_130_with_its_message_at_every_stage(tmp_path):
    # the experts' training (its first compilation and its chunks)
    _check(_interrupt(tmp_path, _line("batch phase:"), 8.0), "experts")
    # the experts finished in a second run: the BNN compiling and training
    _check(_interrupt(tmp_path, _artifact("experts"), 3.0), "BNN")
    # every stage up to the oracle checkpointed by a third run: the test phase compiling
    _check(_interrupt(tmp_path, _artifact("oracle"), 2.0), "test phase")
    # every stage loaded: interrupts through the test phase's compilations, where the crash was
    for delay in (1.0, 6.0, 12.0):
        _check(
            _interrupt(tmp_path, _line("oracle: reused checkpoint"), delay),
            f"test phase, {delay} s after loading",
        )
    # and the interrupted run resumes: its finished stages are reused
    assert "experts: reused checkpoint" in (tmp_path / "stdout.txt").read_text()


def test_leave_returns_through_sys_exit_except_after_an_interrupt():
    with pytest.raises(SystemExit) as info:
        shutdown.leave(2)
    assert info.value.code == 2
    proc = subprocess.run(
        [sys.executable, "-c",
         "import atexit, sys; from experiments import shutdown\n"
         "atexit.register(lambda: print('atexit ran'))\n"
         "print('before', flush=False); sys.stderr.write('to stderr')\n"
         "shutdown.leave(130)"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 130
    assert proc.stdout == "before\n" and proc.stderr == "to stderr"  # flushed, no atexit handler


_GC_CALLBACK_SWALLOWS = """
import gc, sys
from experiments import shutdown
{install}
state = {{"armed": True}}
def callback(phase, info):  # what an interrupt landing in jax's _xla_gc_callback does
    if phase == "start" and state["armed"]:
        state["armed"] = False
        raise KeyboardInterrupt
gc.callbacks.append(callback)
try:
    gc.collect()
    for _ in range(1000):  # 5 s or more: room for the 50 ms re-delivery on a busy machine
        [[] for _ in range(1000)]
        __import__("time").sleep(0.005)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    shutdown.leave(130)
print("ran to the end", flush=True)
"""


def _as_from_a_shell() -> None:
    """The child's SIGINT as a shell gives it: default action, not blocked. A child inherits an
    ignored or blocked SIGINT, and earlier tests in this process can leave it so (in the full
    suite the re-delivered Ctrl-C then never arrived, though the test passed alone)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@pytest.mark.pipeline
def test_an_interrupt_dropped_in_a_gc_callback_is_delivered_again():
    """CPython alone drops a KeyboardInterrupt raised in a gc callback ("Exception ignored"):
    handle_interrupts delivers it again."""
    code = _GC_CALLBACK_SWALLOWS.format(install="shutdown.handle_interrupts()")
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
        preexec_fn=_as_from_a_shell,
    )
    parent = (signal.getsignal(signal.SIGINT), signal.pthread_sigmask(signal.SIG_BLOCK, []))
    assert (proc.returncode, proc.stdout) == (130, "interrupted\n"), (proc.stderr, parent)
    assert "Exception ignored" not in proc.stderr
