"""Progress off a terminal: whole lines at most every `every` seconds and one at the end, no bar."""

import io

from last_ros.progress import Progress


def test_off_a_terminal_progress_is_whole_lines_with_what_is_left():
    out = io.StringIO()
    bar = Progress(4, "recording", "ep", file=out, every=0.0)
    bar.set_postfix(skipped=1)
    for _ in range(4):
        bar.update(1)
    bar.write("a line of its own")
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 6, lines
    assert lines[0].startswith("recording: 1/4 ep (25%), 0 s, about 0 s left, skipped=1"), lines
    assert lines[3].startswith("recording: 4/4 ep (100%), 0 s, skipped=1") and lines[4] == "a line of its own"
    quiet = io.StringIO()
    bar = Progress(4, "recording", "ep", file=quiet)  # the default spacing: only the closing line
    bar.update(2)
    bar.close()
    assert quiet.getvalue().startswith("recording: 2/4 ep (50%)") and quiet.getvalue().count("\n") == 1
    off = io.StringIO()
    bar = Progress(4, "recording", "ep", enabled=False, file=off)
    bar.update(4)
    bar.write("still said")
    bar.close()
    assert off.getvalue() == "still said\n"
