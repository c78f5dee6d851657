"""The whole suite runs over mutual TLS with the access-control list, as a deployment does.

One throwaway certificate set per pytest process, made before any test module is imported: several modules copy
``os.environ`` into a module-level ``ENV`` at import, and every process a test starts must inherit
``SAAVN_CERTS``; in-process ``BusConfig(...)`` reads the same variable. ``SAAVN_TEST_INSECURE=1`` runs the suite
over plain TCP instead (to compare).
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

_made: list[str] = []

# The router certificate must name every address a test dials: loopback, and the network-namespace tests'
# router addresses (tests/netns.py: 10.231.0.1 for a pair, 10.231.<i>.1 for the hub of a star).
TEST_HOSTS = ("10.231.0.1", *(f"10.231.{i}.1" for i in range(1, 33)))

# Tests whose in-process sessions (or helper processes, tests/bus_peer.py) play several roles at once without
# declaring one: their routers keep mTLS but not the access-control list, until they pass ``role=``.
ROLE_MIXING_MODULES = {"test_bus_router", "test_netns_link"}


def pytest_configure(config: pytest.Config) -> None:
    if os.environ.get("SAAVN_TEST_INSECURE") == "1":
        os.environ.pop("SAAVN_CERTS", None)
        os.environ["SAAVN_INSECURE"] = "1"
        return
    from saavn_common.bus.certs import make_certs
    d = tempfile.mkdtemp(prefix="saavn-test-certs-")
    make_certs(d, hosts=TEST_HOSTS, days=2)
    _made.append(d)
    os.environ["SAAVN_CERTS"] = d
    os.environ.pop("SAAVN_INSECURE", None)


def pytest_unconfigure(config: pytest.Config) -> None:
    for d in _made:
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(autouse=True)
def _acl_off_for_role_mixing_tests(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    module = getattr(request, "module", None)
    if module is not None and module.__name__ in ROLE_MIXING_MODULES:
        monkeypatch.setenv("SAAVN_BUS_ACL", "0")
        env = getattr(module, "ENV", None)
        if isinstance(env, dict):
            monkeypatch.setitem(env, "SAAVN_BUS_ACL", "0")
