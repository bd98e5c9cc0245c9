"""The launcher's supervision options (--keep-going, --restart): what it refuses.

What they do to a run is in tests/test_node_death_vcan.py (nodes as processes on vcan0).
"""

import pytest


@pytest.mark.parametrize("argv, message", [
    (["--restart", "plant"], "a new plant would be a new experiment"),
    (["--restart", "host,oops"], "oops"),
])
def test_restart_names_only_nodes_that_can_be_restarted(argv, message, capsys, tmp_path):
    import ionspark.cli

    with pytest.raises(SystemExit) as e:
        ionspark.cli.main(["run", "--cycles", "2", "--out", str(tmp_path), *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_supervision_needs_the_nodes_as_processes(capsys, tmp_path):
    import ionspark.cli

    assert ionspark.cli.main(["run", "--cycles", "2", "--quiet", "--out", str(tmp_path),
                          "--keep-going"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "supervise node processes" in err[0]
