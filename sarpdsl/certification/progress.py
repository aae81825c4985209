"""Progress of a certification run on stderr: boxes done and the verdicts so far.

`certify(..., progress=True)` prints one line when the run starts and one per finished chunk
of root boxes (``chunk_size`` boxes each), e.g.

    certify: 200 root boxes in 4 chunks (domain `local`), 1 constraint, time budget 60 s
    certify: 64/200 boxes (chunk 1/4, 12.3 s): 62 HOLDS, 1 VIOLATED, 1 UNKNOWN
    certify: 64/200 boxes (chunk 2/4 running, 27.3 s): 62 HOLDS, 1 VIOLATED, 1 UNKNOWN

(the last kind every `HEARTBEAT_S` seconds while a chunk is still working).

Counts are over (root box, constraint) pairs. Stdout is never used (it carries results only).
The executors in `certification.queue` call `ChunkProgress` for each chunk in chunk order
(also on a Dask cluster); an executor whose ``map`` has no ``on_result`` gets one line at the end.
"""

from __future__ import annotations

import inspect
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TextIO

__all__ = ["ChunkProgress", "accepts_on_result", "start_line", "counts_line"]

VERDICTS = ("HOLDS", "VIOLATED", "UNKNOWN")
HEARTBEAT_S = 15.0  # seconds between "still running" lines while a chunk works


def start_line(total_boxes: int, n_chunks: int, domains: Sequence[str], n_constraints: int, time_budget: float) -> str:
    doms = ", ".join(f"`{d}`" for d in domains)
    return (
        f"certify: {total_boxes} root box{'es' if total_boxes != 1 else ''} in {n_chunks} chunk{'s' if n_chunks != 1 else ''} "
        f"(domain{'s' if len(domains) != 1 else ''} {doms}), {n_constraints} constraint{'s' if n_constraints != 1 else ''}, "
        f"time budget {time_budget:g} s"
    )


def counts_line(boxes_done: int, total_boxes: int, counts: dict[str, int], elapsed: float, chunk: str = "") -> str:
    verdicts = ", ".join(f"{counts.get(v, 0)} {v}" for v in VERDICTS)
    where = f"chunk {chunk}, " if chunk else ""
    return f"certify: {boxes_done}/{total_boxes} boxes ({where}{elapsed:.1f} s): {verdicts}"


class ChunkProgress:
    """``on_result(index, chunk_results)`` callback for an executor's ``map``: one stderr line per finished chunk.

    ``boxes_per_job[i]`` is the number of root boxes in job i; chunk results carry ``verdict``.
    """

    def __init__(self, boxes_per_job: Sequence[int], stream: TextIO | None = None) -> None:
        self.boxes = list(boxes_per_job)
        self.total = sum(self.boxes)
        self.stream = stream
        self.done_boxes = 0
        self.done_chunks = 0
        self.counts = dict.fromkeys(VERDICTS, 0)
        self.t0 = time.perf_counter()

    @contextmanager
    def heartbeat(self, interval: float | None = None) -> Iterator[None]:
        """While the block runs, a line every ``interval`` seconds (default `HEARTBEAT_S`): a chunk of
        hard boxes can take the whole budget, and silence for a minute looks like a hang."""
        every = HEARTBEAT_S if interval is None else interval
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(every):
                if self.done_chunks >= len(self.boxes):
                    return
                line = counts_line(self.done_boxes, self.total, self.counts, time.perf_counter() - self.t0,
                                   f"{min(self.done_chunks + 1, len(self.boxes))}/{len(self.boxes)} running")
                print(line, file=self.stream if self.stream is not None else sys.stderr, flush=True)

        thread = threading.Thread(target=beat, name="certify-progress", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()

    def __call__(self, index: int, results: Sequence[Any]) -> None:
        self.done_boxes += self.boxes[index]
        self.done_chunks += 1
        for r in results:
            self.counts[r.verdict] = self.counts.get(r.verdict, 0) + 1
        line = counts_line(self.done_boxes, self.total, self.counts, time.perf_counter() - self.t0,
                           f"{self.done_chunks}/{len(self.boxes)}")
        print(line, file=self.stream if self.stream is not None else sys.stderr, flush=True)


def accepts_on_result(executor: Any) -> bool:
    """Whether ``executor.map`` takes the ``on_result`` keyword (user executors may only take ``fn, items``)."""
    try:
        params = inspect.signature(executor.map).parameters
    except (TypeError, ValueError):
        return False
    return "on_result" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
