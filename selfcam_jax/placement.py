"""Where training's arrays live: the batch axis sharded over every device of a
``("batch",)`` mesh (one CPU, one GPU, or many accelerators), the state
replicated; multi-host runs start with ``initialize_distributed``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from validation.problems import bad_input


def initialize_distributed() -> None:
    """Multi-host training: every process calls this first (coordinator and
    process ids from the environment, as ``jax.distributed`` reads them on
    TPU pods, SLURM and Open MPI)."""
    jax.distributed.initialize()


@dataclass(frozen=True)
class Placement:
    """Where arrays go: batches split over the mesh's batch axis, state replicated."""

    mesh: Mesh

    @classmethod
    def all_devices(cls) -> Placement:
        return cls(Mesh(np.array(jax.devices()), ("batch",)))

    @property
    def devices(self) -> int:
        return self.mesh.devices.size

    @property
    def batch(self) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec("batch"))

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec())

    def put_batch(self, local: dict[str, np.ndarray]) -> dict[str, jax.Array]:
        """This process's slice of a batch -> global arrays sharded over ``batch``."""
        return {k: jax.make_array_from_process_local_data(self.batch, v) for k, v in local.items()}

    def put_state(self, tree: Any) -> Any:
        return jax.device_put(tree, self.replicated)


def shard_of_process() -> tuple[int, int]:
    return jax.process_index(), jax.process_count()


def check_batch_size(batch_size: int, placement: Placement, where: str) -> None:
    if batch_size % placement.devices:
        raise bad_input(
            where,
            f"must be a multiple of the {placement.devices} devices the batch is split over",
            key="batch_size",
            value=batch_size,
        )
