"""The repository as a product: no machine paths in tracked files, and the README's examples run."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TMP = "/" + "tmp/"  # spelt in two parts so that this file does not match itself


def _tracked_text_files() -> list[Path]:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    listing = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True)
    if listing.returncode != 0:
        pytest.skip("not a git checkout")
    files = []
    for name in listing.stdout.decode().split("\0"):
        path = ROOT / name
        if not name or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:  # binary (weights, images)
            continue
        files.append(path)
    return files


def test_no_tracked_file_names_this_machine_or_a_temporary_folder():
    needles = [str(ROOT) + "/", TMP]
    hits = []
    for path in _tracked_text_files():
        text = path.read_text(errors="replace")
        for number, line in enumerate(text.splitlines(), 1):
            if any(needle in line for needle in needles):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:120]}")
    assert not hits, "machine paths in tracked files:\n" + "\n".join(hits)


def readme_python_blocks() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_the_readme_has_python_examples():
    assert readme_python_blocks()


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(readme_python_blocks())))
def test_a_readme_python_block_runs(index, tmp_path):
    """Each block runs as its own script from the repository root, as a newcomer would paste it."""
    code = readme_python_blocks()[index]
    script = tmp_path / f"readme_block_{index}.py"
    script.write_text(code)
    done = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"README block {index} failed:\n{code}\n--- stderr ---\n{done.stderr[-4000:]}"


PACKAGES = ("holo_env", "agents", "wrappers", "benchmarks")


def _import_graph() -> dict[str, set[str]]:
    """``{module: the package modules it imports}``, every ``import`` in it counted (a function's too:
    a lazy import is still a dependency)."""
    import ast

    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            modules[name] = path
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                          for a in node.names}
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
        graph[name] = (found & set(modules)) - {name}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str]:
    """One cycle of ``graph`` (``[]``: none), by depth-first search."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str]:
        state[node] = 1
        path.append(node)
        for other in sorted(graph[node]):
            if state.get(other) == 1:
                return path[path.index(other):] + [other]
            if other not in state and (found := visit(other)):
                return found
        state[node] = 2
        path.pop()
        return []

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return []


def test_no_module_of_the_packages_imports_itself_through_others():
    graph = _import_graph()
    assert "agents.training.runs" in graph and "agents.training.sb3_trainer" in graph["agents.training.train_prior"]
    assert _cycle(graph) == [], " -> ".join(_cycle(graph))
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]  # the search finds one


def test_every_relative_link_of_a_tracked_markdown_file_resolves():
    """A moved report or doc leaves no dangling link behind it (links to the web and anchors aside)."""
    broken = []
    for path in _tracked_text_files():
        if path.suffix != ".md":
            continue
        for target in re.findall(r"\]\(([^)\s]+)\)", path.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            if not (path.parent / target.partition("#")[0]).exists():
                broken.append(f"{path.relative_to(ROOT)}: {target}")
    assert broken == []


def _rows(text: str, header: str) -> list[list[str]]:
    """The cells of the markdown table whose header row starts with ``header``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def _row_key(method: str, setup: str) -> tuple[str, str]:
    return re.sub(r"\s*\(DAgger prior\)", "", method.replace("**", "")).strip(), setup.replace("**", "").strip()


def test_the_readme_table_i_is_the_reports_table_i():
    """Every cell of the README's Table I is the figure of ``table1.md`` (default traffic) or
    ``table1_paper_traffic.md`` (the paper's), so the headline never drifts from its reports."""
    readme = _rows((ROOT / "README.md").read_text(), "| method | setup | default traffic")
    reports = {profile: {_row_key(r[0], r[1]): r for r in _rows((ROOT / "benchmarks" / "results" / name).read_text(),
                                                              "| method | setup | models | success")}
               for profile, name in (("default", "table1.md"), ("paper", "table1_paper_traffic.md"))}
    assert len(readme) >= 9
    for row in readme:
        key = _row_key(row[0], row[1])
        default, paper = reports["default"][key], reports["paper"][key]
        assert row[2].replace("**", "") == default[3] and row[3].replace("**", "") == paper[3], key
        assert [cell.split(" / ") for cell in row[4:8]] == [[d, p] for d, p in zip(default[6:10], paper[6:10])], key


def test_every_import_of_a_name_from_the_packages_resolves():
    """A name moved between modules leaves no import of it behind, in a function's body either
    (those run only on the path that needs them: a slow test, a CLI option)."""
    import ast
    import importlib
    import importlib.util

    missing = []
    for path in [*(ROOT / p for p in (*PACKAGES, "studies", "tests"))]:
        for file in path.rglob("*.py"):
            for node in ast.walk(ast.parse(file.read_text())):
                if not (isinstance(node, ast.ImportFrom) and node.module and node.level == 0
                        and node.module.split(".")[0] in (*PACKAGES, "studies")):
                    continue
                module = importlib.import_module(node.module)
                for alias in node.names:
                    if not hasattr(module, alias.name) and \
                            importlib.util.find_spec(f"{node.module}.{alias.name}") is None:
                        missing.append(f"{file.relative_to(ROOT)}: {node.module}.{alias.name}")
    assert missing == []
