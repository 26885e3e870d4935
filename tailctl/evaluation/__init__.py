"""Offline evaluation of the PPC (needs the ``sim`` extra for the twin and the plots).

- `evaluate`, `scoring`, `report`   `tailctl eval`: FK-simulation and closed loop on the twin
- `demo`       `tailctl demo`: the daemon on the twin, shapes streamed over UDP
- `oracle`     `tailctl eval --sim --oracle`: aims learned over repeated runs, the headroom
"""
