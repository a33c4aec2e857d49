"""Shared fixtures: a Zenoh router subprocess on a free loopback port."""

from __future__ import annotations

import pytest

from tests.support import Proc, free_tcp_port, mannequin


@pytest.fixture
def router(tmp_path):
    """Start ``mannequin router`` on a free port; yields its endpoint, e.g. ``tcp/127.0.0.1:40123``."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = Proc(mannequin("router", "--listen", endpoint), "router", tmp_path)
    proc.wait_for(r"mannequin router: ready", 20)
    yield endpoint
    assert proc.stop() == 0, proc.output
