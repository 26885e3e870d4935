#!/usr/bin/env python3
"""HIL: each of the 20 valves in turn, confirmed by ear (--yes: unattended) and by its own sensor.

Run on the Pi with the tail connected, with the Python of tailctl's venv:
`/opt/tailctl/venv/bin/python hil/02_valve_clicks.py`; add `--sim` to run it on the digital
twin, `--help` for the options. Prints PASS/FAIL with its figures and writes JSON + Markdown
results to hil-results/.
"""

import sys

from tailctl.cli import main

raise SystemExit(main(["check", "valves", *sys.argv[1:]]))
