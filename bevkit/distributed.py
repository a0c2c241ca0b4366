"""`--backend ray`: episodes of `bevkit collect` and `bevkit eval drive` as Ray tasks.

Ray is optional (`pip install 'bevkit[distributed]'`) and imported only here, only when the ray
backend is asked for. `ray_cluster` connects to a running cluster (`--address`, e.g. `auto`) or
starts a local one of `--workers` CPUs, and shuts down only what it started: an already
initialised Ray (a notebook, the test suite) is used as it is.

Tasks are pure (episode index in, result out; workers never write the dataset), so Ray may re-run
one whose worker died: `TASK_RETRIES` times, then the collection stops with a one-line reason.
See docs/scale.md.
"""

from __future__ import annotations

from contextlib import contextmanager

from bevkit import BevkitError

BACKENDS = ("process", "ray")
RAY_MISSING = "--backend ray needs Ray: pip install 'bevkit[distributed]'"
# re-runs of a task whose worker process died (killed, out of memory, node lost); Python
# exceptions raised by the task itself are bugs and are not retried
TASK_RETRIES = 3


def check_backend(backend: str, address: str | None) -> None:
    if backend not in BACKENDS:
        raise BevkitError(f"unknown --backend '{backend}'; choose one of {', '.join(BACKENDS)}")
    if address and backend != "ray":
        raise BevkitError("--address is the Ray cluster's address: it needs --backend ray")


def import_ray():
    try:
        import ray
    except ImportError:
        raise BevkitError(RAY_MISSING) from None
    return ray


@contextmanager
def ray_cluster(address: str | None, workers: int):
    """Yields the `ray` module, initialised; see the module docstring."""
    import logging
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    quiet = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
    try:
        if address:
            ray.init(address=address, **quiet)
        else:
            ray.init(num_cpus=int(workers), **quiet)
    except ConnectionError as e:
        raise BevkitError(f"--address {address}: no Ray cluster answers ({e}); start one with "
                          "`ray start --head` (docs/scale.md)") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def cluster_cpus(ray) -> int:
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def remote(ray, fn):
    """`fn` as a one-CPU Ray task that is re-run when its worker dies."""
    return ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(fn)


def lost_worker(ray, err: BaseException) -> bool:
    """True for a task that failed because its worker or node died (after the retries)."""
    ex = ray.exceptions
    lost = tuple(getattr(ex, n) for n in ("WorkerCrashedError", "NodeDiedError",
                                          "ObjectLostError", "OutOfMemoryError",
                                          "RayActorError") if hasattr(ex, n))
    return isinstance(err, lost)


def result(ray, ref, what: str, hint: str = ""):
    """``ray.get(ref)``; a task whose worker died on every try becomes a one-line BevkitError
    naming `what` (e.g. "episode 3"), with `hint` after it."""
    try:
        return ray.get(ref)
    except Exception as e:
        if not lost_worker(ray, e):
            raise
        raise BevkitError(f"{what}: its Ray worker died on every try ({type(e).__name__})"
                          f"{hint}") from None


def cancel(ray, refs) -> None:
    """Stop the tasks still running (after an error or Ctrl-C on the driver)."""
    for r in refs:
        try:
            ray.cancel(r, force=True)
        except Exception:  # noqa: BLE001 - already finished or gone
            pass


__all__ = ["BACKENDS", "RAY_MISSING", "TASK_RETRIES", "check_backend", "import_ray",
           "ray_cluster", "cluster_cpus", "remote", "lost_worker", "result", "cancel"]
