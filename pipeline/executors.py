"""Executors of the batch: where the per-part work runs while the driver stores the results.

The batch (:func:`pipeline.precompute.precompute`) is split in two roles so that it can use
more than one machine without giving up what makes a run safe to interrupt and to repeat:

* the **driver** (the ``graspdb precompute`` process) reads the catalog, hashes each part's
  inputs, skips unchanged parts, and is the **only writer** of the SQLite store: every result
  goes through :meth:`db.store.Store.replace_part` (one transaction per part), so the atomic
  replace, skip-unchanged and resume work exactly as with one machine;
* an **executor** computes parts (:func:`pipeline.precompute.compute_part`: load, stable
  poses, candidates, synthesis) and hands the results back as they finish.

Two executors:

* ``local``: one part after the other in the driver's process (the default; a part is
  computed only once the previous one is stored, so an interruption loses at most one part);
* ``ray``: one Ray task per part on a Ray cluster (``ray.init(address=...)``; without an
  address a new local instance). A task whose worker process or node dies is retried by Ray
  (:data:`RAY_MAX_RETRIES`); an exception raised by the part itself (bad input) is returned
  as a value, not retried, and reported like the local executor reports it. Workers get the
  driver's compilation cache folder (``GRASPDB_JAX_CACHE``) through the job's runtime
  environment. The part's files are read *on the worker*, by the absolute path the catalog
  gave: every node must see them at the same path (a shared file system or a copy).

Both yield ``(job, outcome)`` pairs, ``job`` as given, ``outcome`` a
:class:`pipeline.precompute.PartResult` or the exception that the part raised.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator

EXECUTORS = ("local", "ray")
#: Ray retries of a part whose worker process or node died (system failures only).
RAY_MAX_RETRIES = 3


class ExecutorError(RuntimeError):
    """A part lost to the executor (e.g. its Ray worker died on every retry), not to its input."""


def run_parts(executor: str, jobs: Iterable, hand, opt, address: str | None = None) -> Iterator[tuple]:
    """Compute each job's part; yields (job, PartResult | Exception) as parts finish.

    jobs : iterable of (PartSpec, inputs_hash) (consumed lazily by the local executor)
    executor : "local" | "ray"; address : the Ray cluster (ray only; None: a new local one)
    """
    check_executor(executor, address)
    return _local(jobs, hand, opt) if executor == "local" else _ray(jobs, hand, opt, address)


def check_executor(executor: str, address: str | None) -> None:
    """ValueError naming the option for an unknown executor or an address without Ray."""
    if executor not in EXECUTORS:
        raise ValueError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "local" and address is not None:
        raise ValueError("--address: only with --executor ray")


def _local(jobs, hand, opt):
    from pipeline.precompute import compute_part

    for job in jobs:
        try:
            out = compute_part(hand, job[0], opt)
        except Exception as exc:  # reported by the driver, which goes on with the next part
            out = exc
        yield job, out


def _ray_part(hand, spec, opt, code_version: str):
    """The Ray task: one part, computed on a worker. Exceptions of the part come back as values
    (Ray retries only lost workers), and a worker with other code is refused."""
    import jaxgrasp

    jaxgrasp.enable_compilation_cache()  # $GRASPDB_JAX_CACHE from the job's runtime_env
    from pipeline import precompute as P

    if code_version != P.CODE_VERSION:
        import socket

        return ExecutorError(
            f"{spec.id}: the Ray worker on {socket.gethostname()} runs graspdb {P.CODE_VERSION}, the driver "
            f"{code_version}: install the same version on every node"
        )
    try:
        return P.compute_part(hand, spec, opt)
    except Exception as exc:
        return exc


def ray_runtime_env() -> dict:
    """The job's runtime environment: the workers' compilation cache is the driver's folder."""
    import jax

    cache = jax.config.jax_compilation_cache_dir or os.environ.get("GRASPDB_JAX_CACHE")
    return {"env_vars": {"GRASPDB_JAX_CACHE": str(cache)}} if cache else {}


def _ray(jobs, hand, opt, address):
    try:
        import ray
    except ImportError:
        raise ValueError(
            "--executor ray: the ray package is not installed (pip install 'graspdb[ray]', or bash install.sh)"
        ) from None
    from pipeline.precompute import CODE_VERSION

    started = not ray.is_initialized()
    if started:
        # a local instance we start sends no usage statistics and serves no dashboard
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            ray.init(address=address or "local", include_dashboard=False, log_to_driver=False,
                     logging_level="warning", runtime_env=ray_runtime_env())  # fmt: skip
        except (ConnectionError, RuntimeError) as exc:
            raise ValueError(f"--address {address}: cannot join the Ray cluster ({str(exc).splitlines()[0]})") from None
    task = ray.remote(max_retries=RAY_MAX_RETRIES, retry_exceptions=False)(_ray_part)
    pending = {}
    try:
        hand_ref = ray.put(hand)
        for job in jobs:
            pending[task.remote(hand_ref, job[0], opt, CODE_VERSION)] = job
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(ref)
            try:
                out = ray.get(ref)
            except ray.exceptions.RayError as exc:  # lost on every retry: the part fails, the run goes on
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                out = ExecutorError(f"{job[0].id}: lost by Ray after {RAY_MAX_RETRIES} retries ({first})")
            yield job, out
    finally:
        for ref in pending:  # the driver stops early (interrupted, cancelled): stop the rest
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
