#!/usr/bin/env python3
"""HIL: both expanders answer, both AD7606 read, every sensor at ambient ±5 kPa, supply plausible.

Run on the Pi with the tail connected, with the Python of tailctl's venv:
`/opt/tailctl/venv/bin/python hil/01_bus_check.py`; add `--sim` to run it on the digital twin,
`--help` for the options. Prints PASS/FAIL with its figures and writes JSON + Markdown results
to hil-results/.
"""

import sys

from tailctl.cli import main

raise SystemExit(main(["check", "bus", *sys.argv[1:]]))
