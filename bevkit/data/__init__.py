"""Data collection and reading (SPEC 9, 10): the perturbed autopilot, sharded Parquet episodes,
dataset tools and the torch reader.

- `bevkit.data.schema`: the on-disk schema (column names, types, units, schema version).
- `bevkit.data.noiser`: CIL triangular perturbations in simulated time.
- `bevkit.data.autopilot`: the privileged expert (wraps `bevkit.sim.follower.RouteFollower`).
- `bevkit.data.writer`: shard writer and atomic metadata.
- `bevkit.data.collect`: `bevkit collect` (process workers, resume).
- `bevkit.data.dataset`: `BevDataset`, the map-style torch Dataset, and `RowGroupShuffleSampler`.
- `bevkit.data.tools`: `bevkit dataset info | validate | show`.

Heavy imports (torch, the simulator) happen in the submodules, not here.
"""

from bevkit.data.schema import SCHEMA_VERSION

__all__ = ["SCHEMA_VERSION"]
