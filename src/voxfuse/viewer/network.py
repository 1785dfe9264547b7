"""Where the viewer may listen: loopback unless asked otherwise, and never on a port already taken.

viser itself would quietly move to the next free port when the one asked for is taken; the viewer
checks first so the user is told which port is in use instead.
"""

from __future__ import annotations

import errno
import ipaddress
import socket

from ..errors import VoxfuseError

LOCAL_HOST = "127.0.0.1"


def is_loopback(host: str) -> bool:
    """True when every address ``host`` resolves to is a loopback address (127.0.0.0/8, ::1).

    Examples: ``"127.0.0.1"`` and ``"localhost"`` are; ``"0.0.0.0"`` (every interface) is not.
    A name that does not resolve is not.
    """
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror:
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


def check_host(host: str, allow_remote: bool) -> None:
    """Refuse a non-loopback ``host`` unless ``allow_remote`` (``voxfuse view --host`` given)."""
    if not allow_remote and not is_loopback(host):
        raise VoxfuseError(
            f"refusing to serve the viewer on {host}: it is not a local address; "
            "pass --host explicitly to make the viewer reachable from other machines"
        )


def check_port_free(host: str, port: int) -> None:
    """Raise when ``host:port`` cannot be bound because something already listens there.

    Binds a throw-away socket with ``SO_REUSEADDR`` (as the server will), so connections lingering
    in TIME_WAIT from an earlier viewer do not count as 'in use'. Port 0 (any free port) always
    passes.
    """
    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise VoxfuseError(f"port {port} on {host} is already in use (choose another with --port)") from None
            raise VoxfuseError(f"cannot listen on {host}:{port} ({exc.strerror or exc})") from None
