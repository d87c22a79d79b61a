r"""Monte Carlo runs spread over devices and processes: :func:`monte_carlo`.

``monte_carlo(fn, batch)`` is ``jax.vmap(fn)(batch)`` with the runs split over a 1-D device
mesh.  Each device runs the ordinary batched program of ``fn`` on its own slice of the batch,
inside a ``shard_map``; nothing passes between devices while the runs execute, and the
results are collected once per chunk.

Why ``shard_map`` of a per-device ``vmap`` and not ``jax.jit`` with a sharded input: the
filters' batched programs hold a few deliberate couplings across the batch, where XLA:CPU
computes better with one decision for the whole batch (:mod:`jaxfusion._vectorised`:
:func:`~jaxfusion._vectorised.materialise`'s conditional reads the first run's value, the
polynomial sine and logarithm take one ``lax.cond`` on "every angle is in range").  Under the
SPMD partitioner each of these becomes a cross-device ``all-reduce`` inside the time loop, a
rendezvous of the device threads at every step of every scan, which made the partitioned
program far slower than one device (``benchmarks/results/montecarlo.md``).  In a
``shard_map`` body those decisions are taken per device, over the device's own runs, and no
collective is left in the program.

Several processes (hosts): call ``jax.distributed.initialize(...)`` in each process first;
``jax.devices()`` then lists every process's devices, the mesh spans them all, each process
feeds the rows its devices hold, and every process receives all the results.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

__all__ = ["monte_carlo"]

_AXIS = "runs"


def _shard_map(f, mesh, in_specs, out_specs):
    """``shard_map`` without the varying-manual-axes check (a scan carry that starts as a
    constant and becomes per-device fails it, though nothing is wrong), on every admitted
    jax: ``jax.shard_map`` with ``check_vma`` where present, else the experimental one."""
    if hasattr(jax, "shard_map"):
        return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
    from jax.experimental.shard_map import shard_map  # pragma: no cover - jax < 0.6

    return shard_map(f, mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


@eqx.filter_jit
def _mapped(fn, chunk, mesh):
    """``jax.vmap(fn)(chunk)`` with each device of ``mesh`` running its slice of ``chunk``.
    ``fn``'s arrays are arguments (replicated), the rest of it is static, so a module or
    ``jax.tree_util.Partial`` with new array values reuses the compilation."""
    dynamic, static = eqx.partition(fn, eqx.is_array)

    def per_device(dynamic, local):
        return jax.vmap(eqx.combine(dynamic, static))(local)

    spec = PartitionSpec(_AXIS)
    return _shard_map(per_device, mesh, (PartitionSpec(), spec), spec)(dynamic, chunk)


def _check_devices(devices) -> list:
    everything = jax.devices()
    if devices is None:
        return everything
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= int(devices) <= len(everything):
            raise ValueError(
                f"devices must be between 1 and {len(everything)} (the devices JAX sees), "
                f"got {devices}"
            )
        return everything[: int(devices)]
    if isinstance(devices, (str, bytes)) or not isinstance(devices, Sequence):
        raise ValueError(
            f"devices must be None, a number or a sequence of jax devices, got {devices!r}"
        )
    devices = list(devices)
    bad = [d for d in devices if not isinstance(d, jax.Device)]
    if not devices or bad:
        raise ValueError(
            "devices must be a non-empty sequence of jax devices (jax.devices()), got "
            + (repr(bad[0]) if bad else "an empty one")
        )
    if len(set(devices)) != len(devices):
        raise ValueError("devices lists a device more than once")
    return devices


def _check_batch(batch) -> tuple[list, object, int]:
    leaves, tree = jax.tree_util.tree_flatten(batch)
    if not leaves:
        raise ValueError("batch must hold at least one array (a pytree with array leaves)")
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        raise ValueError(
            "batch is being traced (monte_carlo inside jax.jit, grad or vmap): monte_carlo "
            "moves data between the host and the devices; inside a traced function use jax.vmap"
        )
    leaves = [x if isinstance(x, jax.Array) else np.asarray(x) for x in leaves]
    scalars = [i for i, x in enumerate(leaves) if x.ndim == 0]
    if scalars:
        raise ValueError(
            f"batch: every leaf needs a leading axis to map over; leaf {scalars[0]} is a scalar"
        )
    sizes = sorted({int(x.shape[0]) for x in leaves})
    if len(sizes) > 1:
        raise ValueError(f"batch: the leaves have different leading sizes {sizes}")
    if sizes[0] == 0:
        raise ValueError("batch is empty (leading size 0)")
    return leaves, tree, sizes[0]


def _put(x, sharding):
    """``x`` as one global array laid out by ``sharding``.  With several processes each
    process supplies the rows its own devices hold (every process has the whole ``x``)."""
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        impl = jax.random.key_impl(x)
        data = _put(jax.random.key_data(x), sharding)
        return jax.random.wrap_key_data(data, impl=impl)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def _fetch(out):
    """The outputs of one chunk as NumPy arrays, on every process."""
    if jax.process_count() == 1:
        return jax.device_get(out)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(out, tiled=True)


def monte_carlo(
    fn: Callable,
    batch,
    *,
    devices=None,
    batch_size: int | None = None,
    progress: bool = False,
):
    r"""``fn`` applied to every element along the leading axis of ``batch``, the runs spread
    over ``devices``: the same as ``jax.vmap(fn)(batch)``.

    The runs are split over a 1-D mesh of ``devices``; each device runs the batched program of
    ``fn`` (as ``vmap`` makes it) on its share, with no communication between devices until
    the results are collected.  ``batch_size`` cuts the ``B`` runs into chunks of at most that
    many (rounded up to a multiple of the device count), so device memory holds one chunk at a
    time; the last chunk, and any batch that is not a multiple of the device count, is padded
    with copies of its last run, whose results are dropped.  Every chunk has the same shape,
    so ``fn`` compiles once.

    Each run's value is that of ``jax.vmap(fn)`` on the runs its device received, so equal to
    a single call ``fn(batch[i])`` up to the rounding in which the batched and the single
    program differ (identical where XLA's programs are the same).  ``monte_carlo`` is a
    driver, not a transformation: it moves each chunk between the host and the devices, so
    call it outside ``jax.jit`` and ``jax.grad`` (inside them, ``jax.vmap`` is the tool).

    Args:
        fn: function of one element of ``batch`` (a pytree of arrays without the leading
            axis) returning a pytree of arrays.  Its arrays (an ``eqx.Module``'s fields, a
            ``jax.tree_util.Partial``'s arguments) are passed to the devices as arguments, so
            a second call with new values of them reuses the compiled program; a fresh
            ``lambda`` compiles again.
        batch: pytree whose leaves share the leading size ``B >= 1`` (PRNG keys ``(B, 2)`` or
            typed ``(B,)``, records, models, starting values).
        devices: ``None`` (every device of ``jax.devices()``, all processes' after
            ``jax.distributed.initialize``), a number ``n`` (the first ``n`` of them) or a
            sequence of ``jax.Device``.
        batch_size: largest number of runs per chunk; ``None``: all ``B`` at once.
        progress: show a tqdm bar over the chunks (on process 0).

    Returns:
        The outputs stacked along a new leading axis of size ``B``, in the order of
        ``batch`` (as ``jax.vmap``), on the default device of every process.

    Raises:
        ValueError: ``fn`` not callable; an empty ``batch``, a leaf without a leading axis,
            leaves of different leading sizes, or a traced ``batch``; ``devices`` that are not
            jax devices (or a number out of range); ``batch_size`` not a positive integer.
    """
    if not callable(fn):
        raise ValueError(f"fn must be callable, got {type(fn).__name__}")
    if batch_size is not None and (
        isinstance(batch_size, bool)
        or not isinstance(batch_size, (int, np.integer))
        or batch_size <= 0
    ):
        raise ValueError(f"batch_size must be a positive integer or None, got {batch_size!r}")
    leaves, tree, B = _check_batch(batch)
    devs = _check_devices(devices)
    mesh = Mesh(np.array(devs), (_AXIS,))
    rows = NamedSharding(mesh, PartitionSpec(_AXIS))
    whole = NamedSharding(mesh, PartitionSpec())
    D = len(devs)
    size = B if batch_size is None else min(int(batch_size), B)
    size = -(-size // D) * D
    dynamic, static = eqx.partition(fn, eqx.is_array)
    # fn's arrays replicated onto the mesh (one committed to another device would clash)
    dynamic = jax.tree_util.tree_map(lambda a: _put(a, whole), dynamic)
    fn = eqx.combine(dynamic, static)

    def launch(start):
        idx = np.minimum(np.arange(start, start + size), min(start + size, B) - 1)
        chunk = [_put(x[idx], rows) for x in leaves]
        return _mapped(fn, jax.tree_util.tree_unflatten(tree, chunk), mesh)

    starts = list(range(0, B, size))
    show = progress and jax.process_index() == 0
    bar = tqdm(total=len(starts), desc="Monte Carlo", unit="chunk", disable=not show)
    parts = []
    pending = launch(starts[0])
    for i in range(len(starts)):
        # the next chunk is dispatched before this one is fetched, so the devices stay busy
        following = launch(starts[i + 1]) if i + 1 < len(starts) else None
        parts.append(_fetch(pending))
        pending = following
        bar.update()
    bar.close()
    out_leaves, out_tree = jax.tree_util.tree_flatten(parts[0])
    columns = zip(*(jax.tree_util.tree_leaves(p) for p in parts), strict=True)
    stacked = [jnp.asarray(np.concatenate(c, axis=0)[:B]) for c in columns]
    return jax.tree_util.tree_unflatten(out_tree, stacked) if out_leaves else parts[0]
