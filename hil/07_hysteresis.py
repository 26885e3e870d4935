#!/usr/bin/env python3
"""HIL: reciprocating sweeps with the tip IMU (paper §IV.E): hysteresis rate per direction.

Needs the WitMotion IMU at the tail tip (config `imu.device`, 100 Hz angle output). Run on the
Pi: `/opt/tailctl/venv/bin/python hil/07_hysteresis.py`; add `--sim` to run it on the digital
twin, `--help` for the options. Prints PASS/FAIL with its figures and writes JSON + Markdown
results to hil-results/.
"""

import sys

from tailctl.cli import main

raise SystemExit(main(["check", "hysteresis", *sys.argv[1:]]))
