"""The import graph of the installed packages, read with ast (nothing is executed): no cycle
between modules, and every import points down the layers.

  layer 0  selfcal_core           the algorithm and its types (not its drivers)
  layer 1  selfcal_core.drivers   the arms behind TouchDriver
  layer 2  services.wire          proto, topics, codec, MCAP, the run spec, the Zenoh session
           (and `services` itself, which holds only the version)
  layer 3  services.*             the processes, their node shell, the launcher's follower
  layer 3  replay                 offline re-estimation, views, report
  layer 4  services.cli           one module per verb

A module may import its own room and the rooms of lower layers; the two rooms of layer 3 never
import each other. Imports inside functions count too: a lazy import is still a dependency."""

import ast
import os

import pytest

import replay
import selfcal_core
import services

ROOTS = {"selfcal_core": selfcal_core, "services": services, "replay": replay}


def room(module: str) -> tuple[int, str]:
    """(layer, room) of one of our modules."""
    for prefix, layer in (("services.cli", 4), ("services.wire", 2), ("selfcal_core.drivers", 1)):
        if module == prefix or module.startswith(prefix + "."):
            return layer, prefix
    if module == "services":
        return 2, "services.wire"
    top = module.split(".")[0]
    return {"selfcal_core": (0, "selfcal_core"), "services": (3, "services"), "replay": (3, "replay")}[top]


def modules() -> dict[str, str]:
    """module name -> file, for every module of the three packages."""
    out = {}
    for top, pkg in ROOTS.items():
        base = os.path.dirname(pkg.__file__)
        for folder, _, files in os.walk(base):
            for f in files:
                if f.endswith(".py") and not f.endswith("_pb2.py"):
                    rel = os.path.relpath(os.path.join(folder, f), base)[:-3].split(os.sep)
                    if rel[-1] == "__init__":
                        rel = rel[:-1]
                    out[".".join([top, *rel])] = os.path.join(folder, f)
    return out


def imports(name: str, path: str, known: set[str]) -> set[str]:
    """Our modules that `name` imports explicitly (absolute or relative, at any depth)."""
    is_pkg = path.endswith("__init__.py")
    package = name if is_pkg else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(open(path).read(), path)):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[:len(parts) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for t in targets:
            while t and t not in known:  # `from pkg import name`: the module pkg.name, else pkg
                t = t.rsplit(".", 1)[0] if "." in t else ""
            if t and t != name:
                found.add(t)
    return found


@pytest.fixture(scope="module")
def graph():
    mods = modules()
    assert len(mods) > 40 and "services.wire.codec" in mods and "selfcal_core.drivers.skill" in mods
    known = set(mods)
    return {m: imports(m, p, known) for m, p in mods.items()}


def test_no_cycle_between_modules(graph):
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def strong(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            strong(v)
    assert not cycles, f"import cycles: {cycles}"


def test_every_import_points_down_the_layers(graph):
    bad = []
    for m, targets in graph.items():
        layer, home = room(m)
        for t in targets:
            t_layer, t_room = room(t)
            if t_room != home and (t_layer > layer or t_layer == layer):
                bad.append(f"{m} ({home}) imports {t} ({t_room})")
    assert not bad, "\n".join(sorted(bad))


def test_the_rules_catch_a_wrong_import(graph):
    """The checker itself: an edge from the wire up to a service, or from replay to a service
    process, is what it reports."""
    for m, t in (("services.wire.codec", "services.estimator"), ("replay.replay", "services.estimator"),
                 ("selfcal_core.calibrate", "selfcal_core.drivers.kinematic")):
        (layer, home), (t_layer, t_room) = room(m), room(t)
        assert t_room != home and t_layer >= layer, (m, t)
