"""openpi's policy-serving protocol over a websocket: the client and a server, written here.

Why not `openpi-client` itself: openpi-client 0.1.2 (PyPI) pins numpy < 2 and imports
`typing_extensions` without declaring it, so it cannot share an environment with our numpy 2;
the registry's `openpi-server` 0.1.0 is openpi's `serving/websocket_policy_server.py`
repackaged and depends on that client. Both are written here against the protocol as those
packages implement it (read in openpi-client 0.1.2 `websocket_client_policy.py`,
`msgpack_numpy.py` and openpi-server 0.1.0 `websocket_policy_server.py`):

* the transport is one websocket per client, no compression, no message size limit;
* on connecting, the server sends its metadata (a dict) as the first message;
* then every client message is one observation dict and every server answer one action dict
  (with "actions", (H, 8) for DROID); the server adds `server_timing` = {"infer_ms": ...,
  "prev_total_ms": ...} (the latter from the second answer on);
* messages are msgpack; a numpy array travels as the map {b"__ndarray__": True, b"data": raw
  bytes, b"dtype": dtype.str, b"shape": shape}, a numpy scalar as {b"__npgeneric__": True,
  b"data": item, b"dtype": dtype.str}; object, void and complex dtypes are refused (openpi
  adapted msgpack-numpy without its pickle fallback);
* a server whose policy raises sends the traceback as a text message and closes the connection
  with code 1011 (internal error); a text answer is an error to the client;
* `GET /healthz` answers 200 "OK".
"""

from __future__ import annotations

import http
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from typing import Any

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.frames import CloseCode
from websockets.http11 import Request, Response
from websockets.sync.client import ClientConnection, connect
from websockets.sync.server import Server, ServerConnection, serve

from datafarm.errors import InputError, PolicyError

Infer = Callable[[dict[str, Any]], Mapping[str, Any]]  # observation -> action dict


def _encode(obj: Any) -> Any:
    """msgpack `default` hook: numpy arrays and scalars as openpi's tagged maps."""
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in "VOc":
        raise InputError(f"cannot send a numpy value of dtype {obj.dtype} (openpi's protocol refuses it)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode(obj: dict[Any, Any]) -> Any:
    """msgpack `object_hook`: openpi's tagged maps back to numpy arrays and scalars."""
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=tuple(obj[b"shape"]))
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def pack(value: Any) -> bytes:
    """One message: msgpack with numpy values tagged as openpi-client does."""
    return bytes(msgpack.packb(value, default=_encode))


def unpack(data: bytes) -> Any:
    """The value of one message (numpy arrays come back read-only, as openpi-client's do)."""
    return msgpack.unpackb(data, object_hook=_decode)


class WebsocketPolicy:
    """The client side: `WebsocketPolicy("ws://host:port").infer(obs)` (openpi-client's
    `WebsocketClientPolicy`). Connecting waits up to `connect_timeout` s for the metadata."""

    def __init__(self, uri: str, connect_timeout: float = 30.0) -> None:
        self.uri = uri if uri.startswith(("ws://", "wss://")) else f"ws://{uri}"
        self._stack = ExitStack()  # closes the connection (websockets wants connect() entered)
        try:
            self._ws: ClientConnection = self._stack.enter_context(
                connect(self.uri, compression=None, max_size=None, open_timeout=connect_timeout)
            )
            self.metadata = unpack(self._recv(connect_timeout))
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
            raise PolicyError(f"{self.uri}: cannot connect to the policy server ({exc})") from None

    def _recv(self, timeout: float | None) -> bytes:
        try:
            message = self._ws.recv(timeout)
        except ConnectionClosed as exc:
            raise PolicyError(f"{self.uri}: the policy server closed the connection ({exc})") from None
        except TimeoutError:
            raise PolicyError(f"{self.uri}: no answer from the policy server in {timeout} s") from None
        if isinstance(message, str):
            last = message.strip().splitlines()[-1] if message.strip() else "no message"
            raise PolicyError(f"{self.uri}: the policy server failed: {last}")
        return message

    def infer(self, obs: Mapping[str, Any], timeout: float | None = 600.0) -> dict[str, Any]:
        """One round trip: the observation out, the server's action dict back."""
        try:
            self._ws.send(pack(dict(obs)))
        except ConnectionClosed as exc:
            raise PolicyError(f"{self.uri}: the policy server closed the connection ({exc})") from None
        answer = unpack(self._recv(timeout))
        if not isinstance(answer, dict):
            raise PolicyError(f"{self.uri}: the server's answer is a {type(answer).__name__}, not a dict")
        return answer

    def close(self) -> None:
        self._stack.close()


def _health(connection: ServerConnection, request: Request) -> Response | None:
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


def _handler(infer: Infer, metadata: Mapping[str, Any]) -> Callable[[ServerConnection], None]:
    lock = threading.Lock()  # one inference at a time, as openpi's asyncio server runs them

    def handle(ws: ServerConnection) -> None:
        ws.send(pack(dict(metadata)))
        prev_total: float | None = None
        while True:
            try:
                start = time.monotonic()
                obs = unpack(ws.recv())  # type: ignore[arg-type]
                with lock:
                    t0 = time.monotonic()
                    action = dict(infer(obs))
                    infer_ms = 1000.0 * (time.monotonic() - t0)
                action["server_timing"] = {"infer_ms": infer_ms}
                if prev_total is not None:
                    action["server_timing"]["prev_total_ms"] = 1000.0 * prev_total
                ws.send(pack(action))
                prev_total = time.monotonic() - start
            except ConnectionClosed:
                return
            except Exception:
                ws.send(traceback.format_exc())
                ws.close(
                    CloseCode.INTERNAL_ERROR, "Internal server error. Traceback included in previous frame."
                )
                return

    return handle


def policy_server(
    infer: Infer, host: str = "0.0.0.0", port: int = 8000, metadata: Mapping[str, Any] | None = None
) -> Server:
    """A websocket server speaking openpi's protocol for `infer` (port 0: any free port, see
    `server.socket.getsockname()`); run it with `serve_forever()`, stop it with `shutdown()`."""
    return serve(
        _handler(infer, metadata or {}), host, port, compression=None, max_size=None, process_request=_health
    )
