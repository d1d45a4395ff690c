"""SignalStop: SIGINT/SIGTERM set an event, never deadlocking the interrupted thread."""
import os
import signal
import subprocess
import sys
import textwrap

from dea_twin.runtime.stop import SignalStop

# A signal handled while the main thread holds the event's internal lock, as
# Event.wait does for a moment on its way in and out. A handler calling
# Event.set() waits forever there; the child process is then killed by the timeout.
_HELD_LOCK = textwrap.dedent("""
    import os, signal, sys
    from dea_twin.runtime.stop import SignalStop
    s = SignalStop()
    with s.event._cond:
        os.kill(os.getpid(), signal.{sig})
        x = [0] * 10          # bytecodes: the Python-level handler runs here
    ok = s.event.wait(10.0)
    s.restore()
    print("set" if ok else "not set")
""")


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=30)


def test_a_signal_while_the_event_lock_is_held_still_sets_the_event():
    for sig in ("SIGINT", "SIGTERM"):
        r = _run(_HELD_LOCK.format(sig=sig))
        assert r.returncode == 0 and r.stdout.strip() == "set", (sig, r.stdout, r.stderr)


def test_the_naive_handler_does_deadlock_there():
    """The case above is real: Event.set() from the handler never returns."""
    code = textwrap.dedent("""
        import faulthandler, os, signal, threading
        e = threading.Event()
        signal.signal(signal.SIGINT, lambda *_: e.set())
        faulthandler.dump_traceback_later(2.0, exit=True)   # exits 1 when stuck
        with e._cond:
            os.kill(os.getpid(), signal.SIGINT)
            x = [0] * 10
        print("returned")
    """)
    r = _run(code)
    assert r.returncode == 1 and "returned" not in r.stdout, (r.returncode, r.stdout)


def test_restore_gives_the_previous_handlers_back_and_is_idempotent():
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    s = SignalStop()
    assert signal.getsignal(signal.SIGINT) is not before[signal.SIGINT]
    os.kill(os.getpid(), signal.SIGTERM)
    assert s.event.wait(10.0)
    s.restore()
    s.restore()
    assert {k: signal.getsignal(k) for k in before} == before
    assert not s._watcher.is_alive()


def test_as_a_context_manager_and_twice_in_a_row():
    before = signal.getsignal(signal.SIGINT)
    for _ in range(2):
        with SignalStop() as s:
            assert not s.event.is_set()
            os.kill(os.getpid(), signal.SIGINT)
            assert s.event.wait(10.0)
    assert signal.getsignal(signal.SIGINT) is before


# SIGINT delivered to a thread other than the main one (the kernel may choose any
# thread that does not block it) only flags the main thread: one blocked in an
# unbounded Event.wait() never runs the handler (the child below, with
# `s.event.wait()` in place of `s.wait()`, is ended by faulthandler, exit 1). The
# kicker sends the signal once the main thread sits in the lock's acquire, so that
# the plain wait would be stuck; SignalStop.wait() returns whatever the timing.
_OTHER_THREAD = textwrap.dedent("""
    import faulthandler, signal, sys, threading, time
    from dea_twin.runtime.stop import SignalStop
    s = SignalStop()
    main = threading.main_thread().ident
    t = threading.Thread(target=lambda: time.sleep(8.0), daemon=True)
    t.start()

    def kick():
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            f = sys._current_frames().get(main)
            if f is not None and f.f_code.co_name == "wait" and "acquire" in (
                    open(f.f_code.co_filename).readlines()[f.f_lineno - 1]):
                break
            time.sleep(0.01)
        time.sleep(0.05)
        signal.pthread_kill(t.ident, signal.SIGINT)

    threading.Thread(target=kick, daemon=True).start()
    faulthandler.dump_traceback_later(5.0, exit=True)
    s.wait()
    print("stopped", s.signum == signal.SIGINT)
""")


def test_a_signal_to_another_thread_stops_the_main_threads_wait():
    r = _run(_OTHER_THREAD)
    assert r.returncode == 0 and r.stdout.split() == ["stopped", "True"], (r.stdout, r.stderr)
