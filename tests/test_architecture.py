"""The split of docs/DESIGN.md, checked on every module the packages hold (found with pkgutil, not listed):

- the simulation side (``attnimp_sumo.sim``) never imports torch;
- the model side (``attnimp_sumo.model``) never imports libsumo;
- the neutral packages (``common``, ``scenes``, ``scoring``), ``pipeline`` and ``analysis`` import neither;
- no module reaches both torch and libsumo;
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
PACKAGES = ("attnimp_sumo", "analysis")
FORBIDDEN = ("torch", "libsumo")
SKIP = {"attnimp_sumo.__main__"}  # runs the CLI when imported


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
    if parts[0] == "analysis":
        return "neutral"
    sub = parts[1] if len(parts) > 1 else ""
    if sub == "sim":
        return "sim"
    if sub == "model":
        return "model"
    if sub in ("common", "scenes", "scoring", "pipeline", "study_stages") or module == "attnimp_sumo":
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


def test_the_packages_are_found() -> None:
    sides = {side_of(m) for m in MODULES}
    assert {"sim", "model", "neutral", "any"} <= sides
    assert "attnimp_sumo.sim.session" in MODULES and "attnimp_sumo.model.network" in MODULES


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
    # an import inside a function is seen by the static probe, not by the fresh interpreter
    assert "torch" in reached_forbidden("attnimp_sumo.cli.score")
    assert "torch" not in loaded_after_import("attnimp_sumo.cli.score")
