"""Where a run's arrays live: one code path for one device, several devices, or several hosts.

Every trainer places its state and its batches through a `DataParallel` and runs its step through
`DataParallel.step`: a `jax.jit` with in/out shardings over a `jax.sharding.Mesh` of axes ("data", "model").

- The batch is split over "data" (its leading axis); each process loads only its own rows of every global batch
  (`part`), and `place_batch` assembles the global array from the processes' parts.
- Parameters and optimizer state are replicated, or with `ParallelConfig.model_axis` > 1 sharded FSDP-style:
  each large leaf is split along its largest axis that the "model" axis divides (as big_vision's fsdp rule),
  gathered by XLA where a layer needs it.
- The same code runs unchanged on one CPU: a 1×1 mesh.

Several hosts: `initialize()` (the CLI's `--distributed`) starts JAX's distributed runtime from the environment;
then `jax.devices()` lists every host's devices, the mesh spans them, orbax writes checkpoints collectively, and
only process 0 writes logs, records and figures (`is_main_process`).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from dreamnav_jax.errors import UserError, check_fields

DATA, MODEL = "data", "model"


@dataclasses.dataclass(frozen=True)
class ParallelConfig:
    """How a run spreads over devices. Changing it does not change what is trained (a resumed run may use
    another device count), so trainers list it among their resumable fields."""

    data_axis: int = 0  # devices along "data" (the batch split); 0: all devices / model_axis
    model_axis: int = 1  # devices along "model" (FSDP parameter sharding); 1: parameters replicated
    min_shard_size: int = 2**16  # leaves with fewer values stay replicated under FSDP (biases, norms)

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        if self.data_axis < 0:
            raise UserError(f"ParallelConfig.data_axis={self.data_axis}: give a device count, or 0 for all devices")


def is_main_process() -> bool:
    """True on the process that writes logs, records and figures (process 0; the only one without --distributed)."""
    return jax.process_index() == 0


def initialize() -> None:
    """Starts JAX's distributed runtime for a multi-host run, from the environment.

    Under SLURM (`srun`) JAX reads the job's variables itself. Elsewhere set `DREAMNAV_COORDINATOR` (host:port of
    process 0), `DREAMNAV_NUM_PROCESSES` and `DREAMNAV_PROCESS_ID` (0 .. n−1) on every process; JAX's own
    `JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID` work too. On CPU the processes talk
    over gloo.
    """
    coordinator = os.environ.get("DREAMNAV_COORDINATOR") or os.environ.get("JAX_COORDINATOR_ADDRESS")
    kwargs = {}
    if coordinator:
        try:
            kwargs = dict(coordinator_address=coordinator,
                          num_processes=int(os.environ.get("DREAMNAV_NUM_PROCESSES") or os.environ["JAX_NUM_PROCESSES"]),
                          process_id=int(os.environ.get("DREAMNAV_PROCESS_ID") or os.environ["JAX_PROCESS_ID"]))
        except (KeyError, ValueError) as e:
            raise UserError(f"--distributed with DREAMNAV_COORDINATOR={coordinator}: set DREAMNAV_NUM_PROCESSES and "
                            f"DREAMNAV_PROCESS_ID to integers on every process ({type(e).__name__}: {e})") from None
    elif "SLURM_JOB_ID" not in os.environ:
        raise UserError("--distributed needs DREAMNAV_COORDINATOR (host:port of process 0), DREAMNAV_NUM_PROCESSES "
                        "and DREAMNAV_PROCESS_ID, or a SLURM job (srun) whose variables JAX reads itself")
    if os.environ.get("JAX_PLATFORMS", "").startswith("cpu") or not _has_accelerator():
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)


def _has_accelerator() -> bool:
    import importlib.util

    return any(importlib.util.find_spec(name) for name in ("jax_cuda12_plugin", "jax_cuda13_plugin", "libtpu"))


def make_mesh(config: ParallelConfig = ParallelConfig()) -> Mesh:
    """A (data, model) mesh over the first data_axis·model_axis devices (all of them by default)."""
    devices = jax.devices()
    model = config.model_axis
    data = config.data_axis or len(devices) // model
    if data < 1 or data * model > len(devices) or (not config.data_axis and len(devices) % model):
        raise UserError(f"ParallelConfig data_axis={config.data_axis}, model_axis={model} does not fit the "
                        f"{len(devices)} device(s) here ({devices[0].platform}): data_axis × model_axis must be at most "
                        "the device count, and model_axis must divide it")
    grid = np.array(devices[:data * model]).reshape(data, model)
    return Mesh(grid, (DATA, MODEL))


def leaf_spec(shape: tuple, model_size: int, min_size: int) -> P:
    """The partition of one parameter (or optimizer moment) of `shape`: replicated, or FSDP along its largest
    axis that `model_size` divides."""
    if model_size == 1 or math.prod(shape) < min_size:
        return P()
    axes = sorted(range(len(shape)), key=lambda a: -shape[a])
    for axis in axes:
        if shape[axis] % model_size == 0:
            return P(*[MODEL if a == axis else None for a in range(len(shape))])
    return P()


class DataParallel:
    """A run's placement: its mesh, the state's and the batch's shardings, and the step compiled with them.

    `batch_size` is the global batch: every step sees the same pairs whatever the device or process count; each
    process loads `batch_size / process_count` of them (`part`).
    """

    def __init__(self, config: ParallelConfig, batch_size: int, *, field: str = "batch_size"):
        self.config, self.mesh = config, make_mesh(config)
        self.data_size = self.mesh.shape[DATA]
        processes = jax.process_count()
        if batch_size % self.data_size or batch_size % processes:
            raise UserError(f"{field}={batch_size} does not split over the {self.data_size} device(s) of the data axis"
                            + (f" and {processes} processes" if processes > 1 else "")
                            + f": give a multiple of {math.lcm(self.data_size, processes)} (the per-device batch is "
                            f"{field} / {self.data_size})")
        if processes > 1:
            model, local = self.mesh.shape[MODEL], jax.local_device_count()
            if self.data_size * model != jax.device_count() or local % model:
                raise UserError(f"ParallelConfig data_axis={config.data_axis}, model_axis={model} on {processes} "
                                f"processes of {local} device(s) each: with several processes the mesh must take every "
                                "device, and model_axis must divide each process's device count (each process then "
                                "loads whole rows of the data axis)")
        self.batch_size = batch_size
        self.batch_sharding = NamedSharding(self.mesh, P(DATA))
        self.replicated = NamedSharding(self.mesh, P())
        self.state_shardings = None
        self._forwards: dict = {}

    @property
    def part(self) -> tuple[int, int]:
        """(this process's number, the process count): which rows of each global batch this process loads."""
        return jax.process_index(), jax.process_count()

    @property
    def local_batch_size(self) -> int:
        return self.batch_size // jax.process_count()

    def shardings_of(self, tree):
        """NamedShardings for a pytree of arrays by the parameter rule (`leaf_spec`)."""
        model, min_size = self.mesh.shape[MODEL], self.config.min_shard_size
        return jax.tree.map(lambda x: NamedSharding(self.mesh, leaf_spec(np.shape(x), model, min_size)), tree)

    def place_state(self, state):
        """The state (params, optimizer state: any pytree of arrays, the same on every process) on the mesh;
        remembers its shardings for `step`. Place a fresh state before restoring a checkpoint into it, so that
        the checkpoint lands in this layout, whatever layout wrote it."""
        self.state_shardings = self.shardings_of(state)
        return place(state, self.state_shardings)

    def place_batch(self, local: dict) -> dict:
        """A batch from this process's rows (numpy, leading axis `local_batch_size`) as global arrays."""
        return {k: jax.make_array_from_process_local_data(self.batch_sharding, np.asarray(v)) for k, v in local.items()}

    def place_full_batch(self, full: dict) -> dict:
        """A batch every process holds whole (an evaluation batch of `batch_size` rows) as global arrays."""
        p = jax.process_index()
        rows = slice(p * self.local_batch_size, (p + 1) * self.local_batch_size)
        return self.place_batch({k: np.asarray(v)[rows] for k, v in full.items()})

    def step(self, fn: Callable, compiler_options: dict | None = None) -> Callable:
        """`fn(state, batch, extra) -> (state, metrics)` compiled with the state's shardings in and out, the batch
        split over "data", `extra` (keys, frozen weights: the same on every process) and metrics replicated, with
        XLA's `compiler_options` (`compiles.train_step_options`)."""
        if self.state_shardings is None:
            raise RuntimeError("place_state() first: the step's shardings are the state's")
        return jax.jit(fn, in_shardings=(self.state_shardings, self.batch_sharding, self.replicated),
                       out_shardings=(self.state_shardings, self.replicated), donate_argnums=(0,),
                       compiler_options=compiler_options)

    def forward(self, fn: Callable, key: Any = None, compiler_options: dict | None = None) -> Callable:
        """`fn(params, batch, extra) -> outputs` (evaluation) compiled with the params' shardings, the batch split
        over "data" and the outputs gathered whole onto every device, so `np.asarray` reads them on any process.
        Compiled once per `key` (default: `fn` itself) for this placement's life, with XLA's `compiler_options`."""
        if self.state_shardings is None:
            raise RuntimeError("place_state() first")
        key = fn if key is None else key
        if key not in self._forwards:
            params = self.state_shardings.get("params", self.state_shardings) if isinstance(
                self.state_shardings, dict) else self.state_shardings
            self._forwards[key] = jax.jit(fn, in_shardings=(params, self.batch_sharding, self.replicated),
                                          out_shardings=self.replicated, compiler_options=compiler_options)
        return self._forwards[key]


def place(tree, shardings):
    """A pytree of arrays that every process holds whole, laid out by `shardings` (global arrays)."""
    def put(x, sharding):
        if jax.process_count() == 1 or (isinstance(x, jax.Array) and not x.is_fully_addressable):
            return jax.device_put(x, sharding)  # one process, or already global: (re)shard
        host = np.asarray(x)  # each process's own copy of the same values
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, tree, shardings)


def fetch(x: Any) -> np.ndarray:
    """A (possibly sharded, possibly multi-host) array as numpy on this process."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def to_local(tree):
    """A pytree of global arrays as this process's own numpy copies when several processes run (for work each
    process does alone, such as the VAE's validation); the tree itself with one process."""
    return tree if jax.process_count() == 1 else jax.tree.map(fetch, tree)


def sync(name: str) -> None:
    """Waits until every process reaches this point (a no-op with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
