"""The analysis modules import no I/O library and no plotting stack until they need one."""

from __future__ import annotations

import json
import subprocess
import sys

MODULES = [
    "hil.analysis.metrics",
    "hil.analysis.transparency",
    "hil.analysis.network",
    "hil.analysis.passivity",
    "hil.analysis.frf",
    "hil.analysis.timing",
    "hil.analysis.figures",
    "hil.analysis.report",
    "hil.analysis.render",
    "hil.analysis.load",
    "hil.cli.analyze",
]
FORBIDDEN = ("zenoh", "can", "mcap", "matplotlib")


def test_analysis_modules_are_light_at_import():
    code = (
        "import importlib, json, sys\n"
        f"for name in {MODULES!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    bad = sorted(m for m in json.loads(out) if m.split(".")[0] in FORBIDDEN)
    assert bad == [], f"analysis modules pulled in I/O or plotting libraries at import: {bad}"
