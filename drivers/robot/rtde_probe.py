"""Is a UR controller answering RTDE? A connect and a first reply, each within a deadline.

ur_rtde's constructors connect and read without any timeout, and they hold the GIL while they
wait: against a host that accepts the connection and stays silent they block forever, and no
Python thread (a watchdog, a Ctrl-C handler) runs meanwhile. So before any ur_rtde object is
built, this probe does the same first exchange in plain Python sockets, which release the GIL
and take a timeout: connect to port 30004, send RTDE's "request protocol version 2" (`V`), and
require the controller's `V` reply accepting it. Only a controller that passes is handed to ur_rtde.

The two ways of failing are told apart, because the operator's next step differs:
`DeviceTimeout` (not answering: a host that is off, unplugged, filtered, or hung) and a plain
`DeviceError` (absent: the host answered that nothing listens on the port, or the name does
not resolve).
"""

from __future__ import annotations

import socket
import struct
import time

from drivers.interfaces import DeviceError, DeviceTimeout

RTDE_PORT = 30004
RTDE_PROTOCOL_VERSION = 2
_REQUEST_PROTOCOL_VERSION = ord("V")
_TEXT_MESSAGE = ord("M")
_HEADER = struct.Struct(">HB")
_MAX_PACKAGES = 16  # text messages the controller may send before its reply


def _recv_exact(sock: socket.socket, n: int, deadline: float, what: str) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(what)
        sock.settimeout(remaining)
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionResetError(f"the controller closed the connection before {what}")
        buf += chunk
    return bytes(buf)


def probe_rtde(host: str, timeout_s: float, port: int = RTDE_PORT) -> None:
    """Return once `host:port` speaks RTDE v2; raise within about `timeout_s` otherwise."""
    where = f"UR controller at {host}:{port}"
    deadline = time.monotonic() + timeout_s
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except TimeoutError as exc:
        raise DeviceTimeout(f"{where}: not answering: no TCP connection within {timeout_s:g} s "
                            "(controller off, cable unplugged, or a wrong address)") from exc
    except ConnectionRefusedError as exc:
        raise DeviceError(f"{where}: absent: the connection was refused, nothing listens on the RTDE port "
                          "(controller still booting, or a host that is not a UR controller)") from exc
    except OSError as exc:
        raise DeviceError(f"{where}: absent: {exc}") from exc
    with sock:
        try:
            sock.sendall(_HEADER.pack(_HEADER.size + 2, _REQUEST_PROTOCOL_VERSION)
                         + struct.pack(">H", RTDE_PROTOCOL_VERSION))
            for _ in range(_MAX_PACKAGES):
                size, kind = _HEADER.unpack(_recv_exact(sock, _HEADER.size, deadline, "its RTDE reply"))
                if size < _HEADER.size:
                    raise DeviceError(f"{where}: not a UR controller: malformed RTDE header (size {size})")
                body = _recv_exact(sock, size - _HEADER.size, deadline, "its RTDE reply")
                if kind == _TEXT_MESSAGE:
                    continue
                if kind != _REQUEST_PROTOCOL_VERSION or len(body) < 1:
                    raise DeviceError(f"{where}: not a UR controller: RTDE reply of type {kind} to the version "
                                      "request")
                if body[0] != 1:
                    raise DeviceError(f"{where}: the controller refuses RTDE protocol version "
                                      f"{RTDE_PROTOCOL_VERSION} (software older than CB3 3.5?)")
                return
            raise DeviceError(f"{where}: no reply to the RTDE version request among {_MAX_PACKAGES} packages")
        except TimeoutError as exc:
            raise DeviceTimeout(f"{where}: not answering: the RTDE port accepted the connection but sent no "
                                f"reply within {timeout_s:g} s (controller hung or still booting; restart it)"
                                ) from exc
        except OSError as exc:
            raise DeviceTimeout(f"{where}: not answering: {exc}") from exc
