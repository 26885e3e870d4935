#!/usr/bin/env python3
"""HIL: inflate/deflate steps per channel: t90, overshoot, valve switches, suggested deadband.

Run on the Pi with the tail connected, with the Python of tailctl's venv:
`/opt/tailctl/venv/bin/python hil/04_step_response.py`; add `--sim` to run it on the digital
twin, `--help` for the options. Prints PASS/FAIL with its figures and writes JSON + Markdown
results to hil-results/.
"""

import sys

from tailctl.cli import main

raise SystemExit(main(["check", "step", *sys.argv[1:]]))
