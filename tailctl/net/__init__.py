"""The network side of the daemon (DESIGN §4; wire format in docs/protocol.md).

- `tailctl.net.protocol`: pure encode/decode of protocol v1, `ProtocolError` with a reason.
- `tailctl.net.gate`: the `Gate` every inbound datagram passes (allow-list, HMAC, seq and
  replay rules, value limits), counting each drop by reason.
- `tailctl.net.server`: `NetServer`, the asyncio UDP endpoint that hands accepted messages
  to the daemon and answers STATUS and SUBSCRIBE.
- `tailctl.net.client`: `TailClient`, the sending side for tools, tests and the quadruped.
- `tailctl.net.keyfile`: `load_key(cfg)`, the shared HMAC key.
"""
