"""docker/ cannot be built here (no engine), so check what can be checked without it."""

import re
from pathlib import Path

import yaml

import ionspark.cli

ROOT = Path(__file__).resolve().parents[1]


def test_dockerfile_copies_what_exists_and_installs_the_package():
    text = (ROOT / "docker" / "Dockerfile").read_text()
    for line in re.findall(r"^COPY (.+)$", text, flags=re.M):
        *sources, _dest = line.split()
        for src in sources:
            assert (ROOT / src).exists(), src
    assert "pip install" in text and 'ENTRYPOINT ["ionspark"]' in text
    # every package the distribution installs is in the image
    pyproject = (ROOT / "pyproject.toml").read_text()
    packages = re.search(r"include = \[(.*?)\]", pyproject).group(1)
    copied = {line.split()[0] for line in re.findall(r"^COPY (.+)$", text, flags=re.M)}
    for pattern in re.findall(r'"(\w+)\*"', packages):
        assert pattern in copied, f"the Dockerfile does not copy the {pattern} package"


def test_compose_runs_the_five_nodes_on_the_host_network_with_valid_commands():
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"plant", "ecu", "host", "testcell", "recorder"}
    parser = ionspark.cli.build_parser()
    for name, svc in services.items():
        assert svc["network_mode"] == "host" and "NET_ADMIN" in svc["cap_add"], name
        argv = [re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", a) for a in svc["command"]]
        args = parser.parse_args(argv)  # exits (fails the test) on a bad option
        assert args.interface == "config"
