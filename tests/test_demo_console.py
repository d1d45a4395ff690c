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

import numpy as np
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
    assert twin.held_kernel is kernel.run_held_ws7 and uncached([twin.held_kernel]) == []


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


def test_a_first_configure_says_it_compiles_once_and_a_demo_around_it_says_it_alone(monkeypatch):
    from dea_twin import jitcache
    fake = SimpleNamespace(py_func=test_a_first_configure_says_it_compiles_once_and_a_demo_around_it_says_it_alone)
    monkeypatch.setattr(jitcache, "kernels_for", lambda integ: [fake])
    steps = []
    integ = SimpleNamespace(advance_held=lambda u, n: steps.append((u, n)),
                            reset=lambda k0: steps.append(("reset", k0)))
    lines: list[str] = []
    say = lambda text, flush=False: lines.append(text)   # noqa: E731
    jitcache.warm_up(integ, prog="dea-twin node", print_fn=say)   # what the node's configure does
    assert steps == [(0.0, 1), ("reset", 0)]
    assert len(lines) == 2 and lines[0].startswith("dea-twin node: compiling the numba kernels")
    lines.clear()
    with CompileNotice("dea-twin demo", [fake], 15.0, print_fn=say, stream=io.StringIO()):
        jitcache.warm_up(integ, prog="dea-twin node", print_fn=say)
    assert len(lines) == 2 and all(x.startswith("dea-twin demo: ") for x in lines), lines


def _filter_kernel():   # a stand-in kernel: its name is what the notice shows
    pass


def test_a_configure_with_the_estimator_warms_its_filter_inside_the_same_notice(monkeypatch):
    from dea_twin import jitcache
    from dea_twin.observer import _kernels as K
    assert jitcache.observer_kernels() == [K.aug_jacobian, K.propagate_cov, K.joseph_update,
                                           K.is_spd, K.symmetrize]
    fake = SimpleNamespace(py_func=test_a_configure_with_the_estimator_warms_its_filter_inside_the_same_notice)
    monkeypatch.setattr(jitcache, "kernels_for", lambda integ: [fake])
    monkeypatch.setattr(jitcache, "observer_kernels",
                        lambda: [SimpleNamespace(py_func=_filter_kernel)])
    steps = []
    integ = SimpleNamespace(advance_held=lambda u, n: steps.append((u, n)),
                            reset=lambda k0: steps.append(("reset", k0)))
    lines: list[str] = []

    def observer():
        steps.append(("observer", len(lines)))
    jitcache.warm_up(integ, prog="dea-twin node", observer=observer,
                     print_fn=lambda text, flush=False: lines.append(text))
    # the filter is warmed after the twin's step, while the notice is open (said, not done)
    assert steps == [(0.0, 1), ("observer", 1), ("reset", 0)]
    assert len(lines) == 2 and lines[0].startswith(
        "dea-twin node: compiling the numba kernels (test_a_configure_with_the_estimator_warms_"
        "its_filter_inside_the_same_notice, _filter_kernel), once: ~26 s"), lines
    assert lines[1].startswith("dea-twin node: compiled in ")


def test_each_integrator_names_the_kernels_its_first_step_needs():
    from dea_twin.bank import BankIntegrator
    from dea_twin.bank import kernel as bank_kernel
    from dea_twin.jitcache import kernels_for
    p = resolve("vhb4910").params
    assert kernels_for(FixedStepDP5(p, 1e-4)) == [kernel.run_held_ws7]
    assert kernels_for(FixedStepDP5(p.replace(amplifier_slew_V_s=1e6), 1e-4)) == [kernel.run_amp]
    assert kernels_for(BankIntegrator([p, p], 1e-4)) == [bank_kernel.run_bank,
                                                         bank_kernel.message_rows]
    assert kernels_for(BankIntegrator([p], 1e-4)) == [kernel.run]   # the scalar route
    # the python backend compiles nothing: a cold cache is no reason to say "compiling"
    assert kernels_for(FixedStepDP5(p, 1e-4, backend="python")) == []
    assert kernels_for(BankIntegrator([p, p], 1e-4, backend="python")) == []


def test_a_bank_s_warm_up_compiles_the_one_signature_its_messages_take():
    """A bank node's first state must not compile: the warm-up before the clock compiles (or
    loads) the message loop with the argument types `bank_message_arrays` passes."""
    from dea_twin import jitcache
    from dea_twin.bank import BankIntegrator
    from dea_twin.bank import kernel as bank_kernel
    from dea_twin.model import pack
    from dea_twin.runtime.layout import bank_message_arrays
    p = resolve("vhb4910").params
    bank = BankIntegrator([p, p.replace(mu_alpha_Pa=16000.0), p], 1e-4)
    jitcache.warm_up(bank, prog="test", print_fn=lambda *a, **k: None)
    sigs = list(bank_kernel.message_rows.signatures)
    assert len(sigs) == 1
    bank.advance_held(np.array([1000.0, 2000.0, 3000.0]), 20)
    PT = np.stack([pack(q) for q in bank.params], axis=1)
    bank_message_arrays(bank.y, bank.f, np.array([1000.0, 2000.0, 3000.0]), PT,
                        (bank.y[:, 0], np.full(3, 1000.0), 1e-4))
    bank_message_arrays(bank.y, bank.f, np.zeros(3), PT, None)
    assert list(bank_kernel.message_rows.signatures) == sigs


def test_numba_gets_a_cache_directory_where_it_could_write_none(tmp_path):
    from dea_twin.jitcache import cache_dir_fallback
    blocked = tmp_path / "a_file"
    blocked.write_text("")   # nothing can be created below a file, not even by root
    assert cache_dir_fallback(tmp_path / "pkg", blocked / "numba", env={}) is None
    assert cache_dir_fallback(blocked / "pkg", tmp_path / "cache", env={}) is None
    assert cache_dir_fallback(blocked / "pkg", blocked / "numba",
                              env={"NUMBA_CACHE_DIR": "/x"}) is None
    d = cache_dir_fallback(blocked / "pkg", blocked / "numba", env={})
    assert d is not None and "dea_twin-numba-cache" in d


def test_warmup_names_a_bad_kernel_set_in_one_line():
    r = subprocess.run([sys.executable, "-m", "dea_twin", "warmup", "--only", "twin,nope"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == ("dea-twin warmup: error: unknown kernel set 'nope' in `--only` "
                                "(known: twin, bank, observer)")


@pytest.mark.skipif(not kernel.NUMBA, reason="numba is not in use")
def test_warmup_loads_what_is_cached_and_says_so():
    FixedStepDP5(resolve("vhb4910").params, 1e-4).advance_held(0.0, 1)
    r = subprocess.run([sys.executable, "-m", "dea_twin", "warmup", "--only", "bank"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("dea-twin warmup: compiling what is not cached yet (bank)")
    assert lines[1].startswith("  bank: ") and " in " in lines[1]
    assert lines[-1].startswith("dea-twin warmup: done in ")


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
    assert with_filter == ("['run_held_ws7', 'aug_jacobian', 'propagate_cov', 'joseph_update', 'is_spd', "
                           "'symmetrize']")
    assert without == "['run_held_ws7']"   # the twin node's batch call (held_kernel)
