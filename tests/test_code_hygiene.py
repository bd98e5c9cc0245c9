"""What keeps the tree readable: one meaning per public name, and docstring references
that point at something."""

import ast
import importlib
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dbc", "plant", "ecu", "pc_host", "ionspark")
#: Names that are an interface every module of a kind has (the command line's groups).
CONVENTIONS = {"add_subparser", "add_kind"}


def _modules():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            yield name.removesuffix(".__init__"), path


def test_no_public_name_is_defined_twice():
    """Two public functions or classes of one name in two modules (zero_phase_lp,
    calibrate_map, Cycle, register ...) make a reader guess which one a call means."""
    where: dict[str, list[str]] = {}
    for module, path in _modules():
        for node in ast.parse(path.read_text()).body:
            if (isinstance(node, (ast.FunctionDef, ast.ClassDef))
                    and not node.name.startswith("_") and node.name not in CONVENTIONS):
                where.setdefault(node.name, []).append(module)
    twice = {name: mods for name, mods in where.items() if len(mods) > 1}
    assert twice == {}


def test_no_public_constant_is_defined_twice():
    """One place for each fact: a module-level constant (an UPPER_CASE name) is assigned
    in one module and imported by the others (MFB_LEVELS was written twice, two
    PA_PER_UNIT tables meant different things)."""
    where: dict[str, list[str]] = {}
    for module, path in _modules():
        for node in ast.parse(path.read_text()).body:
            targets = (node.targets if isinstance(node, ast.Assign)
                       else [node.target] if isinstance(node, ast.AnnAssign) else [])
            for target in targets:
                if (isinstance(target, ast.Name) and target.id.isupper()
                        and not target.id.startswith("_")):
                    where.setdefault(target.id, []).append(module)
    twice = {name: mods for name, mods in where.items() if len(mods) > 1}
    assert twice == {}


def test_no_module_imports_another_ones_private_names():
    """``from x import _y`` reaches into another module's insides (trim_calibration did,
    into the efficiency study): a name used across modules is public."""
    reached = []
    for module, path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                reached += [f"{module}: from {node.module} import {a.name}"
                            for a in node.names
                            if a.name.startswith("_") and not a.name.startswith("__")]
    assert reached == []


def _resolves(module: str, ref: str) -> bool:
    parts = ref.split(".")
    here = importlib.import_module(module)
    if hasattr(here, parts[0]):  # a name of this module (or one it imports)
        obj = here
        try:
            for part in parts:
                obj = getattr(obj, part)
        except AttributeError:
            return False
        return True
    for k in range(len(parts), 0, -1):  # the longest importable prefix, then attributes
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        try:
            for part in parts[k:]:
                obj = getattr(obj, part)
        except AttributeError:
            return False
        return True
    return False


def test_docstring_references_resolve():
    """``:func:`x```, ``:class:`x``` ... in a docstring name something that exists (a
    renamed or moved function leaves none behind, as ``run_node`` once did)."""
    broken = []
    for module, path in _modules():
        if module.endswith("__main__"):
            continue
        # a bare :meth: or an :attr: is the enclosing class's (or an instance's):
        # those are not checked
        for m in re.finditer(r":(func|mod|class|data|meth|exc):`~?([\w.]+)`",
                             path.read_text()):
            kind, ref = m.groups()
            if kind == "meth" and "." not in ref:
                continue
            if not _resolves(module, ref):
                broken.append(f"{path.relative_to(ROOT)}: {ref}")
    assert broken == []


def test_every_public_function_has_a_caller():
    """A public function or class no code, test, benchmark or page names is dead
    (corrected_pressure, model_from, has_fresh_correction, start_fuzzer were):
    decorated ones are registered, so used."""
    import subprocess

    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                            cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    from collections import Counter

    words = Counter(w for f in listed
                    if f.endswith((".py", ".md", ".toml", ".yaml")) and (ROOT / f).is_file()
                    for w in re.findall(r"\w+", (ROOT / f).read_text(errors="replace")))
    dead = []
    for module, path in _modules():
        for node in ast.parse(path.read_text()).body:
            if (isinstance(node, (ast.FunctionDef, ast.ClassDef))
                    and not node.name.startswith("_") and not node.decorator_list
                    and words[node.name] <= 1):  # its own definition only
                dead.append(f"{module}.{node.name}")
    assert dead == []
