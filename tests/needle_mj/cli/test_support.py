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
    assert lines[0] == "epoch 1/25  val 1  elapsed 2 s"  # no rate yet
    # 2 s a step since the first: at step 10, 15 steps left, 30 s
    assert lines[1] == "epoch 10/25  val 10  elapsed 20 s, ETA 30 s"
    assert lines[-1] == "epoch 25/25  val 25  elapsed 50 s, done"


def test_the_eta_leaves_out_the_time_before_the_first_step():
    buf, t = io.StringIO(), [0.0]
    p = ProgressLines("evaluation", every=1, out=Console(file=buf, width=200), clock=lambda: t[0])
    t[0] = 100.0  # loading, the closed form, starting workers
    p.update(6, 60)  # a generation of 6 reported at once
    t[0] = 112.0
    p.update(12, 60)
    assert buf.getvalue().splitlines()[-1] == "evaluation 12/60  elapsed 1 min 52 s, ETA 1 min 36 s"  # 2 s each × 48


def test_an_upper_bound_says_at_most_and_a_slow_step_forces_a_line():
    lines = _lines(100, 3, 600, dt_s=40.0, upper_bound=True)  # every step is over the 30 s interval
    assert [l.split()[1] for l in lines] == ["1/600", "2/600", "3/600"]
    assert lines[1].endswith("ETA at most 6 h 38 min")  # 40 s × 598


def test_duration_text():
    assert [duration_text(s) for s in (0.4, 59, 61, 3599, 3661)] == ["0 s", "59 s", "1 min 01 s", "59 min 59 s", "1 h 01 min"]
