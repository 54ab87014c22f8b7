"""Fixtures: a real safeauto-db server started from the built binary (``SAFEAUTO_DB_BIN``) on a
free loopback port over a temporary data directory."""

import os
import subprocess
import tempfile

import pytest

from safeauto import Client


def _binary() -> str:
    path = os.environ.get("SAFEAUTO_DB_BIN")
    if not path or not os.path.exists(path):
        pytest.fail(f"SAFEAUTO_DB_BIN={path!r} is not a built safeauto-db binary (see run-tests.sh)")
    return path


@pytest.fixture(scope="session")
def server_url():
    """The base URL of a server that lives for the whole test session."""
    with tempfile.TemporaryDirectory() as data:
        # Port 0: the server picks a free port and prints "listening on http://127.0.0.1:PORT".
        proc = subprocess.Popen(
            [_binary(), "serve", "--addr", "127.0.0.1:0", "--data", data],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        try:
            line = proc.stdout.readline()
            if not line.startswith("listening on "):
                pytest.fail(f"server did not start: {line!r}")
            yield line.split("listening on ", 1)[1].strip()
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture()
def client(server_url):
    with Client(server_url) as c:
        yield c


_names = iter(range(1_000_000))


@pytest.fixture()
def collection(client):
    """A fresh bddx collection per test."""
    name = f"t{next(_names)}"
    client.create_collection(name, schema="bddx")
    return name
