"""The layering rule of pyproject.toml's import-linter contracts: kept by the tree, and
a violation of it caught (so the CI check is not a check that cannot fail)."""

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dbc", "plant", "ecu", "pc_host", "ionspark")
LINT = shutil.which("lint-imports")

pytestmark = pytest.mark.skipif(LINT is None, reason="import-linter is not installed "
                                                     "(pip install -e '.[test]')")


def _contracts() -> dict:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    return {c["id"]: c for c in config["contracts"]}


def _lint(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([LINT, str(root / "pyproject.toml"), "--no-cache"],
                          cwd=root, capture_output=True, text=True, check=False,
                          env={"PYTHONPATH": str(root), "PATH": str(Path(sys.executable).parent),
                               "HOME": str(root)})


def test_the_tree_keeps_the_contracts():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


def test_the_system_layer_names_every_system_module():
    """A new module of the ionspark package is in a layer, or the rule does not see it."""
    layers = _contracts()["layers"]["layers"]
    named = {m.strip() for layer in layers for m in layer.replace("|", ":").split(":")}
    modules = {f"ionspark.{p.stem if p.is_file() else p.name}"
               for p in (ROOT / "ionspark").iterdir()
               if (p.suffix == ".py" or (p / "__init__.py").exists())
               and p.name not in ("__init__.py", "__main__.py")}
    assert modules <= named, sorted(modules - named)
    assert layers[-2:] == ["plant | ecu | pc_host", "dbc"]


@pytest.mark.parametrize(("module", "line", "broken"), [
    ("pc_host/window.py", "import plant.params", "never import one another BROKEN"),
    ("ecu/logic.py", "import ionspark.scenario", "pc_host > dbc BROKEN"),
    ("ionspark/lab/options.py", "import ionspark.cli.args", "pc_host > dbc BROKEN"),
    ("dbc/faults.py", "import pc_host.window", "pc_host > dbc BROKEN"),
])
def test_a_violation_breaks_a_contract(tmp_path, module, line, broken):
    """A copy of the tree with one forbidden import: lint-imports fails and says which."""
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg,
                        ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{line}  # deliberate violation\n")
    r = _lint(tmp_path)
    assert r.returncode != 0, r.stdout
    said = " ".join(r.stdout.split())
    assert f"{broken}" in said and "BROKEN" in said, r.stdout
    importer = module.removesuffix(".py").replace("/", ".")
    assert f"{importer} -> {line.split()[1]}" in said, r.stdout
