"""The README's example, run as the README shows it, prints what the README says it prints.

The code block under "## Example" is executed as it stands (in a temporary directory: it writes tip.png), and
its output is compared with the block under "It prints": the design line as a string (J to four digits, the
spectral abscissa to four, the converged flag), the two elastic energy ratios as numbers to 1e-6 relative
(the README prints them in full; the factor of about 30 between them is the example's claim).
"""

import contextlib
import io
import pathlib
import re

import matplotlib
import pytest

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _example():
    text = README.read_text()
    section = text[text.index("## Example"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    printed = re.search(r"It prints\n\n```\n(.*?)```", section, re.S).group(1).strip().splitlines()
    return code, printed


def test_readme_example_prints_what_the_readme_says(tmp_path, monkeypatch):
    matplotlib.use("Agg")
    code, expected = _example()
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(README), "exec"), {"__name__": "readme_example"})
    lines = out.getvalue().strip().splitlines()
    assert len(lines) == len(expected) == 3, lines
    assert lines[0] == expected[0]
    for got, want in zip(lines[1:], expected[1:]):
        name, value = got.rsplit(" ", 1)
        want_name, want_value = want.rsplit(" ", 1)
        assert name == want_name
        assert float(value) == pytest.approx(float(want_value), rel=1e-6), (got, want)
    assert (tmp_path / "tip.png").stat().st_size > 0
