"""The floors of the house (docs/architecture.md): an import only goes down, and no module-level cycle.

Floors, top to bottom: edges (CLI, commands, batch scheduling, service) -> jobs (one function per job,
the only callers of io for products) -> stages (arrays in, arrays out) -> io (the only place that opens
files) -> base (grid, errors, config, classes, util). Imports inside a floor are allowed. Every import is
read from the source with :mod:`ast` (function-level imports included, ``TYPE_CHECKING`` blocks left
out), so a lazy import cannot hide a layering break.

``DEBT`` lists the upward imports that exist today, each with what it is; the test fails when a new one
appears *and* when a listed one is gone (then delete its line), so the list only shrinks.
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "aerialmap"

FLOORS = ["base", "io", "stages", "jobs", "edges"]  # bottom to top

# module (or package prefix) -> floor; the longest matching prefix wins
FLOOR_OF = {
    "aerialmap": "base",  # __init__
    "aerialmap.grid": "base", "aerialmap.errors": "base", "aerialmap.config": "base",
    "aerialmap.classes": "base", "aerialmap.util": "base", "aerialmap._grid_kernels": "base",
    "aerialmap.io": "io", "aerialmap.models": "io",
    "aerialmap.features": "stages", "aerialmap.classify": "stages", "aerialmap.cost": "stages",
    "aerialmap.plan": "stages", "aerialmap.rover": "stages", "aerialmap.synth": "stages",
    "aerialmap.jobs": "jobs",
    "aerialmap.pipeline": "jobs",
    "aerialmap.configdoc": "edges",  # the configuration reference of every edge's files
    "aerialmap.cli": "edges", "aerialmap.commands": "edges", "aerialmap.batch": "edges",
    "aerialmap.service": "edges", "aerialmap.batch.config": "jobs", "aerialmap.batch.jobfile": "jobs",
}

# (importer, imported) -> what it is. Upward imports that exist; each is a known debt of issue 18.
DEBT: dict[tuple[str, str], str] = {}


# Stages take arrays and return arrays: they import no io module and no file library. Stage modules that
# still read or write files today, with what they do (known debts of issue 18; the list only shrinks).
FILE_LIBRARIES = ("aerialmap.io", "rasterio", "laspy", "lazrs", "imageio", "PIL", "json", "joblib")
FILE_DEBT: dict[str, str] = {}
# data objects of io that stages may take as input (the one small object passed between steps)
DATA_TYPES = {("aerialmap.io.pointcloud", "PointCloud")}


def floor(module: str) -> str:
    best = max((p for p in FLOOR_OF if module == p or module.startswith(p + ".")), key=len)
    return FLOOR_OF[best]


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(mod: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _type_checking_blocks(tree: ast.AST) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                for n in ast.walk(sub):
                    skip.add(id(n))
    return skip


def imports(top_level_only: bool = False, *, external: bool = False) -> dict[str, set[str]]:
    """Module -> the aerialmap modules it imports (``from x import y`` counts as x.y when that is a module)."""
    modules = {module_name(p): p for p in PKG.rglob("*.py")}
    out: dict[str, set[str]] = {}
    for mod, path in modules.items():
        tree = ast.parse(path.read_text())
        skip = _type_checking_blocks(tree)
        nodes = tree.body if top_level_only else ast.walk(tree)
        found = set()
        for node in nodes:
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names if external or a.name.startswith("aerialmap")}
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(mod, path.name == "__init__.py", node)
                if not target.startswith("aerialmap"):
                    if external:
                        found.add(target)
                    continue
                if all((target, a.name) in DATA_TYPES for a in node.names):
                    continue
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    found.add(sub if sub in modules else target)
        found.discard(mod)
        out[mod] = found if external else {f for f in found if f in modules}
    return out


def test_every_module_has_a_floor():
    for mod in imports():
        assert floor(mod) in FLOORS, mod


def test_imports_only_go_down():
    rank = {f: i for i, f in enumerate(FLOORS)}
    up = {(m, t) for m, ts in imports().items() for t in ts if rank[floor(t)] > rank[floor(m)]}
    new = sorted(up - set(DEBT))
    assert not new, "imports that go up a floor (see docs/architecture.md): " + ", ".join(
        f"{m} ({floor(m)}) -> {t} ({floor(t)})" for m, t in new)
    gone = sorted(set(DEBT) - up)
    assert not gone, f"these debts are paid, delete them from DEBT: {gone}"


def test_stages_open_no_files():
    def is_file_lib(name: str) -> bool:
        return any(name == lib or name.startswith(lib + ".") for lib in FILE_LIBRARIES)

    found = {m: sorted(t for t in ts if is_file_lib(t)) for m, ts in imports(external=True).items()
             if floor(m) == "stages"}
    found = {m: ts for m, ts in found.items() if ts}
    new = {m: ts for m, ts in found.items() if m not in FILE_DEBT}
    assert not new, f"stage modules that import io or file libraries (move the reading to aerialmap/io): {new}"
    gone = sorted(set(FILE_DEBT) - set(found))
    assert not gone, f"these stages open no file any more, delete them from FILE_DEBT: {gone}"


def test_no_import_cycles_between_modules():
    graph = imports(top_level_only=True)
    # Tarjan's strongly connected components
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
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
            # a package and its own __init__ re-exports are not a cycle of code
            real = [c for c in comp if not any(o != c and o.startswith(c + ".") for o in comp)]
            if len(real) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, f"module-level import cycles: {cycles}"


def test_the_map_of_the_house_names_every_module():
    text = (PKG.parent / "docs" / "architecture.md").read_text()
    missing = [m for m in imports() if m != "aerialmap" and f"`{m.removeprefix('aerialmap.')}`" not in text
               and not m.rsplit(".", 1)[-1].startswith("_")]
    assert not missing, f"docs/architecture.md lacks a line for: {', '.join(sorted(missing))}"


def test_cost_raster_tags_are_written_in_one_place():
    """Every cost raster of the package goes through io.raster.write_cost_map (its tags: vehicle,
    vehicle_profile, classes, classes_file), so no path can write a cost product with other tags."""
    callers = []
    for path in PKG.rglob("*.py"):
        mod = module_name(path)
        for node in ast.walk(ast.parse(path.read_text())):
            name = (node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", None)) \
                if isinstance(node, ast.Call) else None
            if name == "write_cost_raster" and mod != "aerialmap.io.raster":
                callers.append(f"{mod}:{node.lineno}")
    assert not callers, f"cost rasters written without io.raster.write_cost_map: {callers}"
