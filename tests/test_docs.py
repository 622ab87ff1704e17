"""The front door and the map are true: README.md is short and starts with the two commands CI runs,
docs/DESIGN.md's package map names every module of the three packages and only files that exist, and the
committed study READMEs name commands, not a machine's folders."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sumo_scenarios", "attnimp_sumo", "analysis")
TOP = (*PACKAGES, "tests")


def package_map() -> str:
    """The code block of DESIGN.md's section 3."""
    text = (ROOT / "docs" / "DESIGN.md").read_text(encoding="utf-8")
    sec = text[text.index("## 3. Package map"):]
    start = sec.index("```") + 3
    return sec[start:sec.index("```", start)]


def sections(block: str) -> dict[str, str]:
    """The map's text of each top-level folder (a line starting with ``<name>/``), by name."""
    out: dict[str, list[str]] = {}
    cur = None
    for line in block.splitlines():
        m = re.match(r"^(\w+)/", line)
        if m and m.group(1) in TOP:
            cur = m.group(1)
        if cur:
            out.setdefault(cur, []).append(line)
    return {k: "\n".join(v) for k, v in out.items()}


def modules(pkg: str) -> list[Path]:
    return sorted(p for p in (ROOT / pkg).rglob("*.py")
                  if p.name != "__init__.py" and "data" not in p.relative_to(ROOT).parts)


def test_the_map_has_a_section_per_package() -> None:
    assert set(sections(package_map())) == set(TOP)


@pytest.mark.parametrize("pkg", PACKAGES)
def test_the_map_names_every_module_and_subpackage(pkg: str) -> None:
    text = sections(package_map())[pkg]
    named = set(re.findall(r"[\w.]+\.py", text))
    missing = [str(p.relative_to(ROOT)) for p in modules(pkg) if p.name not in named]
    assert not missing, f"docs/DESIGN.md's package map does not name {missing}"
    dirs = {p.parent.name for p in modules(pkg)} - {pkg}
    assert not [d for d in sorted(dirs) if f"{d}/" not in text], "a sub-package is missing from the map"


@pytest.mark.parametrize("pkg", PACKAGES)
def test_the_map_names_only_modules_that_exist(pkg: str) -> None:
    text = sections(package_map())[pkg]
    have = {p.name for p in modules(pkg)} | {"__init__.py"}
    gone = sorted(set(re.findall(r"[\w.]+\.py", text)) - have)
    assert not gone, f"docs/DESIGN.md's package map names {gone}, which {pkg}/ does not hold"


def test_the_maps_test_folders_exist() -> None:
    text = sections(package_map())["tests"]
    named = re.findall(r"\b(\w+)/", text.split("\n", 1)[0][len("tests/"):])
    assert all((ROOT / "tests" / d).is_dir() for d in named), named


def test_the_readme_is_a_front_door_that_starts_with_the_two_commands() -> None:
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; stage manuals belong in docs/"
    assert lines[0] == "```" and lines[3] == "```"
    assert lines[1].endswith(".venv/bin/attnimp demo") and lines[2].endswith(".venv/bin/python -m pytest -q")
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert lines[2] in ci  # CI runs the README's test command
    for link in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", "\n".join(lines)):
        if not link.startswith("http"):
            assert (ROOT / link).exists(), f"README.md links to {link}, which does not exist"


def test_the_manual_links_resolve() -> None:
    text = (ROOT / "docs" / "usage.md").read_text(encoding="utf-8")
    for link in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if not link.startswith("http"):
            assert (ROOT / "docs" / link).exists(), f"docs/usage.md links to {link}, which does not exist"


MACHINE_PATH = re.compile(r"(?<![\w$])/(?:work|tmp|home|root|mnt|scratch|data)/[\w.-]+")


@pytest.mark.parametrize("readme", sorted((ROOT / "analysis" / "results").glob("*/README.md")),
                         ids=lambda p: p.parent.name)
def test_study_readmes_name_commands_not_a_machines_folders(readme: Path) -> None:
    found = sorted(set(MACHINE_PATH.findall(readme.read_text(encoding="utf-8"))))
    assert not found, f"{readme.relative_to(ROOT)} names folders of the machine it was made on: {found}"


def test_tests_sit_in_one_folder_per_package() -> None:
    """A change to one room shows its tests: no test module at the top of tests/ but the two about the tree."""
    top = sorted(p.name for p in (ROOT / "tests").glob("test_*.py"))
    assert top == ["test_architecture.py", "test_docs.py"], top
    folders = sorted(d.name for d in (ROOT / "tests").iterdir() if d.is_dir() and (d / "__init__.py").is_file())
    assert folders and all(list((ROOT / "tests" / d).glob("test_*.py")) for d in folders), folders
