"""The progress bar of the long commands: at most ten updates a second, the full bar once."""
import io

from dea_twin import cli_support
from dea_twin.cli_support import Progress


def _clock(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(cli_support.time, "perf_counter", lambda: now[0])
    return now


def test_updates_are_throttled_to_ten_a_second(monkeypatch):
    now = _clock(monkeypatch)
    buf = io.StringIO()
    bar = Progress("x", delay_s=1.0, stream=buf, eta=False)
    for i in range(200):                      # 2 s in steps of 10 ms, half of it done
        now[0] = i * 0.01
        bar(0.5, f"run {i}")
    assert buf.getvalue().count("\r") == 10   # nothing in the first second, then one per 0.1 s


def test_the_full_bar_is_drawn_once_not_at_every_later_call(monkeypatch):
    """A fit reports every model run of its refit and covariance at 100 %: one line, then
    the throttle again (before, each of those ~1500 calls wrote a line)."""
    now = _clock(monkeypatch)
    buf = io.StringIO()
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
