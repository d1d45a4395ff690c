"""What the demos print while they run: the compile notice and the live status line.

The compile notice is only printed when numba's own cache index says a kernel will be
compiled; the live status line only on a terminal. Both without ROS.
"""
from __future__ import annotations

import io
import os
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import pytest

from dea_twin import kernel
from dea_twin.config import resolve
from dea_twin.integrate import FixedStepDP5
from dea_twin.jitcache import CompileNotice, uncached
from dea_twin.node.demo import LiveStatus


class _Tty(io.StringIO):
    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()

    def isatty(self) -> bool:
        return True

    def write(self, s: str) -> int:
        with self.lock:
            return super().write(s)


def _wait_for(pred, timeout_s: float = 20.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < t_end, "timed out"
        time.sleep(0.01)


@pytest.mark.skipif(not kernel.NUMBA, reason="numba is not in use")
def test_a_loaded_kernel_is_not_reported_as_compiling():
    twin = FixedStepDP5(resolve("vhb4910").params, 1e-4)
    twin.advance_held(0.0, 1)              # compiled now (and cached) or loaded from the cache
    assert uncached([kernel.run]) == []


@pytest.mark.skipif(not kernel.NUMBA, reason="numba is not in use")
def test_an_empty_cache_is_reported_as_compiling(tmp_path):
    # only the cache index is read: nothing is compiled here
    code = "from dea_twin import kernel; from dea_twin.jitcache import uncached; " \
           "print(uncached([kernel.run]))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path)))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "['run']"


def test_plain_python_functions_are_never_compiled():
    def plain():   # what the kernels are without numba (or with DEA_TWIN_DISABLE_NUMBA=1)
        return 0
    assert uncached([plain]) == []


def test_the_notice_says_compiling_and_how_long_it_took():
    fake = SimpleNamespace(py_func=test_the_notice_says_compiling_and_how_long_it_took)
    lines: list[str] = []
    say = lambda text, flush=False: lines.append(text)   # noqa: E731
    with CompileNotice("dea-twin demo", [fake], 15.0, print_fn=say, stream=io.StringIO()):
        pass
    assert len(lines) == 2, lines
    assert lines[0].startswith("dea-twin demo: compiling the numba kernels (test_the_notice")
    assert "once: ~15 s" in lines[0] and lines[1].startswith("dea-twin demo: compiled in ")
    lines.clear()
    with CompileNotice("dea-twin demo", [], 15.0, print_fn=say, stream=_Tty()):
        pass
    assert lines == []   # nothing to compile: nothing said


def test_a_block_that_compiled_nothing_does_not_say_compiled():
    # a dispatcher that was never called in this process: no signatures (a failed configure)
    fake = SimpleNamespace(py_func=test_a_block_that_compiled_nothing_does_not_say_compiled,
                           signatures=[])
    lines: list[str] = []
    with CompileNotice("dea-twin node", [fake], 20.0,
                       print_fn=lambda text, flush=False: lines.append(text),
                       stream=io.StringIO()):
        pass
    assert len(lines) == 1 and "compiling the numba kernels" in lines[0], lines


def test_on_a_terminal_the_notice_counts_the_seconds_in_place():
    fake = SimpleNamespace(py_func=test_on_a_terminal_the_notice_counts_the_seconds_in_place)
    tty, lines = _Tty(), []
    with CompileNotice("dea-twin demo", [fake], 15.0,
                       print_fn=lambda text, flush=False: lines.append(text), stream=tty):
        _wait_for(lambda: "compiling ..." in tty.getvalue())   # after a second
    assert len(lines) == 2 and "\n" not in tty.getvalue()
    assert tty.getvalue().startswith("\r  compiling ... ") and tty.getvalue().endswith("\r\x1b[K")


def _engine():
    st = SimpleNamespace(t_s=0.0, sim_over_wall_run=0.99998, u_held_V=2345.0, fault="")
    return SimpleNamespace(stats=lambda new_period=False: st, st=st)


def test_the_live_status_is_one_line_rewritten_on_a_terminal():
    eng = _engine()
    tty = _Tty()
    with LiveStatus(eng, 60.0, stream=tty, period_s=0.01) as status:
        eng.st.t_s = 12.3456
        _wait_for(lambda: "12.35 s" in tty.getvalue())
    out = tty.getvalue()
    assert status.enabled and "\n" not in out
    assert out.startswith("\r  t = ") and out.endswith("\r\x1b[K")   # cleared at the end
    assert "of 60 s   sim/wall 0.99998   U =  2345.0 V" in out


def test_the_live_status_prints_nothing_when_not_a_terminal():
    plain = io.StringIO()
    with LiveStatus(_engine(), 60.0, stream=plain, period_s=0.01) as status:
        pass
    assert not status.enabled and plain.getvalue() == ""


@pytest.mark.skipif(not kernel.NUMBA, reason="numba is not in use")
def test_the_observer_demo_s_notice_names_the_filter_kernels_on_an_empty_cache(tmp_path):
    # only the cache index is read: nothing is compiled here
    code = ("from dea_twin.node.demo import kernel_notice; "
            "n = kernel_notice(bank=False, observer=True, print_fn=print); print(n.names); "
            "print(kernel_notice(bank=False, print_fn=print).names)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path)))
    assert r.returncode == 0, r.stderr
    with_filter, without = r.stdout.strip().splitlines()
    assert with_filter == ("['run', 'aug_jacobian', 'propagate_cov', 'joseph_update', 'is_spd', "
                           "'symmetrize']")
    assert without == "['run']"
