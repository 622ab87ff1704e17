"""The split of docs/DESIGN.md, checked on every module of the three packages (found with pkgutil, not listed):

- the simulation side (``attnimp_sumo.sim``) never imports torch;
- the model side (``attnimp_sumo.model``) never imports libsumo;
- the neutral packages (``sumo_scenarios``, ``common``, ``scenes``, ``scoring``), ``pipeline`` and
  ``analysis`` import neither;
- no module reaches both torch and libsumo;
- only ``attnimp_sumo.sim.session`` imports libsumo (everything else goes through a session);
- imports point down the layers (:data:`LAYERS`): no module imports one of a layer above its own, and
  ``sumo_scenarios`` imports nothing of the other two packages;
- nothing outside ``attnimp_sumo.cli`` imports ``attnimp_sumo.cli``.

Two probes. A fresh interpreter imports each module and reports whether torch or libsumo got loaded (what
really happens at import). And a static one: every ``import`` statement of the module, those inside
functions included, followed through the package's own modules, gives the set of modules the code can
reach when it runs; the rules above hold for that set too.
"""

from __future__ import annotations

import ast
import importlib.util
import pkgutil
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sumo_scenarios", "attnimp_sumo", "analysis")
FORBIDDEN = ("torch", "libsumo")
SKIP = {"attnimp_sumo.__main__"}  # runs the CLI when imported
LIBSUMO_HOME = "attnimp_sumo.sim.session"

#: The layers, bottom first: a module may import its own layer and those below, never one above. ``sim``
#: and ``model`` share a layer and may not import each other (the torch / libsumo split); ``analysis``
#: reads files with the neutral code; the command line is the front door over all three.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("sumo_scenarios",),
    ("attnimp_sumo", "attnimp_sumo.common"),
    ("attnimp_sumo.scoring",),
    ("attnimp_sumo.scenes",),
    ("attnimp_sumo.sim", "attnimp_sumo.model", "attnimp_sumo.av2", "attnimp_sumo.api"),
    ("attnimp_sumo.pipeline", "attnimp_sumo.study_stages", "attnimp_sumo.entries", "attnimp_sumo.stages",
     "attnimp_sumo.bench"),
    ("analysis",),
    ("attnimp_sumo.cli", "attnimp_sumo.__main__"),
)
SIBLINGS_APART = {"attnimp_sumo.sim": "attnimp_sumo.model", "attnimp_sumo.model": "attnimp_sumo.sim"}


def all_modules() -> list[str]:
    out = []
    for pkg in PACKAGES:
        out.append(pkg)
        path = [str(ROOT / pkg)]
        out += [m.name for m in pkgutil.walk_packages(path, f"{pkg}.") if m.name not in SKIP]
    return sorted(out)


MODULES = all_modules()


def side_of(module: str) -> str:
    """What a module may reach: 'sim' (no torch), 'model' (no libsumo), 'neutral' (neither), 'any'."""
    parts = module.split(".")
    if parts[0] in ("analysis", "sumo_scenarios"):
        return "neutral"
    sub = parts[1] if len(parts) > 1 else ""
    if sub == "sim":
        return "sim"
    if sub == "model":
        return "model"
    if sub in ("common", "scenes", "scoring", "pipeline", "study_stages", "entries", "stages") or module == "attnimp_sumo":
        return "neutral"
    return "any"  # cli/, bench/: a module of either side, never both


def allowed(side: str) -> set[str]:
    return {"sim": {"libsumo"}, "model": {"torch"}, "neutral": set(), "any": {"torch", "libsumo"}}[side]


def _source_of(module: str) -> Path | None:
    spec = importlib.util.find_spec(module)
    return Path(spec.origin) if spec and spec.origin and spec.origin.endswith(".py") else None


