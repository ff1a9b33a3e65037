"""Device meshes, shardings and multi-host start-up on JAX's own distributed runtime.

Everything here is a thin layer over ``jax.sharding``: a one-axis mesh over the devices that
exist (``"data"``), a sharding that splits the leading (batch / pair) axis over it, and a
replicated sharding for parameters and optimiser state. The training steps and the GCC scoring
are ordinary ``jax.jit`` programs; given inputs placed with these shardings XLA partitions them
(GSPMD), so the same code runs on 1 device, on N devices of one host and on several hosts.

Must not: start its own process groups, use ``pmap``, read the dataset itself (each process
reads its own shard through :func:`process_shard`), or know what runs on the meshes (the
multi-process pseudo-label parts live in ``pseudo_labels.parts``).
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


def _is_key_array(x) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _put_global(x, sharding: NamedSharding):
    """``x`` (the same full value on every process) as one global array with ``sharding``.

    ``jax.make_array_from_callback`` asks for the slice of each *addressable* device only, so
    this works whether or not the mesh spans other processes.
    """
    if _is_key_array(x):
        impl = jax.random.key_impl(x)
        return jax.random.wrap_key_data(_put_global(jax.random.key_data(x), sharding), impl=impl)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def _leading_check(path, x, d: int):
    if np.ndim(x) == 0 or x.shape[0] % d:
        name = jax.tree_util.keystr(path) or "<leaf>"
        raise ValueError(
            f"shard_batch: leaf {name} has shape {np.shape(x)}; its leading (batch) axis must be a "
            f"multiple of the {d} devices of the mesh (pad with pad_to_multiple and mask the padded rows)"
        )


def shard_batch(tree: Any, mesh: Mesh, *, process_local: bool = False) -> Any:
    """Places every array leaf with its leading axis split over ``mesh``.

    Args:
      tree: pytree of arrays (numpy or jax); non-array leaves pass through unchanged.
      mesh: mesh from :func:`make_mesh`.
      process_local: False (default): every leaf is the *whole* batch, the same on every process
        (what a deterministic batcher run on each host gives); each device takes its block.
        True: every leaf holds only this process's rows (its addressable devices' blocks, in
        device order) and the global array is assembled from all processes' rows.

    Leading sizes must be divisible by the mesh size (use :func:`pad_to_multiple`); anything
    else is a ValueError naming the leaf. On one process with ``process_local=False`` this is
    ``jax.device_put`` (the fast path).
    """
    sharding = batch_sharding(mesh)
    d = mesh.devices.size
    local_d = sum(1 for dev in mesh.devices.flat if dev.process_index == jax.process_index())

    def put(path, x):
        if not isinstance(x, (np.ndarray, jax.Array)):
            return x
        if process_local:
            if np.ndim(x) == 0 or x.shape[0] % max(local_d, 1):
                raise ValueError(f"shard_batch: process-local leaf {jax.tree_util.keystr(path)} has shape "
                                 f"{np.shape(x)}; leading axis must be a multiple of the {local_d} local devices")
            return jax.make_array_from_process_local_data(sharding, np.asarray(x))
        _leading_check(path, x, d)
        if mesh.is_multi_process:
            return _put_global(x, sharding)
        return jax.device_put(x, sharding)

    return jax.tree_util.tree_map_with_path(put, tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places every array leaf of ``tree`` whole on every device of ``mesh``.

    Every process must pass the same values (parameters from the same seed / checkpoint).
    """
    sharding = replicated(mesh)
    if not mesh.is_multi_process:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda x: _put_global(x, sharding) if isinstance(x, (np.ndarray, jax.Array)) else x, tree)


def local_mesh() -> Mesh:
    """A ``"data"`` mesh over this process's own devices (work that needs no other host)."""
    return make_mesh(jax.local_devices())


def check_divisible(n: int, mesh: Mesh | None, what: str) -> None:
    """Raises ValueError unless ``n`` (a batch size) splits evenly over ``mesh``'s devices."""
    if mesh is not None and n % mesh.devices.size:
        raise ValueError(f"{what} = {n} must be a multiple of the number of devices in the mesh "
                         f"({mesh.devices.size}) for data-parallel training")


def allgather_rows(x: np.ndarray) -> np.ndarray:
    """Concatenates every process's ``x`` ([n_k, ...], process order) on every process.

    Used for the small per-cloud arrays (global descriptors) each process computes for its own
    shard. Rows may differ in count between processes (the last shard can be shorter). On one
    process this returns ``x`` itself.
    """
    x = np.asarray(x)
    if jax.process_count() == 1:
        return x
    from jax.experimental import multihost_utils

    counts = np.asarray(multihost_utils.process_allgather(np.int64(x.shape[0]))).reshape(-1)
    top = int(counts.max())
    padded = np.zeros((top,) + x.shape[1:], x.dtype)
    padded[: x.shape[0]] = x
    every = np.asarray(multihost_utils.process_allgather(padded))  # [P, top, ...]
    return np.concatenate([every[p, : int(c)] for p, c in enumerate(counts)])


def sync(name: str) -> None:
    """Barrier across processes (no-op on one process): e.g. before process 0 merges parts."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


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
