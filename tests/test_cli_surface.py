"""The command line as a user meets it: cheap to start, every tool a subcommand, one
way to fail."""

import json
import subprocess
import sys

import pytest

import ionspark
import ionspark.cli

NUMERICS = ("numpy", "scipy", "numba", "cantools", "can", "matplotlib", "asammdf", "textual",
            "rich")


def _imported_by(code: str) -> set[str]:
    probe = f"import sys\n{code}\nprint(__import__('json').dumps(sorted(sys.modules)))"
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return set(json.loads(r.stdout.splitlines()[-1]))


def test_help_imports_no_numerics():
    """`ionspark --help` and building every subcommand's parser stay cheap: the
    libraries are imported only when a command runs."""
    mods = _imported_by("import contextlib, io\n"
                        "from ionspark.cli import main\n"
                        "with contextlib.redirect_stdout(io.StringIO()), "
                        "contextlib.suppress(SystemExit): main(['--help'])")
    heavy = sorted(m for m in mods if m.split(".")[0] in NUMERICS)
    assert not heavy, heavy
    nodes = sorted(m for m in mods if m.split(".")[0] in ("dbc", "ecu", "pc_host"))
    assert not nodes, nodes


def test_help_lists_every_group_and_version_prints(capsys):
    with pytest.raises(SystemExit) as exc:
        ionspark.cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"ionspark {ionspark.__version__}"
    parser = ionspark.cli.build_parser()
    commands = set(parser._subparsers._group_actions[0].choices)
    assert {"cycle", "sweep", "mbt", "heat-release", "identify", "estimate",
            "evaluate-estimator", "study", "run", "plant", "ecu", "host", "testcell",
            "record", "replay", "busload", "monitor", "slcan-pty"} == commands


def test_every_former_python_m_tool_is_a_study_kind():
    """No hidden `python -m` entry points: what they did is `ionspark study KIND`."""
    parser = ionspark.cli.build_parser()
    study = parser._subparsers._group_actions[0].choices["study"]
    kinds = set(study._subparsers._group_actions[0].choices)
    assert {"efficiency", "descriptors", "range", "base-map", "reference-map",
            "trim-calibration", "heat-release", "identification"} <= kinds
    import pathlib

    root = pathlib.Path(ionspark.__file__).resolve().parents[1]
    mains = [str(p.relative_to(root)) for pkg in ("dbc", "plant", "ecu", "pc_host", "ionspark")
             for p in (root / pkg).rglob("*.py")
             if 'if __name__ == "__main__"' in p.read_text() and p.name != "__main__.py"]
    assert mains == []


def test_a_library_error_is_one_line_and_exit_2(capsys, tmp_path):
    """The library raises ValueError (here the scenario loader's own ScenarioError);
    only the command line turns it into `ionspark run: error: ...` and exit 2."""
    bad = tmp_path / "bad.toml"
    bad.write_text("cycles = -3\n")
    assert ionspark.cli.main(["run", "--scenario", str(bad), "--quiet", "--no-plots",
                              "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ionspark run: error: ") and err.count("\n") == 1, err


def test_the_libraries_do_not_raise_the_cli_error():
    """UsageError lives in the command line; no library module names it."""
    import pathlib

    root = pathlib.Path(ionspark.__file__).resolve().parents[1]
    offenders = [str(p.relative_to(root)) for pkg in ("dbc", "plant", "ecu", "pc_host",
                                                      "ionspark")
                 for p in (root / pkg).rglob("*.py")
                 if "UsageError" in p.read_text() and "/cli/" not in str(p)]
    assert offenders == []
