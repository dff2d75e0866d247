"""A free local TCP port for the multi-process tests (a fixed port collides with
whatever else runs on the host)."""

from __future__ import annotations

import socket


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
