"""cfgdp_client: the robot-side client of `cfgdp serve` (numpy, msgpack, websockets 10-17;
Python >= 3.8). The protocol it speaks: docs/serving.md of the cfgdp_jax repository."""

from __future__ import annotations

from cfgdp_client.chunks import ChunkRunner
from cfgdp_client.client import HandshakeError, PendingAct, PolicyClient, ServerError
from cfgdp_client.features import blank_observation, camera_sizes, check_observation, robot_features
from cfgdp_client.images import preprocess_image
from cfgdp_client.protocol import PROTOCOL, ProtocolError, pack, unpack

__version__ = "0.2.0"
__all__ = ["PolicyClient", "PendingAct", "ServerError", "HandshakeError", "ProtocolError", "ChunkRunner",
           "preprocess_image", "pack", "unpack", "PROTOCOL", "blank_observation", "camera_sizes",
           "check_observation", "robot_features"]
