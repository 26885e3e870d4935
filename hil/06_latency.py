#!/usr/bin/env python3
"""HIL: end-to-end latency from a UDP set-point datagram to the valve write, measured on the Pi.

Run on the Pi with the tail connected, with the Python of tailctl's venv:
`/opt/tailctl/venv/bin/python hil/06_latency.py`; add `--sim` to run it on the digital twin,
`--help` for the options. Prints PASS/FAIL with its figures and writes JSON + Markdown results
to hil-results/.
"""

import sys

from tailctl.cli import main

raise SystemExit(main(["check", "latency", *sys.argv[1:]]))