@cache
def direct_imports(module: str) -> frozenset[str]:
    """Every module named by an import statement of ``module`` (anywhere in it), absolute."""
    src = _source_of(module)
    if src is None:
        return frozenset()
    tree = ast.parse(src.read_text(), str(src))
    is_pkg = src.name == "__init__.py"
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                head = base[: len(base) - (node.level - 1)]
                mod = ".".join(head + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            for a in node.names:  # ``from pkg import submodule``
                cand = f"{mod}.{a.name}"
                if cand.split(".")[0] in PACKAGES and importlib.util.find_spec(mod) is not None:
                    try:
                        if importlib.util.find_spec(cand) is not None:
                            out.add(cand)
                    except (ImportError, ValueError):
                        pass
    return frozenset(out)


@cache
def module_edges(module: str) -> frozenset[str]:
    """The modules of the three packages that ``module`` depends on, for cycles: like
    :func:`direct_imports`, but ``from pkg import submodule`` is an edge to the submodule only (importing a
    package's submodule is no dependence on what the package's ``__init__`` imports)."""
    src = _source_of(module)
    if src is None:
        return frozenset()
    tree = ast.parse(src.read_text(), str(src))
    base = module.split(".") if src.name == "__init__.py" else module.split(".")[:-1]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            mod = ".".join(base[: len(base) - (node.level - 1)] + ([node.module] if node.module else [])) \
                if node.level else (node.module or "")
            subs = {f"{mod}.{a.name}" for a in node.names} & set(MODULES)
            out |= subs if len(subs) == len(node.names) else {mod, *subs}
    return frozenset(m for m in out if m in MODULES and m != module)


def import_cycles() -> list[list[str]]:
    """The strongly connected components of more than one module in the graph of :func:`module_edges`."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(module_edges(v)):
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
            if len(comp) > 1:
                out.append(sorted(comp))

    for m in MODULES:
        if m not in index:
            visit(m)
    return out


@cache
def reachable(module: str) -> frozenset[str]:
    """The package's own modules and the external top-level packages ``module`` can import when run."""
    seen: set[str] = set()
    todo = [module]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        parts = m.split(".")
        if parts[0] in PACKAGES:
            # importing a.b.c runs a/__init__ and a/b/__init__ too
            todo += [".".join(parts[:i]) for i in range(1, len(parts))]
            todo += list(direct_imports(m))
    return frozenset(seen)


def reached_forbidden(module: str) -> set[str]:
    return {f for f in FORBIDDEN if any(m == f or m.startswith(f + ".") for m in reachable(module))}


def loaded_after_import(module: str) -> set[str]:
    code = f"import sys, {module}; print(' '.join(m for m in {FORBIDDEN!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    return set(out.split())


def room_of(module: str) -> str:
    """The entry of :data:`LAYERS` a module belongs to (the longest that is it or a package above it)."""
    rooms = [r for layer in LAYERS for r in layer if module == r or module.startswith(r + ".")]
    assert rooms, f"{module}: in no layer of LAYERS"
    return max(rooms, key=len)


def layer_of(module: str) -> int:
    room = room_of(module)
    return next(i for i, layer in enumerate(LAYERS) if room in layer)


def own_imports(module: str) -> set[str]:
    """The modules of the three packages that ``module``'s import statements name (functions included)."""
    return {m for m in direct_imports(module) if m.split(".")[0] in PACKAGES}


def test_the_packages_are_found() -> None:
    sides = {side_of(m) for m in MODULES}
    assert {"sim", "model", "neutral", "any"} <= sides
    assert "attnimp_sumo.sim.session" in MODULES and "attnimp_sumo.model.network" in MODULES
    assert "sumo_scenarios.importer" in MODULES and "analysis.report" in MODULES
    assert {layer_of(m) for m in MODULES} == set(range(len(LAYERS)))  # every layer holds a module


@pytest.mark.parametrize("module", MODULES)
def test_imports_point_down_the_layers(module: str) -> None:
    mine = layer_of(module)
    up = sorted(m for m in own_imports(module) if layer_of(m) > mine)
    assert not up, f"{module} (layer {room_of(module)}) imports {up}, of a layer above its own"
    apart = SIBLINGS_APART.get(room_of(module))
    across = sorted(m for m in own_imports(module) if apart and room_of(m) == apart)
    assert not across, f"{module} imports {across} ({room_of(module)} and {apart} do not import each other)"


def test_no_import_cycles() -> None:
    """A cycle (two modules importing each other, at the top or inside functions) means one concept is
    split over both, or an interface imports its implementations (a factory belongs apart)."""
    assert import_cycles() == []


@pytest.mark.parametrize("module", [m for m in MODULES if m.startswith("sumo_scenarios")])
def test_sumo_scenarios_stands_alone(module: str) -> None:
    other = sorted(m for m in reachable(module) if m.split(".")[0] in PACKAGES and not m.startswith("sumo_scenarios"))
    assert not other, f"{module} can import {other}: sumo_scenarios is the bottom layer and imports neither package"


@pytest.mark.parametrize("module", [m for m in MODULES if m != LIBSUMO_HOME])
def test_only_the_session_imports_libsumo(module: str) -> None:
    named = sorted(m for m in direct_imports(module) if m == "libsumo" or m.startswith("libsumo."))
    assert not named, f"{module} imports {named}; only {LIBSUMO_HOME} imports libsumo (use a SumoSession)"


@pytest.mark.parametrize("module", MODULES)
def test_a_fresh_import_loads_only_what_its_side_allows(module: str) -> None:
    got = loaded_after_import(module)
    assert got <= allowed(side_of(module)), f"{module} ({side_of(module)} side) loads {sorted(got)}"
    assert got != set(FORBIDDEN), f"{module} loads both torch and libsumo"


@pytest.mark.parametrize("module", MODULES)
def test_no_import_statement_reaches_past_its_side(module: str) -> None:
    got = reached_forbidden(module)
    assert got <= allowed(side_of(module)), f"{module} ({side_of(module)} side) can import {sorted(got)}"
    assert got != set(FORBIDDEN), f"{module} can import both torch and libsumo"


@pytest.mark.parametrize("module", [m for m in MODULES if not m.startswith("attnimp_sumo.cli")])
def test_nothing_outside_the_cli_imports_the_cli(module: str) -> None:
    cli = sorted(m for m in direct_imports(module) if m == "attnimp_sumo.cli" or m.startswith("attnimp_sumo.cli."))
    assert not cli, f"{module} imports {cli}"


def test_the_probes_see_what_a_module_imports() -> None:
    assert loaded_after_import("attnimp_sumo.model.network") == {"torch"}
    assert loaded_after_import("attnimp_sumo.sim.session") == {"libsumo"}
    assert "libsumo" in direct_imports(LIBSUMO_HOME)
    assert layer_of("attnimp_sumo.sim.counterfactual") > layer_of("attnimp_sumo.common.files")
    assert room_of("attnimp_sumo.common.files") == "attnimp_sumo.common" and room_of("attnimp_sumo") == "attnimp_sumo"
    # an import inside a function is seen by the static probe, not by the fresh interpreter
    assert "torch" in reached_forbidden("attnimp_sumo.cli.score")
    assert "torch" not in loaded_after_import("attnimp_sumo.cli.score")
