"""Commands in a network namespace that has nothing but loopback: test traffic that
never leaves the machine.

python-can's ``udp_multicast`` interface sends UDP datagrams to a multicast group.
On the host's own network those would go out on the LAN; in a namespace made with
``unshare -n`` (as root) there is only ``lo``, so :data:`SETUP` brings it up with
multicast on and routes 224.0.0.0/4 to it, and refuses to go on (exit
:data:`NOT_ISOLATED`) if the namespace has any other interface. A test that sends
IP traffic runs its command through :func:`run_isolated`; where the namespace
cannot be made (not Linux, not root, no ``unshare`` or ``ip``), :func:`need_netns`
skips it and says why.
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sys

import pytest

#: The exit status of :data:`SETUP` when the namespace has an interface besides lo.
NOT_ISOLATED = 97

#: Run in the new namespace before the command (``"$@"``): loopback up, multicast on it,
#: every multicast group routed to it, and nothing else there.
SETUP = (
    "set -e; "
    "ip link set lo up; ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo; "
    f'[ "$(ip -o link show | wc -l)" -eq 1 ] || {{ echo "netns: not loopback-only:" >&2; '
    f"ip -o link show >&2; exit {NOT_ISOLATED}; }}; "
    'exec "$@"'
)


def isolated_argv(argv: list[str]) -> list[str]:
    """``argv`` as a command that runs it in a new loopback-only network namespace."""
    return [shutil.which("unshare") or "unshare", "-n", "sh", "-c", SETUP, "netns", *argv]


@functools.cache
def netns_problem() -> str | None:
    """Why a loopback-only network namespace cannot be made here (None: it can)."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces are Linux's ({sys.platform} has none)"
    for tool, package in (("unshare", "util-linux"), ("ip", "iproute2")):
        if shutil.which(tool) is None:
            return f"no `{tool}` on PATH (apt-get install {package})"
    if os.geteuid() != 0:
        return ("`unshare -n` needs root (CAP_SYS_ADMIN) and `ip route add` CAP_NET_ADMIN; "
                "run the test as root")
    try:
        r = subprocess.run(isolated_argv(["true"]), capture_output=True, text=True,
                           timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"`unshare -n` failed: {exc}"
    if r.returncode != 0:
        said = " ".join((r.stderr or r.stdout).split())[:300]
        return (f"`unshare -n` + `ip` could not make a loopback-only namespace (exit "
                f"{r.returncode}: {said or 'nothing said'}); a container needs "
                "CAP_SYS_ADMIN and CAP_NET_ADMIN for it")
    return None


def need_netns() -> None:
    """Skip the calling test, saying why, where the namespace cannot be made."""
    problem = netns_problem()
    if problem is not None:
        pytest.skip(f"no loopback-only network namespace: {problem}")


def run_isolated(argv: list[str], timeout: float, **kwargs) -> subprocess.CompletedProcess:
    """``argv`` in a fresh loopback-only namespace (skips the test where none can be
    made); its output captured as text. A namespace that is not loopback-only fails
    the test: nothing is sent from it."""
    need_netns()
    r = subprocess.run(isolated_argv(argv), capture_output=True, text=True, timeout=timeout,
                       **kwargs)
    assert "netns: not loopback-only" not in r.stderr, f"the namespace was not: {r.stderr}"
    return r
