"""Batches split over all local devices: a 1-D mesh named 'batch', vmap inside each device's share.

On a CPU host, XLA runs one vmapped computation on one core; with jax_num_cpu_devices set to the core count,
each core is a device and takes its share of the batch.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxquad.core.errors import JaxquadError

BATCH = "batch"


def use_all_cpu_cores(n: int | None = None) -> bool:
    """Expose n (default: every core) CPU cores as JAX devices. Returns False if JAX's backend is already running.

    Must run before the first computation; `import jaxquad` calls it unless JAXQUAD_CPU_DEVICES=1 or XLA_FLAGS
    already sets a device count.
    """
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return False
    jax.config.update("jax_num_cpu_devices", int(n or os.cpu_count() or 1))
    return True


def join_processes(coordinator: str, num_processes, process_id) -> None:
    """jax.distributed.initialize for one of num_processes processes (one per host, or several on one host): after it
    jax.devices() holds every process's devices and batch_mesh spans them. CPU devices exchange results over gloo."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=int(num_processes), process_id=int(process_id)
    )


def batch_mesh(devices: Sequence[jax.Device] | np.ndarray | None = None) -> Mesh:
    """A 1-D mesh over the given devices (default: all devices, of every process)."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), (BATCH,))


def replicated(tree, mesh: Mesh | None = None):
    """tree's arrays placed whole on every device of the batch mesh (default: batch_mesh()).

    That is how a jitted program that splits a batch over the mesh returns its unbatched results (a loss, a
    gradient). jax.jit keys its compiled programs by the placement of their arguments, so parameters fed back from
    those results (an optimiser's loop) compile the program a second time unless they start out placed this way too.
    """
    return jax.device_put(tree, NamedSharding(mesh or batch_mesh(), PartitionSpec()))


def gather(tree):
    """A pytree of (possibly multi-process) arrays as host numpy arrays, whole on every process."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def _pad(x: jax.Array, n: int) -> jax.Array:
    """Pad the leading axis to length n by repeating the last member (padded members are dropped afterwards)."""
    extra = n - x.shape[0]
    return x if extra == 0 else jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0)


def batch_size(args, in_axes) -> int:
    """The common leading-axis length of every batched leaf; ValueError if they disagree or none is batched."""
    sizes: set[int] = set()
    for a, ax in zip(args, in_axes, strict=True):
        if ax is not None:
            sizes.update(leaf.shape[0] for leaf in jax.tree.leaves(a))
    if len(sizes) != 1:
        raise JaxquadError(f"batched inputs must share one leading batch size, got sizes {sorted(sizes)}")
    return sizes.pop()


def per_member(tree, n: int):
    """tree with every array leaf broadcast to a leading axis of n members (no copy until XLA needs one).

    A batch function that differentiates with respect to an input shared by all members should take it this way:
    each member's cotangent then stays its own and they add up once, after the batch, instead of across the devices
    at every solver step (ten times slower value_and_grad on 2 CPU devices, measured on the tuning step)."""
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), tree)


DEFAULT_CHUNK = 256
"""Members vmapped together on one device: larger chunks fall out of cache. At B = 1024 over 2 CPU devices, 256
against 128 gave +8 % (RK4 state feedback), +0 % (ROS2 output feedback) and +10 % (the 5 ms sampled loop); 512 lost
6 % on ROS2."""


def sharded_vmap(fn: Callable, args: tuple, in_axes: tuple, mesh: Mesh | None = None, chunk: int = DEFAULT_CHUNK):
    """vmap(fn, in_axes)(*args) with the batch split over mesh's devices; results keep the batch leading axis.

    in_axes holds 0 (batched along the leading axis) or None (shared) for each positional argument. The batch runs
    in rounds (lax.map; one round where it fits): each round vmaps n_dev x c members (c <= chunk, so that memory and
    cache use stay bounded), split over the mesh by a sharding constraint, c to a device; the batch is padded to
    rounds x n_dev x c by repeating its last member, and trimmed after. XLA's SPMD partitioner splits the program
    along that axis. There is one vmap level: a vmap over the devices around vmapped chunks batched every loop body
    twice (the tune-of update: 31 -> 24 s of tracing, 57k -> 45k StableHLO ops). (jax.shard_map would split by hand,
    but lineax's linear solves, which the implicit solvers use, refuse the shardings it attaches: lineax issue #185.)
    One member on one device is called as it is, with no vmap. Call it under jax.jit.
    """
    if chunk < 1:
        raise JaxquadError(f"chunk must be a positive number of batch members, got {chunk}")
    mesh = mesh or batch_mesh()
    B = batch_size(args, in_axes)
    if B < mesh.devices.size and jax.process_count() == 1:
        # no device gets padding only: the devices of an adaptive solver's while loop wait on each other every step
        mesh = batch_mesh(mesh.devices.ravel()[:B])
    n_dev = mesh.devices.size

    def call(members):
        it = iter(members)
        return fn(*(next(it) if ax is not None else a for a, ax in zip(args, in_axes, strict=True)))

    batched = tuple(a for a, ax in zip(args, in_axes, strict=True) if ax is not None)
    if B == 1 and n_dev == 1:
        return jax.tree.map(lambda leaf: leaf[None], call(jax.tree.map(lambda leaf: leaf[0], batched)))
    per_device = -(-B // n_dev)
    rounds = -(-per_device // chunk)
    c = -(-per_device // rounds)
    padded_B = rounds * n_dev * c
    split = NamedSharding(mesh, PartitionSpec(BATCH))

    def one_round(members):
        members = jax.tree.map(lambda leaf: jax.lax.with_sharding_constraint(leaf, split), members)
        return jax.tree.map(lambda leaf: jax.lax.with_sharding_constraint(leaf, split), jax.vmap(call)(members))

    batched = jax.tree.map(lambda leaf: _pad(leaf, padded_B).reshape(rounds, n_dev * c, *leaf.shape[1:]), batched)
    if rounds == 1:
        out = jax.tree.map(lambda leaf: leaf[None], one_round(jax.tree.map(lambda leaf: leaf[0], batched)))
    else:
        out = jax.lax.map(one_round, batched)
    return jax.tree.map(lambda leaf: leaf.reshape(padded_B, *leaf.shape[2:])[:B], out)


def varying_with(tree, anchor):
    """tree, unchanged in value, but batched wherever any leaf of `anchor` is (under vmap).

    A loop whose carry starts from constants (zeros) and turns batched in its body costs jax's scan and while
    batching rules a second trace of the body, and nested loops multiply those passes. Carries made to vary with the
    batch from the start are traced once. XLA folds the select away (select(true, a, b) = a)."""
    probes = [jnp.ravel(leaf)[0] for leaf in jax.tree.leaves(anchor) if _numeric(leaf) and jnp.size(leaf)]
    if not probes:
        return tree
    probe = sum(p.astype(probes[0].dtype) for p in probes)
    return jax.tree.map(lambda leaf: jnp.where(True, leaf, probe.astype(leaf.dtype)) if _numeric(leaf) else leaf, tree)


def _numeric(leaf) -> bool:
    return not jax.dtypes.issubdtype(jnp.result_type(leaf), jax.dtypes.prng_key)
