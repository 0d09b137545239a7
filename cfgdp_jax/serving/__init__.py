"""Serving a trained policy over the network: `cfgdp serve` (server.py), the wire format
(protocol.py, numpy + msgpack only, shared with cfgdp_jax/client.py), the per-connection
session (session.py) and the closed loop through clients (loop.py). docs/serving.md."""
