"""needle_mj.cli.support's plain progress lines (what a redirected command prints)."""

from __future__ import annotations

import io

from rich.console import Console

from needle_mj.cli.support import ProgressLines, duration_text


def _lines(every, steps, total, dt_s=2.0, **kw):
    buf = io.StringIO()
    t = [0.0]
    p = ProgressLines("epoch", every=every, out=Console(file=buf, width=200), clock=lambda: t[0], **kw)
    for k in range(1, steps + 1):
        t[0] += dt_s
        p.update(k, total, f"val {k}")
    return buf.getvalue().splitlines()


def test_a_line_on_the_first_every_nth_and_last_step_with_the_mean_rate_eta():
    lines = _lines(10, 25, 25)
    assert [l.split()[1] for l in lines] == ["1/25", "10/25", "20/25", "25/25"]
    # 2 s a step: at step 10, 20 s elapsed and 15 steps left, 30 s
    assert lines[1] == "epoch 10/25  val 10  elapsed 20 s, ETA 30 s"
    assert lines[-1] == "epoch 25/25  val 25  elapsed 50 s, done"


def test_an_upper_bound_says_at_most_and_a_slow_step_forces_a_line():
    lines = _lines(100, 3, 600, dt_s=40.0, upper_bound=True)  # every step is over the 30 s interval
    assert [l.split()[1] for l in lines] == ["1/600", "2/600", "3/600"]
    assert lines[0].endswith("ETA at most 6 h 39 min")  # 40 s × 599


def test_duration_text():
    assert [duration_text(s) for s in (0.4, 59, 61, 3599, 3661)] == ["0 s", "59 s", "1 min 01 s", "59 min 59 s", "1 h 01 min"]
