"""Box-queue executors: in-process, Dask on a local 2-process cluster, address parsing."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from sarpdsl.certification.queue import DaskExecutor, InProcessExecutor, make_executor
from sarpdsl.errors import BackendError


def _chunk_work(item: tuple[int, np.ndarray]) -> tuple[int, float, int]:
    """A deterministic 'box' job: seeded per item, returns (index, value, worker pid)."""
    idx, box = item
    rng = np.random.default_rng(idx)
    value = float((box * rng.normal(size=box.shape)).sum())
    return idx, value, os.getpid()


def _items(n: int = 12) -> list[tuple[int, np.ndarray]]:
    return [(i, np.linspace(-1.0, 1.0, 5) * (i + 1)) for i in range(n)]


def _fail(x: int) -> int:
    if x == 3:
        raise ValueError("box 3 failed")
    return x


def test_in_process_preserves_order() -> None:
    res = InProcessExecutor().map(_chunk_work, _items())
    assert [r[0] for r in res] == list(range(12))
    assert all(r[2] == os.getpid() for r in res)
    assert InProcessExecutor().map(_chunk_work, []) == []


def test_make_executor_parses_addresses() -> None:
    assert isinstance(make_executor(None), InProcessExecutor)
    assert isinstance(make_executor(""), InProcessExecutor)
    assert isinstance(make_executor("local"), InProcessExecutor)
    ex = make_executor("tcp://127.0.0.1:8786")
    assert isinstance(ex, DaskExecutor) and ex.address == "tcp://127.0.0.1:8786"
    assert isinstance(make_executor("127.0.0.1:8786"), DaskExecutor)
    with pytest.raises(BackendError, match="Ray"):
        make_executor("ray://head:10001")
    with pytest.raises(BackendError, match="Dask address"):
        make_executor("http://example:80")


def test_unreachable_scheduler_is_a_clear_error() -> None:
    ex = DaskExecutor("tcp://127.0.0.1:9", timeout=1.0)  # port 9 (discard): nothing listens
    with pytest.raises(BackendError, match="cannot connect"):
        ex.map(_chunk_work, _items(2))


@pytest.fixture(scope="module")
def local_cluster() -> Iterator[object]:
    distributed = pytest.importorskip("distributed")
    import cloudpickle

    # Workers cannot import this test module by name; ship its functions by value.
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    cluster = distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        env={"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"},
    )
    try:
        yield cluster
    finally:
        cluster.close()
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def test_dask_matches_in_process_and_uses_workers(local_cluster: object) -> None:
    items = _items()
    local = InProcessExecutor().map(_chunk_work, items)
    with DaskExecutor(local_cluster.scheduler_address) as ex:  # type: ignore[attr-defined]
        assert ex.n_workers() == 2
        remote = ex.map(_chunk_work, items)
    assert [(i, v) for i, v, _ in remote] == [(i, v) for i, v, _ in local]
    # the work really ran in the worker processes, not here
    assert os.getpid() not in {pid for _, _, pid in remote}


def test_dask_propagates_worker_errors(local_cluster: object) -> None:
    with DaskExecutor(local_cluster.scheduler_address) as ex:  # type: ignore[attr-defined]
        with pytest.raises(ValueError, match="box 3 failed"):
            ex.map(_fail, list(range(6)))


CERT_SPEC = """\
state   x[3]
action  a[1]
feature z[2]
predictor input = [x, a]

constraint z_max: z[1] <= 0.45

certify local:
    around samples eps 0.1
    ensure z_max
"""


def test_certify_on_dask_gives_the_in_process_verdicts(local_cluster: object) -> None:
    import torch

    from sarpdsl.certification import certify
    from sarpdsl.language.spec import parse_spec
    from sarpdsl.networks.models import mlp
    spec = parse_spec(CERT_SPEC, "<queue-test>")
    torch.manual_seed(0)
    policy, predictor = mlp(3, [8], 1).eval(), mlp(4, [8], 2).eval()
    samples = np.random.default_rng(1).normal(size=(24, 3))
    # the node cap, not the clock, bounds the search, so both runs explore the same tree
    opts = {"samples": samples, "chunk_size": 4, "time_budget": 60.0, "max_nodes": 200, "seed": 0}
    local = certify(spec, policy, predictor, **opts).to_json()  # type: ignore[arg-type]
    with DaskExecutor(local_cluster.scheduler_address) as ex:  # type: ignore[attr-defined]
        remote = certify(spec, policy, predictor, executor=ex, **opts).to_json()  # type: ignore[arg-type]
    assert local["verdict"] == remote["verdict"]
    for a, b in zip(local["constraints"], remote["constraints"], strict=True):
        assert (a["name"], a["domain"], a["verdict"], a["boxes"]) == (b["name"], b["domain"], b["verdict"], b["boxes"])
        assert abs(a["upper_bound"] - b["upper_bound"]) <= 1e-9 * (1 + abs(a["upper_bound"]))
        assert (a["counterexample"] is None) == (b["counterexample"] is None)
    assert [(r["box"], r["verdict"]) for r in local["regions"]] == [(r["box"], r["verdict"]) for r in remote["regions"]]
    # the case is not trivial: several boxes and more than one verdict
    boxes = local["constraints"][0]["boxes"]
    assert boxes["total"] == 24 and boxes["holds"] > 0 and boxes["violated"] + boxes["unknown"] > 0
