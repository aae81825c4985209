"""Box-queue executors: where the certifier's per-chunk work runs.

An executor has one method, ``map(fn, items) -> list``, returning ``[fn(item) for item in
items]`` in the order of ``items``; the two here also take ``on_result(index, result)``, called
for each item in order once its result is in (certify's progress lines). ``fn`` must be a picklable module-level function and
every item picklable, so the same call can run in this process or on a cluster; results
are then identical as long as ``fn`` is deterministic (the certifier seeds every box).

* `InProcessExecutor` (the default): a plain loop in this process.
* `DaskExecutor(address)`: farms the items out to a running Dask distributed scheduler
  (``dask-scheduler`` + ``dask-worker``, or ``distributed.LocalCluster``) with
  ``client.map`` and collects them with ``client.gather``, which preserves order. An
  interrupt (Ctrl-C) or a failure cancels the remaining futures.

`make_executor(address)` picks one from a ``--scheduler`` string: ``None``/``""``/
``"local"`` -> in-process; ``tcp://host:port``, ``tls://host:port`` or ``host:port`` ->
Dask. Ray is not supported yet (a ``ray://`` address raises BackendError).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, TypeVar

from sarpdsl.errors import BackendError

__all__ = ["Executor", "InProcessExecutor", "DaskExecutor", "make_executor"]

T = TypeVar("T")
R = TypeVar("R")


class Executor(Protocol):
    """Runs ``fn`` on every item; results in item order."""

    def map(self, fn: Callable[[Any], R], items: Sequence[Any]) -> list[R]: ...


class InProcessExecutor:
    """Runs every item in this process, in order."""

    name = "in-process"

    def map(self, fn: Callable[[T], R], items: Sequence[T], on_result: Callable[[int, R], None] | None = None) -> list[R]:
        out = []
        for k, item in enumerate(items):
            out.append(fn(item))
            if on_result is not None:
                on_result(k, out[-1])
        return out

    def close(self) -> None:
        pass

    def __enter__(self) -> InProcessExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name}


class DaskExecutor:
    """Runs items on a Dask distributed cluster at ``address`` (e.g. ``"tcp://10.0.0.5:8786"``).

    The client connects lazily on the first `map` (``timeout`` seconds, default 10) and is
    reused; call `close` (or use it as a context manager) to disconnect. Closing the
    executor does not shut the cluster down.
    """

    name = "dask"

    def __init__(self, address: str, *, timeout: float = 10.0) -> None:
        if not address:
            raise BackendError("DaskExecutor needs a scheduler address such as tcp://127.0.0.1:8786")
        self.address = address
        self.timeout = timeout
        self._client: Any = None

    def _connect(self) -> Any:
        if self._client is None:
            try:
                from distributed import Client
            except ImportError as exc:
                raise BackendError(
                    "a Dask scheduler address was given, but dask.distributed is not installed: pip install 'sarpdsl[dist]'"
                ) from exc
            try:
                self._client = Client(self.address, timeout=self.timeout, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise BackendError(f"cannot connect to the Dask scheduler at {self.address!r}: {exc}") from exc
        return self._client

    def map(self, fn: Callable[[T], R], items: Sequence[T], on_result: Callable[[int, R], None] | None = None) -> list[R]:
        items = list(items)
        if not items:
            return []
        client = self._connect()
        # pure=False: never deduplicate or reuse results by argument hash; every box is solved.
        futures = client.map(fn, items, pure=False)
        try:
            if on_result is not None:  # collected in item order; the cluster keeps working on the rest meanwhile
                out = []
                for k, fut in enumerate(futures):
                    out.append(fut.result())
                    on_result(k, out[-1])
                return out
            return list(client.gather(futures))
        except BaseException:
            client.cancel(futures)
            raise

    def n_workers(self) -> int:
        """Workers currently registered with the scheduler."""
        info = self._connect().scheduler_info()
        return len(info.get("workers", {}))

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "address": self.address}


def make_executor(address: str | None) -> InProcessExecutor | DaskExecutor:
    """``None``/``""``/``"local"`` -> `InProcessExecutor`; a Dask scheduler address -> `DaskExecutor`."""
    if address is None or address.strip() in ("", "local", "in-process"):
        return InProcessExecutor()
    address = address.strip()
    if address.startswith("ray://") or address == "ray":
        raise BackendError(f"scheduler {address!r}: Ray clusters are not supported; use a Dask scheduler address (tcp://host:port)")
    if "://" in address and not address.startswith(("tcp://", "tls://", "inproc://", "ucx://", "ws://", "wss://")):
        raise BackendError(f"scheduler {address!r}: expected a Dask address like tcp://host:8786")
    return DaskExecutor(address)
