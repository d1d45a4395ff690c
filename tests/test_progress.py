"""The progress bar of the long commands: at most ten updates a second on a terminal, whole
lines every ten seconds in a log, the full bar once."""
import io

from dea_twin import cli_support
from dea_twin.cli_support import Progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _clock(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(cli_support.time, "perf_counter", lambda: now[0])
    return now


def test_updates_are_throttled_to_ten_a_second(monkeypatch):
    now = _clock(monkeypatch)
    buf = _Terminal()
    bar = Progress("x", delay_s=1.0, stream=buf, eta=False)
    for i in range(200):                      # 2 s in steps of 10 ms, half of it done
        now[0] = i * 0.01
        bar(0.5, f"run {i}")
    assert buf.getvalue().count("\r") == 10   # nothing in the first second, then one per 0.1 s


def test_the_full_bar_is_drawn_once_not_at_every_later_call(monkeypatch):
    """A fit reports every model run of its refit and covariance at 100 %: one line, then
    the throttle again (before, each of those ~1500 calls wrote a line)."""
    now = _clock(monkeypatch)
    buf = _Terminal()
    bar = Progress("fit", delay_s=0.0, stream=buf, eta=False)
    now[0] = 5.0
    bar(0.9, "start 4/4")
    now[0] = 5.01
    bar(1.0, "covariance")                    # drawn at once, though 10 ms after the last
    for i in range(1000):
        bar(1.0, f"covariance, {i} runs")     # the same instant: none drawn
    out = buf.getvalue()
    assert out.count("\r") == 2 and "[" + "#" * 30 + "]" in out
    bar.close()
    assert buf.getvalue().endswith("\n")


def test_a_log_gets_whole_lines_every_ten_seconds_and_no_carriage_return(monkeypatch):
    now = _clock(monkeypatch)
    log = io.StringIO()                       # a file or a pipe: no terminal
    bar = Progress("simulate", delay_s=1.0, stream=log)
    for i in range(3001):                     # 30 s in steps of 10 ms
        now[0] = i * 0.01
        bar(i / 3000)
    bar.close()
    lines = log.getvalue().split("\n")
    assert "\r" not in log.getvalue() and lines[-1] == ""
    # at 1 s (after the delay), 11 s, 21 s, and the full bar at 30 s
    assert [ln.split("%")[0].split("]")[-1].strip() for ln in lines[:-1]] == [
        "3.3", "36.7", "70.0", "100.0"]
    assert all(ln.startswith("simulate [") for ln in lines[:-1])
