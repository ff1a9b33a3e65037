"""Device meshes, shardings and multi-host start-up on JAX's own distributed runtime.

Everything here is a thin layer over ``jax.sharding``: a one-axis mesh over the devices that
exist (``"data"``), a sharding that splits the leading (batch / pair) axis over it, and a
replicated sharding for parameters and optimiser state. The training steps and the GCC scoring
are ordinary ``jax.jit`` programs; given inputs placed with these shardings XLA partitions them
(GSPMD), so the same code runs on 1 device, on N devices of one host and on several hosts.

Must not: start its own process groups, use ``pmap``, or read the dataset itself (each process
reads its own shard through :func:`process_shard`).
"""

from __future__ import annotations

import logging
import os
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

log = logging.getLogger(__name__)

DATA_AXIS = "data"


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A one-axis mesh named ``"data"`` over ``devices`` (default: all global devices)."""
    devs = np.asarray(list(devices) if devices is not None else jax.devices())
    return Mesh(devs.reshape(-1), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Splits axis 0 over the mesh; other axes replicated."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array (parameters, optimiser state, scalars)."""
    return NamedSharding(mesh, P())


def pad_to_multiple(x: np.ndarray, multiple: int, axis: int = 0) -> tuple[np.ndarray, int]:
    """Pads ``x`` along ``axis`` with zeros to a multiple of ``multiple``.

    Returns:
      (padded array, original length). The caller masks or slices off the padded rows.
    """
    n = x.shape[axis]
    target = -(-n // multiple) * multiple
    if target == n:
        return x, n
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, target - n)
    return np.pad(x, pad), n


def shard_batch(tree: Any, mesh: Mesh) -> Any:
    """Places every array leaf with its leading axis split over ``mesh``.

    Leading sizes must be divisible by the mesh size (use :func:`pad_to_multiple`). Non-array
    leaves pass through. On a single process this is ``jax.device_put``; on several hosts each
    process passes its *local* rows and the global array is assembled from them.
    """
    sharding = batch_sharding(mesh)

    def put(x):
        if not isinstance(x, (np.ndarray, jax.Array)):
            return x
        if jax.process_count() == 1:
            return jax.device_put(x, sharding)
        return jax.make_array_from_process_local_data(sharding, np.asarray(x))

    return jax.tree.map(put, tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places every array leaf of ``tree`` on every device of ``mesh``."""
    return jax.device_put(tree, replicated(mesh))


def initialize(config: Any | None = None) -> bool:
    """Starts JAX's multi-host runtime when the config or the environment asks for it.

    Sources, in order: ``config.distributed`` (``coordinator_address``, ``num_processes``,
    ``process_id``, ``local_device_ids``), the standard environment variables
    ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``, and the cluster
    auto-detection of ``jax.distributed.initialize()`` (SLURM, TPU slices, Open MPI) when
    ``GEOADAPT_DISTRIBUTED=auto``. Single-host runs call nothing and return False.

    Returns:
      True when the distributed runtime was initialised here.
    """
    dist = getattr(config, "distributed", None) if config is not None else None
    kwargs: dict[str, Any] = {}
    if dist is not None and getattr(dist, "coordinator_address", ""):
        kwargs = dict(
            coordinator_address=dist.coordinator_address,
            num_processes=int(dist.num_processes),
            process_id=int(dist.process_id),
        )
        ids = getattr(dist, "local_device_ids", None)
        if ids:
            kwargs["local_device_ids"] = [int(i) for i in ids]
    elif os.environ.get("JAX_COORDINATOR_ADDRESS"):
        kwargs = dict(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
            process_id=int(os.environ["JAX_PROCESS_ID"]),
        )
    elif os.environ.get("GEOADAPT_DISTRIBUTED", "") != "auto":
        return False
    jax.distributed.initialize(**kwargs)
    log.info(
        "distributed: process %d of %d, %d local / %d global devices",
        jax.process_index(), jax.process_count(), jax.local_device_count(), jax.device_count(),
    )
    return True


def process_shard(num_items: int, process_index: int | None = None,
                  process_count: int | None = None) -> np.ndarray:
    """The contiguous slice of ``range(num_items)`` this process reads and writes.

    Every process gets ``ceil(num_items / process_count)`` slots; the last may be shorter.
    """
    pi = jax.process_index() if process_index is None else process_index
    pc = jax.process_count() if process_count is None else process_count
    per = -(-num_items // pc)
    return np.arange(pi * per, min(num_items, (pi + 1) * per))


def is_main_process() -> bool:
    """True on the process that merges shards and writes the run's shared outputs."""
    return jax.process_index() == 0

