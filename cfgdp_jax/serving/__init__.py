"""Serving a trained policy over the network: `cfgdp serve` (server.py), the wire format
(protocol.py, numpy + msgpack only; the client package clients/python keeps its own copy), the
per-connection session with its safety limits (session.py) and the closed loop through clients (loop.py). docs/serving.md."""
