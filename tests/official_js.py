"""Foxglove's own libraries as the judge: runs the node scripts of ``tests/js`` (which import
``@mcap/core``, ``@foxglove/ws-protocol`` and ``ws`` at the versions pinned in
``tests/js/package-lock.json``) and returns what they print.

Missing node or node_modules fail the test with the command that fixes it: these checks are
the acceptance of files Foxglove opens and must not quietly stop running."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

JS = Path(__file__).parent / "js"
INSTALL = "npm ci --prefix tests/js --no-audit --no-fund --loglevel=error"


def run_node(script: str, *args: str) -> subprocess.CompletedProcess[str]:
    if shutil.which("node") is None:
        pytest.fail(
            "node is not on PATH: these tests need node 20+ and npm (then: " + INSTALL + ")"
        )
    packages = json.loads((JS / "package.json").read_text())["dependencies"]
    missing = [name for name in packages if not (JS / "node_modules" / name).is_dir()]
    if missing:
        pytest.fail(f"tests/js/node_modules lacks {', '.join(missing)}: run `{INSTALL}`")
    # The timeout only keeps a hung script from hanging CI; nothing is timed against it.
    return subprocess.run(
        ["node", str(JS / script), *args], capture_output=True, text=True, timeout=120
    )


def node_json(script: str, *args: str) -> dict[str, Any]:
    """The script's JSON report; a failed script fails the test with its stderr."""
    done = run_node(script, *args)
    assert done.returncode == 0, f"node {script} {' '.join(args)}:\n{done.stderr}"
    return json.loads(done.stdout)
