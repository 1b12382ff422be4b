"""The Ray task pool (``--executor ray``): the tasks of a command as Ray tasks on a cluster.

Connecting checks, before any work, that Ray is installed, that something listens at the
address (a TCP connect, 5 s) and that the cluster accepts this machine (its authentication
token); each failure is one :class:`~trailmap.errors.InputError` line. Each task asks for
``cpus_per_task`` CPUs; a task whose worker or node dies is run again elsewhere by Ray (up to
``max_retries`` times), and since a task's result depends only on its inputs and the shared
cache is content-keyed, a retried task gives what the first try would have. The workers import
trailmap themselves: it must be installed on every node, and the cache folder and the logs
must be at the same paths on every node (a shared filesystem); see docs/distributed.md.
"""

from __future__ import annotations

import logging
import os
import socket
import uuid
from collections.abc import Callable
from typing import Any

from trailmap.errors import InputError, TrailmapError

__all__ = ["RayPool"]

CONNECT_TIMEOUT_S = 5.0
_SET_UP: set[str] = set()  # in a Ray worker process: the setups it has run


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of ``host:port`` or ``ray://host:port``; None for ``auto`` / ``local``."""
    rest = address.split("://", 1)[-1]
    if rest in ("auto", "local"):
        return None
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise InputError(f"--ray-address {address}: give the head's HOST:PORT (e.g. "
                         "127.0.0.1:6379, as `ray start --head` prints it)")
    return host.strip("[]"), int(port)


def _run_task(token: str, setup: tuple[Callable[..., None] | None, tuple], fn: Callable,
              task: Any) -> Any:
    """One task in a Ray worker: the pool's setup once per worker process, then ``fn``."""
    if token not in _SET_UP:
        func, args = setup
        if func is not None:
            func(*args)
        _SET_UP.add(token)
    return fn(task)


class RayPool:
    """Tasks on the Ray cluster at ``address`` (None: ``$RAY_ADDRESS``, else a Ray instance
    started on this machine for the command)."""

    def __init__(self, address: str | None, *, cpus_per_task: float = 1.0,
                 max_retries: int = 3) -> None:
        try:
            import ray
        except ImportError:
            raise InputError("--executor ray: Ray is not installed here (pip install "
                             "'trailmap[ray]')") from None
        self._ray = ray
        flag = "--ray-address" if address else "$RAY_ADDRESS"  # checked like a given one
        address = address or os.environ.get("RAY_ADDRESS") or None
        self.address = address
        self.cpus_per_task = float(cpus_per_task)
        self.max_retries = int(max_retries)
        where = _host_port(address) if address else None
        if where is not None:
            try:
                socket.create_connection(where, timeout=CONNECT_TIMEOUT_S).close()
            except OSError as exc:
                why = exc.strerror or type(exc).__name__
                raise InputError(f"{flag} {address}: no Ray head answers there ({why}); "
                                 "start one (ray start --head) or give its HOST:PORT") from None
        try:
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False,
                     configure_logging=True, include_dashboard=False if address is None
                     else None)
        except ray.exceptions.AuthenticationError:
            raise InputError(f"{flag} {address}: the cluster wants its authentication "
                             "token and this machine has none (copy the output of `ray "
                             "get-auth-token` on the head to ~/.ray/auth_token here, or set "
                             "RAY_AUTH_TOKEN)") from None
        except (ConnectionError, RuntimeError, ValueError) as exc:
            line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"{flag} {address}: cannot join the cluster ({line})") \
                from None
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        cpus = float(ray.cluster_resources().get("CPU", 0.0))
        self.workers = max(1, int(cpus // max(self.cpus_per_task, 1e-9)))
        self.label = (f"ray {ray.get_runtime_context().gcs_address} ({len(nodes)} node"
                      f"{'s' if len(nodes) != 1 else ''}, {cpus:g} CPUs)")

    def map(self, fn, tasks, *, setup=None, setup_args=(), on_result=None, on_error=None):
        ray = self._ray
        remote = ray.remote(num_cpus=self.cpus_per_task, max_retries=self.max_retries)(
            _run_task)
        token = uuid.uuid4().hex
        setup_ref = ray.put((setup, tuple(setup_args)))  # sent to each node once
        refs = [remote.remote(token, setup_ref, fn, task) for task in tasks]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[Any] = [None] * len(tasks)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = index[ref]
                try:
                    results[i] = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    if on_error is None:
                        for other in pending:
                            ray.cancel(other, force=True)
                        raise TrailmapError(f"ray: a task failed ({self._why(exc)})") from None
                    results[i] = on_error(i, exc)
                if on_result is not None:
                    on_result(i, results[i])
        return results

    def _why(self, exc: BaseException) -> str:
        """One line for a task's failure: a worker or node that died (after the retries), or
        the exception the task raised."""
        errors = self._ray.exceptions
        died = (errors.WorkerCrashedError, errors.NodeDiedError, errors.LocalRayletDiedError)
        if isinstance(exc, errors.RayTaskError) and exc.cause is not None:
            exc = exc.cause
        text = str(exc).strip()
        line = text.splitlines()[0] if text else ""
        after = f" after {self.max_retries} retries" if isinstance(exc, died) else ""
        return f"{type(exc).__name__}{after}: {line}"

    def close(self) -> None:
        if self._ray.is_initialized():
            self._ray.shutdown()
