#!/usr/bin/env python3
"""HIL: inflate every channel to 140 kPa, shut both valves, kPa/min decay over 30 s.

Run on the Pi with the tail connected, with the Python of tailctl's venv:
`/opt/tailctl/venv/bin/python hil/03_leak_test.py`; add `--sim` to run it on the digital twin,
`--help` for the options. Prints PASS/FAIL with its figures and writes JSON + Markdown results
to hil-results/.
"""

import sys

from tailctl.cli import main

raise SystemExit(main(["check", "leak", *sys.argv[1:]]))
