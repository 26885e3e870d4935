"""Hardware-in-the-loop checks a lab runs on the Pi before trusting the daemon.

Each check runs on a `Bench`: the real buses, or the digital twin behind the mock buses
(``--sim``, so CI proves the checks work and that seeded faults make them fail). The scripts
in ``hil/`` are thin wrappers over `tailctl check <name>`.
"""
