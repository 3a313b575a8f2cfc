"""The layering rules, read from the source: sitl and fc never import each other, neither imports
ground, configschema (the loaders' shared helper) imports none of them, and the pure modules load
no I/O (sockets, Zenoh, MAVSDK, processes), directly or through the project's modules they load."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sitl", "fc", "ground", "configschema", "broadcast")
IO = {"socket", "select", "selectors", "subprocess", "zenoh", "mavsdk", "aiohttp", "http", "urllib"}
PURE = ("configschema", "broadcast/wire.py", "broadcast/adsb.py", "broadcast/reports.py", "broadcast/remote_id.py",
        "fc/cmpc", "fc/core.py", "fc/frames.py", "fc/tracks.py", "sitl/dynamics.py", "sitl/vehicle.py",
        "sitl/wind.py", "sitl/autopilot.py", "ground/traffic/spec.py", "ground/traffic/sim.py",
        "ground/traffic/intruders.py", "ground/scenario/spec.py", "ground/scenario/lockstep.py",
        "ground/scenario/metrics.py", "ground/scenario/claims.py",
        "ground/campaign/model.py")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def imports(path: Path, top_level_only: bool) -> set[str]:
    """Absolute module names ``path`` imports (every import, or those that run when it loads)."""
    tree = ast.parse(path.read_text(), str(path))
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in MODULES}
    return out


def loaded(module: str) -> set[str]:
    """Every module that loading ``module`` loads: its top-level imports, through the project's own."""
    seen, todo = set(), [module]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        parents = [".".join(m.split(".")[:i]) for i in range(1, m.count(".") + 1)]  # a package loads first
        todo += [p for p in parents if p in MODULES]
        if m in MODULES:
            todo += sorted(imports(MODULES[m], top_level_only=True))
    return seen


@pytest.mark.parametrize(("package", "forbidden"), [("sitl", {"fc", "ground"}), ("fc", {"sitl", "ground"}),
                                                    ("configschema", {"sitl", "fc", "ground"}),
                                                    ("broadcast", {"sitl", "fc", "ground"})])
def test_sitl_and_fc_never_import_each_other_nor_ground(package, forbidden):
    bad = [(name, imp) for name, path in MODULES.items() if name.split(".")[0] == package
           for imp in imports(path, top_level_only=False) if imp.split(".")[0] in forbidden]
    assert not bad, bad


def test_the_pure_modules_load_no_io():
    rel = {m: p.relative_to(ROOT).as_posix() for m, p in MODULES.items()}
    missing = [x for x in PURE if not any(r == x or r.startswith(x.rstrip("/") + "/") for r in rel.values())]
    assert not missing, f"entries of PURE that name no module: {missing}"  # each entry, not a count
    pure = [m for m, r in rel.items() if any(r == x or r.startswith(x.rstrip("/") + "/") for x in PURE)]
    bad = {m: sorted(x for x in loaded(m) if x.split(".")[0] in IO) for m in pure}
    assert not {m: io for m, io in bad.items() if io}


def test_the_rules_see_a_violation():
    """The checks read real imports: the process modules do load I/O."""
    assert "zenoh" in {x.split(".")[0] for x in loaded("ground.traffic.app")}
    assert "mavsdk" in {x.split(".")[0] for x in imports(MODULES["fc.app"], top_level_only=False)}


def test_no_module_imports_another_ones_private_names():
    files = list(MODULES.values()) + list((ROOT / "tests").rglob("*.py"))
    bad = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
                bad += [f"{path.relative_to(ROOT)}: {node.module}.{a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
    assert not bad, bad


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of a graph: each strongly connected set of two or more modules."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v: str) -> None:  # Tarjan's algorithm; the graphs here are a few hundred modules deep at most
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while not group or group[-1] != v:
                group.append(stack.pop())
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_no_import_circle_in_ground():
    """Every import counts, deferred ones too: a module that imports back its importer inside a
    function is a circle waiting for the day the import moves to the top."""
    edges = {m: {x for x in imports(p, top_level_only=False) if x in MODULES and x != m and x.startswith("ground")}
             for m, p in MODULES.items() if m.startswith("ground")}
    assert not circles(edges)
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]  # and it sees one
