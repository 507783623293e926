"""The project's modules import one way: no cycle among them (module-level and deferred
imports alike), and nothing in rolls_core or msg_adapters reaches the ROS layer."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rolls_core", "msg_adapters", "rolls_ros")


def project_modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the project's packages."""
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = f
    return mods


def imported_names(module: str, is_package: bool, node: ast.AST) -> list[str]:
    """The dotted names one import statement of ``module`` brings in (relative ones resolved)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        parent = ".".join(base + ([node.module] if node.module else []))
    else:
        parent = node.module
    # `from pkg import name`: the submodule pkg.name when there is one, else pkg itself
    return [f"{parent}.{a.name}" for a in node.names] + [parent]


def import_graph() -> dict[str, set[str]]:
    mods = project_modules()
    graph: dict[str, set[str]] = {}
    for mod, path in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            names = imported_names(mod, path.name == "__init__.py", node)
            if isinstance(node, ast.ImportFrom):
                subs = [n for n in names[:-1] if n in mods]
                names = subs if len(subs) == len(names) - 1 else subs + [names[-1]]
            for name in names:
                parts = name.split(".")
                for k in range(len(parts), 0, -1):  # the longest project module the name lies in
                    cand = ".".join(parts[:k])
                    if cand in mods:
                        if cand != mod:
                            deps.add(cand)
                        break
        graph[mod] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_cycle_finder_finds_a_known_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(g) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_relative_imports_resolve_to_the_submodule():
    node = ast.parse("from . import distributed").body[0]
    assert imported_names("rolls_core.train.loop", False, node) == ["rolls_core.train.distributed", "rolls_core.train"]
    node = ast.parse("from ..labels import height_map").body[0]
    assert imported_names("rolls_core.data.bags", False, node)[-1] == "rolls_core.labels"


def test_no_import_cycle_among_the_projects_modules():
    graph = import_graph()
    assert len(graph) > 80  # the walk saw the whole project
    assert cycles(graph) == []


def test_imports_flow_one_way():
    graph = import_graph()
    for mod, deps in graph.items():
        if mod.startswith(("rolls_core", "msg_adapters")):
            assert not [d for d in deps if d.startswith("rolls_ros")], mod
        if mod.startswith("msg_adapters"):
            assert not [d for d in deps if d.startswith("rolls_core")], mod


def test_the_core_names_no_ros_module_by_string():
    """rolls_core finds the ROS layer's command and benchmarks through entry points only."""
    named = []
    for mod, path in project_modules().items():
        if not mod.startswith(("rolls_core", "msg_adapters")):
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith("rolls_ros."):
                named.append((mod, node.value))
    assert named == []


def test_ros_layer_commands_come_from_entry_points():
    from rolls_core.benchmarks import suites
    from rolls_core.cli import commands

    assert commands()["replay"][0] == "rolls_ros.replay"
    assert commands()["replay"][1].startswith("run the node's pipeline")
    assert {"node", "node_bev_seg"} <= set(suites()) and "predictor" in suites()
