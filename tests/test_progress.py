"""Progress on stderr: totals that read, a rate and an ETA; one line per interval off a terminal,
redrawn in place on one; CELL_NO_PROGRESS=1 silences it."""
import io

from cell.core.progress import LINE_EVERY_S, Progress, clock, human


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_totals_read_at_any_size():
    assert human(12) == "12" and human(10240) == "10.2k" and human(100_000) == "100k" and human(3e6) == "3M"
    assert clock(75) == "1:15" and clock(3725) == "1:02:05" and clock(float("inf")) == "?"


def test_off_a_terminal_one_line_per_interval_with_rate_and_eta():
    out, now = io.StringIO(), Clock()
    with Progress("train", 100_000, "steps", stream=out, enabled=True, now=now) as bar:
        for _ in range(10):
            now.t += LINE_EVERY_S / 2
            bar.update(1000)
    lines = out.getvalue().strip().splitlines()
    assert len(lines) == 6                              # every other update, and the last line at the end
    assert "10k/100k steps (10%)" in lines[-1] and "ETA 22:30" in lines[-1] and "66.7 steps/s" in lines[-1]


def test_a_terminal_redraws_one_line():
    class Tty(io.StringIO):
        def isatty(self):
            return True
    out, now = Tty(), Clock()
    bar = Progress("eval", 4, "episodes", stream=out, enabled=True, now=now)
    for _ in range(4):
        now.t += 1
        bar.update()
    bar.close()
    text = out.getvalue()
    assert text.count("\r") == 5 and text.endswith("\n") and text.count("\n") == 1
    assert "4/4 episodes (100%)" in text


def test_cell_no_progress_silences_it(monkeypatch):
    monkeypatch.setenv("CELL_NO_PROGRESS", "1")
    out = io.StringIO()
    with Progress("eval", 3, stream=out) as bar:
        bar.update(3)
    assert out.getvalue() == ""
