"""The documentation's examples run (docs/examples/*.md, the pages of mkdocs.yml's "Examples").

Each page's ```python blocks are run in order, in one namespace, in a fresh working directory,
as a reader would paste them. A page states what its example claims in `assert`s, so a page
whose code runs but no longer shows what it says fails too. The Python examples of the README
and of the guide (docs/guide/) are these pages' (each block appears verbatim on a page), so
their code is what runs here. The strict build of the site itself (`mkdocs build --strict`) is a step of .ci/run.
"""

from __future__ import annotations

import importlib.util
import linecache
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "docs" / "examples").glob("*.md"))
BLOCK = re.compile(r"^```python\n(.*?)^```$", re.S | re.M)
# a page that needs an optional extra runs only where it is installed (module -> extra)
OPTIONAL = {"stable_baselines3": "rl"}


def python_blocks(text: str) -> list[str]:
    return BLOCK.findall(text)


def test_there_are_example_pages_with_code():
    assert {p.name for p in EXAMPLES} >= {"python-api.md", "estimators.md", "gymnasium.md", "onnx.md", "rl-training.md"}
    assert all(python_blocks(p.read_text()) for p in EXAMPLES)


GUIDE = sorted((ROOT / "docs" / "guide").glob("*.md"))


def test_every_python_example_of_the_readme_and_the_guide_is_on_an_example_page():
    pages = "\n".join(p.read_text() for p in EXAMPLES)
    shown = [(p.name, b) for p in [ROOT / "README.md", *GUIDE] for b in python_blocks(p.read_text())]
    assert len(GUIDE) >= 5 and len(shown) >= 5
    missing = [f"{name}: {b.splitlines()[0]}" for name, b in shown if b not in pages]
    assert not missing, f"python blocks not on a docs/examples page (so untested): {missing}"


@pytest.mark.parametrize("page", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_page_runs(page: Path, tmp_path, monkeypatch):
    blocks = python_blocks(page.read_text())
    code = []
    for k, b in enumerate(blocks):
        name = f"{page.relative_to(ROOT)} [python block {k + 1}]"
        linecache.cache[name] = (len(b), None, b.splitlines(True), name)  # tracebacks show the page's line
        code.append(compile(b, name, "exec"))
    for module, extra in OPTIONAL.items():
        if re.search(rf"^\s*(from|import) {module}\b", "\n".join(blocks), re.M) and importlib.util.find_spec(module) is None:
            pytest.skip(f"{page.name} needs {module} (pip install -e '.[{extra}]')")
    monkeypatch.chdir(tmp_path)  # the pages write runs/..., roll.onnx: keep them out of the checkout
    namespace: dict = {"__name__": "__docs_example__"}
    for c in code:
        exec(c, namespace)  # noqa: S102 - running the documentation's own code is the test


def readme_test_command(readme: str) -> str:
    """The line after "# 2. run the test suite" in the README's set-up block."""
    m = re.search(r"^# 2\. run the test suite[^\n]*\n([^\n]+)$", readme, re.M)
    assert m, "README lost its '# 2. run the test suite' step"
    return m.group(1).strip()


def test_ci_runs_exactly_the_readmes_test_command():
    """.ci/run's test step is the README's command 2, character for character, and it runs on
    every core (issue 22: the suite's wall time on the 2-core machine)."""
    command = readme_test_command((ROOT / "README.md").read_text())
    ci = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    runs = [ln for ln in ci if "-m pytest" in ln and not ln.startswith("#")]
    assert runs == [command], (runs, command)
    assert re.search(r"(^|\s)-n\s+\S+", command), command


def test_readme_test_command_parser_finds_the_command_and_notices_its_loss():
    text = "```bash\n# 2. run the test suite (on every core)\n.venv/bin/python -m pytest -q -n 2\n```\n"
    assert readme_test_command(text) == ".venv/bin/python -m pytest -q -n 2"
    with pytest.raises(AssertionError, match="lost"):
        readme_test_command(text.replace("# 2.", "# 3."))
