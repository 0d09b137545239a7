"""Data parallelism over the local devices with `jax.sharding` (docs/policies.md, "Several GPUs").

One mesh axis, `data`. The training state (parameters, EMA, optimiser state) and the
device-resident dataset are replicated on every device; the batch gathered inside the jitted
step is constrained to be split along its leading axis, so XLA's SPMD partitioner runs each
device's share of the forward and backward pass and all-reduces the gradients. The step is the
same function on one device (a mesh of one, where the constraint is a no-op) and on many.

`train.devices` chooses the devices: `all` (every local device; the default), or a count `N`
(the first N). One host only: checkpoints and logs are written from host memory by the one
process, so several hosts (`jax.distributed`) would need a process-0 writer first.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import numpy as np

from cfgdp_jax.config import ConfigError

AXIS = "data"


class Placement(NamedTuple):
    """Where the training arrays live: the mesh, the replicated and the batch-split shardings."""

    mesh: Mesh
    replicated: NamedSharding
    batch: NamedSharding

    @property
    def num_devices(self) -> int:
        return int(self.mesh.devices.size)

    def replicate(self, tree: Any, *, may_alias: bool | None = None) -> Any:
        return jax.device_put(tree, self.replicated, may_alias=may_alias)

    def constrain_batch(self, tree: Any) -> Any:
        """Inside jit: split every leaf of `tree` along its leading (batch) axis."""
        return jax.lax.with_sharding_constraint(tree, self.batch)


def select_devices(spec: str) -> list:
    """The devices named by `train.devices` ("all" or a positive count)."""
    devices = jax.local_devices()
    s = str(spec).strip().lower()
    if s == "all":
        return list(devices)
    try:
        n = int(s)
    except ValueError:
        raise ConfigError(f"train.devices={spec!r}: must be 'all' or a positive device count") from None
    if n < 1:
        raise ConfigError(f"train.devices={spec!r}: must be 'all' or a positive device count")
    if n > len(devices):
        raise ConfigError(f"train.devices={n}: only {len(devices)} device(s) here "
                          f"({devices[0].platform}); use train.devices=all")
    return list(devices[:n])


def make_placement(spec: str, batch_size: int) -> Placement:
    devices = select_devices(spec)
    if batch_size % len(devices):
        raise ConfigError(f"train.batch_size={batch_size}: must be divisible by the {len(devices)} "
                          f"devices of train.devices={spec} (each device takes an equal share)")
    mesh = Mesh(np.array(devices), (AXIS,))
    return Placement(mesh, NamedSharding(mesh, P()), NamedSharding(mesh, P(AXIS)))
