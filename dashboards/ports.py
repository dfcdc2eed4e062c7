"""The dashboard's port: range-checked and test-bound before anything starts, and never replaced unasked.

viser, asked for a port that is taken, quietly serves on the next free one, and a port it cannot
bind at all (out of range) kills its server thread while the caller waits for it forever. So the
dashboard checks the range, binds the port once itself exactly as the server will (every
address of the host, ``SO_REUSEADDR`` as asyncio sets it) and lets it go, and after starting
compares the port served with the one asked for (:func:`check_served`).
"""

from __future__ import annotations

import errno
import socket

from eva_lab.validate import is_int

MAX_PORT = 65535


def check_port(port: object) -> int:
    """``port`` if it is a TCP port number, 0..65535 (0 asks the system for a free one)."""
    if not (is_int(port) and 0 <= port <= MAX_PORT):
        raise ValueError(f"--port must be an integer in 0..{MAX_PORT} (0 picks a free port), got {port!r}")
    return int(port)


def _in_use(port: int, host: str) -> str:
    """The message for a port that another program serves on."""
    return (
        f"--port {port} is already in use on {host}; stop what serves on it, or pick another --port "
        "(0 picks a free one)"
    )


def _addresses(host: str, port: int) -> list[tuple]:
    """``(family, type, proto, address)`` of every address the server binds for ``host``."""
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (OSError, UnicodeError) as err:
        raise ValueError(f"--host {host!r} is not an address this machine can bind ({err})") from None
    return list(dict.fromkeys((family, kind, proto, address) for family, kind, proto, _, address in infos))


def ensure_bindable(host: str, port: int) -> int:
    """Bind ``host``:``port`` as the server will and release it; ``ValueError`` if it is taken or cannot be bound."""
    port = check_port(port)
    for family, kind, proto, address in _addresses(host, port):
        with socket.socket(family, kind, proto) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            try:
                sock.bind(address)
            except OSError as err:
                if err.errno == errno.EADDRINUSE:
                    raise ValueError(_in_use(port, host)) from None
                raise ValueError(f"cannot bind --host {host} --port {port}: {err.strerror or err}") from None
    return port


def check_served(asked: int, served: int, host: str) -> None:
    """``ValueError`` when the server serves on another port than the one asked for (0: any port)."""
    if asked and served != asked:
        raise ValueError(f"{_in_use(asked, host)} (taken while the dashboard started; viser would serve on {served})")
