"""CI runs the README's test command, and that command lints with ruff before the tests.

``.ci/run`` takes the command between the README's ``ci:test`` markers; the test runs the
script's own extraction (its ``cmd=$(...)`` line, nothing that installs or deletes) and checks
what it yields, so a README edit that drops ``ruff check`` or a script that stops reading the
block fails here rather than leaving the lint configured in ``pyproject.toml`` and never run.
"""

from __future__ import annotations

import re
import subprocess
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _ci_command() -> str:
    """The test command ``.ci/run`` extracts from the README, by the script's own ``cmd=`` line."""
    script = (ROOT / ".ci" / "run").read_text()
    (line,) = [ln for ln in script.splitlines() if ln.startswith("cmd=$(")]
    proc = subprocess.run(["bash", "-c", f'set -euo pipefail; {line}; printf %s "$cmd"'], cwd=ROOT,
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_ci_runs_the_readme_command_with_ruff_before_pytest():
    cmd = _ci_command()
    assert cmd == ("python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/ruff check . && "
                   ".venv/bin/python -m pytest")
    steps = [s.strip() for s in cmd.split("&&")]
    # each step gates the next: a lint failure stops the run before the tests
    assert steps.index(".venv/bin/ruff check .") < steps.index(".venv/bin/python -m pytest")
    script = (ROOT / ".ci" / "run").read_text()
    assert 'bash -euo pipefail -c "$cmd"' in script


def test_the_test_extra_installs_the_ruff_the_configuration_is_for():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    (ruff,) = [r for r in meta["project"]["optional-dependencies"]["test"] if re.match(r"ruff\b", r)]
    assert re.fullmatch(r"ruff>=\d+\.\d+,<\d+", ruff), ruff
    lint = meta["tool"]["ruff"]["lint"]
    assert {"E", "F", "I", "B"} <= set(lint["select"])
