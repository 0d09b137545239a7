"""Data parallelism over the local devices with `jax.sharding` (docs/policies.md, "Several GPUs").

One mesh axis, `data`. The training state (parameters, EMA, optimiser state) and the
device-resident dataset are replicated on every device; the batch gathered inside the jitted
step is constrained to be split along its leading axis, so XLA's SPMD partitioner runs each
device's share of the forward and backward pass and all-reduces the gradients. The step is the
same function on one device (a mesh of one, where the constraint is a no-op) and on many.

`train.devices` chooses the devices: `all` (every local device; the default), or a count `N`
(the first N). With several processes (cfgdp_jax/distributed.py) the mesh spans the chosen
devices of every process, in process order, so process p's devices hold rows
[p B / P, (p + 1) B / P) of a batch of B: each process gathers that share from the episodes it
holds (`local_batch`, over `local_mesh`) and `assemble_batch` makes the global array of it
without a copy. The training state stays replicated on every device of every process.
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

    # -- several processes ---------------------------------------------------------------------
    @property
    def local_mesh(self) -> Mesh:
        """This process's devices of the mesh, in mesh order (the whole mesh on one process)."""
        me = jax.process_index()
        return Mesh(np.array([d for d in self.mesh.devices.flat if d.process_index == me]), (AXIS,))

    @property
    def local_replicated(self) -> NamedSharding:
        return NamedSharding(self.local_mesh, P())

    @property
    def local_batch(self) -> NamedSharding:
        return NamedSharding(self.local_mesh, P(AXIS))

    def assemble_batch(self, tree: Any) -> Any:
        """This process's share of a batch (leaves split by `local_batch`) -> the global batch
        (split by `batch`), from the same device buffers."""
        n = jax.process_count()

        def one(x):
            shape = (x.shape[0] * n, *x.shape[1:])
            return jax.make_array_from_single_device_arrays(
                shape, self.batch, [s.data for s in x.addressable_shards])

        return jax.tree_util.tree_map(one, tree)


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
    if jax.process_count() > 1:  # the same count of every process (each runs this with one spec)
        n = len(devices)
        by_process = sorted({d.process_index for d in jax.devices()})
        devices = [d for p in by_process
                   for d in sorted((d for d in jax.devices() if d.process_index == p), key=lambda d: d.id)[:n]]
    if batch_size % len(devices):
        raise ConfigError(f"train.batch_size={batch_size}: must be divisible by the {len(devices)} "
                          f"devices of train.devices={spec} (each device takes an equal share)")
    mesh = Mesh(np.array(devices), (AXIS,))
    return Placement(mesh, NamedSharding(mesh, P()), NamedSharding(mesh, P(AXIS)))
