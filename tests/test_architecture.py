"""The shape of the code: the import layering (import-linter, as configured in pyproject.toml), sizes.

grimp, import-linter's graph builder, finds a package by walking its folder, and the installed
``zflock`` maps ``agent/``, ``world/`` and ``tools/`` into itself through setuptools'
``package-dir`` — so the checker runs on a copy of the installed layout built from that mapping.
"""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60
LONG_MARK = re.compile(r"#\s*long:", re.I)  # the comment that says why a function is longer


def installed_layout(dest: Path) -> Path:
    """Copy the sources as they are installed: each ``package-dir`` entry to its dotted place."""
    for package, folder in sorted(PYPROJECT["tool"]["setuptools"]["package-dir"].items()):
        target = dest.joinpath(*package.split("."))
        shutil.copytree(ROOT / folder, target, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"), dirs_exist_ok=True)
    shutil.copy(ROOT / "pyproject.toml", dest / "pyproject.toml")
    return dest


def lint_imports(tree: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports") or pytest.skip("import-linter is not installed (pip install -e '.[test]')")
    return subprocess.run(
        [exe, "--no-cache"], cwd=tree, env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"},
        capture_output=True, text=True, timeout=120,
    )


def test_import_contracts_hold(tmp_path: Path) -> None:
    p = lint_imports(installed_layout(tmp_path))
    assert p.returncode == 0, f"import contracts broken:\n{p.stdout[-3000:]}\n{p.stderr[-2000:]}"
    assert "0 broken" in p.stdout and "KEPT" in p.stdout, p.stdout[-2000:]


@pytest.mark.parametrize(
    "module, planted",
    [
        ("agent/node.py", "from zflock.world import physics"),  # a robot reaching into the world
        ("zflock/protocol.py", "import zflock.agent.control"),  # the core reaching up
        ("world/sim.py", "from zflock.tools import launcher"),  # the world reaching into tools
    ],
)
def test_a_planted_forbidden_import_breaks_the_contract(tmp_path: Path, module: str, planted: str) -> None:
    tree = installed_layout(tmp_path)
    package, _, rest = module.partition("/")
    dotted = {"agent": "zflock/agent", "world": "zflock/world", "tools": "zflock/tools", "zflock": "zflock"}[package]
    path = tree / dotted / rest
    path.write_text(path.read_text() + f"\n{planted}  # planted by the test\n")
    p = lint_imports(tree)
    assert p.returncode != 0, f"{planted!r} in {module} went unnoticed:\n{p.stdout[-2000:]}"
    assert "BROKEN" in p.stdout, p.stdout[-2000:]


def test_a_new_top_level_module_must_pick_a_layer(tmp_path: Path) -> None:
    tree = installed_layout(tmp_path)
    (tree / "zflock" / "stray.py").write_text('"""A module no layer names."""\n')
    p = lint_imports(tree)
    assert p.returncode != 0 and "stray" in p.stdout + p.stderr, f"an unlisted module passed:\n{p.stdout[-2000:]}{p.stderr[-1000:]}"


def _sources() -> list[Path]:
    folders = set(PYPROJECT["tool"]["setuptools"]["package-dir"].values())
    return sorted(f for d in folders for f in (ROOT / d).rglob("*.py"))


def test_no_module_over_the_size_limit() -> None:
    big = {str(f.relative_to(ROOT)): n for f in _sources() if (n := len(f.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not big, f"modules over {MAX_MODULE_LINES} lines: {big}"


def test_no_long_function_without_a_comment_saying_why() -> None:
    long: list[str] = []
    for f in _sources():
        lines = f.read_text().splitlines()
        for node in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                size = node.end_lineno - first + 1
                said = any(LONG_MARK.search(line) for line in lines[max(0, first - 3) : first + 2])
                if size > MAX_FUNCTION_LINES and not said:
                    long.append(f"{f.relative_to(ROOT)}:{node.lineno} {node.name} ({size} lines)")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines without a '# long: why' comment: {long}"


def test_the_robot_process_loads_nothing_of_world_or_tools() -> None:
    """Beyond the static contract: what importing the agent node really loads."""
    code = "import sys, zflock.agent.node; print(sorted(m for m in sys.modules if m.startswith(('zflock.world', 'zflock.tools'))))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]", f"the robot process imports {p.stdout.strip()}"
