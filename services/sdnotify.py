"""systemd service notification (sd_notify) with the standard library only.

A ``Type=notify`` unit gets ``$NOTIFY_SOCKET``: an AF_UNIX datagram socket path, or an abstract
socket when it starts with '@'. We send newline-separated ``KEY=VALUE`` assignments: READY=1
once connected, STATUS=<one line> on changes, WATCHDOG=1 at least every half ``WatchdogSec``
(``$WATCHDOG_USEC``), STOPPING=1 on the way out. Outside systemd every call is a no-op.
"""
from __future__ import annotations

import os
import socket


def notify(ready: bool = False, status: str | None = None, watchdog: bool = False,
           stopping: bool = False) -> bool:
    """Send the given notifications to ``$NOTIFY_SOCKET``; True when a datagram was sent.

    False (and nothing raised) when the variable is unset, nothing was asked, or the socket
    cannot be reached: a service must never fail because systemd is not listening.
    """
    address = os.environ.get("NOTIFY_SOCKET")
    lines = []
    if ready:
        lines.append("READY=1")
    if stopping:
        lines.append("STOPPING=1")
    if status is not None:
        lines.append("STATUS=" + " ".join(str(status).split()))
    if watchdog:
        lines.append("WATCHDOG=1")
    if not address or not lines:
        return False
    if address[0] == "@":
        address = "\0" + address[1:]
    elif address[0] != "/":
        return False   # systemd also allows vsock: addresses; we do not use them
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(address)
            sock.sendall("\n".join(lines).encode())
    except OSError:
        return False
    return True


def watchdog_interval() -> float | None:
    """``WatchdogSec`` in seconds from ``$WATCHDOG_USEC`` (None when no watchdog is asked for
    this process: unset, invalid, or ``$WATCHDOG_PID`` names another process). Send
    ``notify(watchdog=True)`` at least every half of it."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if pid is not None and pid.strip() != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except (TypeError, ValueError):
        return None
    return value / 1e6 if value > 0 else None
