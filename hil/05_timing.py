#!/usr/bin/env python3
"""HIL: the daemon's loop bench on the rig's own buses.

Tick lateness, I²C/SPI transfer times, CPU, and a warning when I²C runs below 400 kHz.

Run on the Pi with the tail connected, with the Python of tailctl's venv:
`/opt/tailctl/venv/bin/python hil/05_timing.py`; add `--sim` to run it on the digital twin,
`--help` for the options. Prints PASS/FAIL with its figures and writes JSON + Markdown results
to hil-results/.
"""

import sys

from tailctl.cli import main

raise SystemExit(main(["check", "timing", *sys.argv[1:]]))
