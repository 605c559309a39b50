"""The viewer's viser server: where it may listen (`check_host`), starting it (`start_server`:
an error, never viser's wait without end, on an address it cannot bind) and where its camera
starts (`frame_camera`)."""

from __future__ import annotations

import math
import socket
import threading

import numpy as np

from ikml.robot import Robot

__all__ = ["check_host", "frame_camera", "start_server"]

_SERVER_START_S = 30.0  # viser binds in well under a second; past this it never will


def check_host(host) -> None:
    """ValueError unless ``host`` (a name or an address) resolves, and every address it
    resolves to can be bound here: viser retries a bad address on 1000 ports and then waits
    forever."""
    if not isinstance(host, str) or not host:
        raise ValueError(f"view.host must be a host name or address, got {host!r}")
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (OSError, UnicodeError) as exc:  # "not..a..host" fails in the idna codec
        raise ValueError(f"view.host {host!r} does not resolve: {exc}") from None
    for family, kind, proto, _, addr in dict.fromkeys(infos):
        with socket.socket(family, kind, proto) as sock:
            try:
                sock.bind((addr[0], 0, *addr[2:]))
            except OSError as exc:
                raise ValueError(
                    f"view.host {host!r} ({addr[0]}) is not an address of this machine: "
                    f"{exc.strerror or exc}"
                ) from None


def start_server(viser, host: str, port: int):
    """A started viser server on ``host``:``port`` (0: a free port); ValueError instead of
    viser's wait without end when its server thread dies before it binds (it does on an
    address it cannot bind)."""
    check_host(host)
    box: dict = {}

    def start() -> None:
        try:
            box["server"] = viser.ViserServer(host=host, port=port, label="ikml", verbose=False)
        except BaseException as exc:  # handed to the caller below
            box["error"] = exc

    starter = threading.Thread(target=start, name="ikml-view-start", daemon=True)
    starter.start()
    starter.join(_SERVER_START_S)
    if "error" in box:
        raise box["error"]
    if "server" not in box:
        raise ValueError(
            f"the viewer's server did not start on {host}:{port} within {_SERVER_START_S:.0f} s"
        )
    return box["server"]


def frame_camera(server, robot: Robot) -> None:
    """Point the server's initial camera at the workspace from the front-right, the look-at
    point moved right of the arm so that the arm sits left of the GUI panel."""
    reach = robot.reach_m
    forward = np.array([-1.25, 1.0, -0.45])
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    centre = robot.shoulder_m.numpy() - np.array([0.0, 0.0, 0.15 * reach]) + 0.3 * reach * right
    server.initial_camera.position = tuple(centre - 2.5 * reach * forward)
    server.initial_camera.look_at = tuple(centre)
    server.initial_camera.up = (0.0, 0.0, 1.0)
    server.initial_camera.fov = math.radians(45.0)
