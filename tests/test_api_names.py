"""The public API stays the documented functions whatever was imported first, and the package docstring runs.

Each import order runs in a fresh interpreter (module caching makes the order matter only once
per process): every module of the package (pkgutil.walk_packages) is imported forward, in
reverse, in three seeded shuffles, and after the public names were first looked up; then
``sarpdsl.<name>`` and ``from sarpdsl import <name>`` must both be the defining function.
"""

from __future__ import annotations

import importlib
import json
import os
import pkgutil
import random
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import sarpdsl

ROOT = Path(__file__).resolve().parent.parent

# documented public function -> the module that defines it
DOCUMENTED = {
    "load_spec": "sarpdsl.language.spec",
    "repair": "sarpdsl.repairing.sarp",
    "certify": "sarpdsl.certification",
    "repair_until_certified": "sarpdsl.certification.loop",
}


def _all_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.walk_packages(sarpdsl.__path__, "sarpdsl.") if not m.name.endswith("__main__"))


# One interpreter; heavy third-party packages are imported once, then every order runs in a
# forked child that starts with only `sarpdsl` itself imported (the binding of public names
# depends only on the order of *sarpdsl's* modules).
_CHILD = textwrap.dedent(
    """
    import importlib, inspect, json, os, sys, types
    for heavy in ("numpy", "torch", "lark", "scipy", "cvxpy", "onnx", "onnxruntime", "bound_propagation", "matplotlib"):
        try:
            importlib.import_module(heavy)
        except ImportError:
            pass
    import sarpdsl
    orders = json.loads(sys.argv[1])
    documented = json.loads(sys.argv[2])

    def check(order, names_first):
        if names_first:
            for name in documented:
                getattr(sarpdsl, name)
        for mod in order:
            importlib.import_module(mod)
        problems = []
        ns = {}
        exec("from sarpdsl import " + ", ".join(documented), ns)
        for name, home in documented.items():
            for how, value in (("sarpdsl." + name, getattr(sarpdsl, name)), ("from sarpdsl import " + name, ns[name])):
                if isinstance(value, types.ModuleType) or not inspect.isfunction(value):
                    problems.append(f"{how} is {value!r}, not a function")
                elif (value.__module__, value.__name__) != (home, name):
                    problems.append(f"{how} is {value.__module__}.{value.__name__}, expected {home}.{name}")
        for name in sarpdsl.__all__:
            if isinstance(getattr(sarpdsl, name), types.ModuleType):
                problems.append(f"sarpdsl.{name} is a module")
        return problems

    results = {}
    for label, (order, mode) in orders.items():
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(r)
            try:
                out = check(order, mode == "names-first")
            except BaseException as exc:
                out = [f"{type(exc).__name__}: {exc}"]
            os.write(w, json.dumps(out).encode())
            os._exit(0)
        os.close(w)
        with os.fdopen(r) as fh:
            data = fh.read()
        os.waitpid(pid, 0)
        results[label] = json.loads(data) if data else ["child died"]
    print(json.dumps(results))
    """
)


def _orders() -> dict[str, tuple[list[str], str]]:
    mods = _all_modules()
    orders = {"forward": (mods, "modules-first"), "reverse": (mods[::-1], "modules-first"),
              "names-first": (mods, "names-first")}
    for seed in (0, 1, 2):
        shuffled = list(mods)
        random.Random(seed).shuffle(shuffled)
        orders[f"shuffle-{seed}"] = (shuffled, "modules-first")
    return orders


def _run_orders(orders: dict[str, tuple[list[str], str]], documented: dict[str, str], prelude: str = "") -> dict[str, list[str]]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", prelude + _CHILD, json.dumps(orders), json.dumps(documented)],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_public_names_survive_every_import_order() -> None:
    results = _run_orders(_orders(), DOCUMENTED)
    assert set(results) == set(_orders())
    failures = {label: problems for label, problems in results.items() if problems}
    assert not failures, failures


def test_the_order_check_can_fail() -> None:
    # the control: a module bound to a public name (what `import sarpdsl.certify` did) is reported
    prelude = "import sys, types, sarpdsl; sarpdsl.certify = types.ModuleType('sarpdsl.certify')\n"
    results = _run_orders({"one": ([], "modules-first")}, {"certify": "sarpdsl.certification"}, prelude)
    assert any("is <module 'sarpdsl.certify'>, not a function" in p for p in results["one"]), results


def test_no_module_is_named_like_a_public_name() -> None:
    public = set(sarpdsl.__all__)
    for info in pkgutil.walk_packages(sarpdsl.__path__, "sarpdsl."):
        parent, _, leaf = info.name.rpartition(".")
        if parent == "sarpdsl":
            assert leaf not in public, f"module {info.name} is named like the public name sarpdsl.{leaf}"
        if info.name.endswith("__main__"):
            continue
        pkg = importlib.import_module(parent)
        # a submodule named like one of its package's own public names would rebind it on import
        assert leaf not in set(getattr(pkg, "__all__", ())), f"module {info.name} shadows {parent}.{leaf}"


def test_lazy_names_resolve_and_dir_lists_them() -> None:
    for name in sarpdsl.__all__:
        assert getattr(sarpdsl, name) is not None
    assert set(sarpdsl.__all__) <= set(dir(sarpdsl))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        sarpdsl.nope  # noqa: B018


def test_package_docstring_example_runs(tmp_path: Path) -> None:
    doc = sarpdsl.__doc__ or ""
    assert "::\n" in doc
    code = textwrap.dedent(doc.split("::\n", 1)[1])
    assert "sarpdsl.repair(" in code and "sarpdsl.certify(" in code and "sarpdsl.load_spec(" in code
    script = tmp_path / "example.py"
    script.write_text(code)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert lines[0].startswith("repair: ") and lines[0].endswith(" -> 0 violating states"), proc.stdout
    assert lines[1] in ("certify: HOLDS", "certify: VIOLATED", "certify: UNKNOWN")
    assert lines[2].startswith("repair until certified: ")
    assert "HiGHS" not in proc.stdout  # solver banners go to stderr
