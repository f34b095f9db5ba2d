"""openpi's serving protocol as written in datafarm.evaluate.wire: the msgpack-numpy wire format,
the metadata handshake, infer round trips and errors, over a real socket; the image preprocessing
and Wilson's interval against values worked out by hand."""

from __future__ import annotations

import http.client
import socket
import threading
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
from PIL import Image

from datafarm.errors import InputError, PolicyError
from datafarm.evaluate.images import resize_with_pad
from datafarm.evaluate.stats import wilson_interval
from datafarm.evaluate.wire import WebsocketPolicy, pack, policy_server, unpack


def test_arrays_travel_as_openpis_tagged_maps() -> None:
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    raw = msgpack.unpackb(pack({"a": a, "s": np.int64(7), "t": "x"}))  # no hook: the wire as it is
    assert raw["a"] == {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    assert raw["s"] == {b"__npgeneric__": True, b"data": 7, b"dtype": "<i8"}
    back = unpack(pack({"a": a, "img": np.zeros((4, 5, 3), np.uint8), "s": np.float32(0.5), "n": [1, "b"]}))
    np.testing.assert_array_equal(back["a"], a)
    assert back["a"].dtype == np.float32 and back["img"].shape == (4, 5, 3) and back["img"].dtype == np.uint8
    assert back["s"] == 0.5 and isinstance(back["s"], np.float32) and back["n"] == [1, "b"]
    with pytest.raises(InputError, match="dtype object"):
        pack({"bad": np.array([None, 1], dtype=object)})


@pytest.fixture
def server() -> Iterator[int]:
    def infer(obs: dict) -> dict:
        if "boom" in obs:
            raise RuntimeError("policy exploded")
        return {"actions": np.full((10, 8), float(obs["x"]))}

    srv = policy_server(infer, "127.0.0.1", 0, {"name": "const", "action_horizon": 10})
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield srv.socket.getsockname()[1]
    srv.shutdown()
    thread.join(5)


def test_handshake_round_trips_and_errors_over_a_socket(server: int) -> None:
    client = WebsocketPolicy(f"127.0.0.1:{server}")
    assert client.metadata == {"name": "const", "action_horizon": 10}
    first = client.infer({"x": np.float32(0.25), "img": np.zeros((224, 224, 3), np.uint8)})
    np.testing.assert_array_equal(first["actions"], np.full((10, 8), 0.25))
    assert set(first["server_timing"]) == {"infer_ms"}
    second = client.infer({"x": 2})
    assert second["actions"][0, 0] == 2.0 and set(second["server_timing"]) == {"infer_ms", "prev_total_ms"}
    with pytest.raises(PolicyError, match="policy server failed: RuntimeError: policy exploded"):
        client.infer({"boom": 1})
    with pytest.raises(PolicyError, match="closed the connection"):
        client.infer({"x": 1})  # the server closed it after the error (code 1011)
    conn = http.client.HTTPConnection("127.0.0.1", server, timeout=5)
    conn.request("GET", "/healthz")
    reply = conn.getresponse()
    assert reply.status == 200 and reply.read() == b"OK\n"


def test_no_server_is_one_policy_error() -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # nothing listens there once the probe is closed
    with pytest.raises(PolicyError, match="cannot connect"):
        WebsocketPolicy(f"ws://127.0.0.1:{port}", connect_timeout=2.0)


def test_resize_with_pad_keeps_the_aspect_and_pads_with_black() -> None:
    img = np.zeros((180, 320, 3), np.uint8)
    img[..., 0], img[..., 1] = 200, 40
    out = resize_with_pad(img)
    # 320 -> 224 wide: ratio 320 / 224, 180 / ratio = 126 rows, (224 - 126) / 2 = 49 above and below
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert not out[:49].any() and not out[175:].any()
    assert (out[49:175, :, 0] == 200).all() and (out[49:175, :, 1] == 40).all()
    gradient = np.repeat(np.linspace(0, 255, 320, dtype=np.uint8)[None, :, None], 180, 0).repeat(3, 2)
    expect = np.asarray(Image.fromarray(gradient).resize((224, 126), Image.Resampling.BILINEAR))
    np.testing.assert_array_equal(resize_with_pad(gradient)[49:175], expect)
    same = np.ones((224, 224, 3), np.uint8)
    assert resize_with_pad(same) is same
    with pytest.raises(InputError, match="uint8"):
        resize_with_pad(img.astype(float))


def test_wilson_interval_against_hand_values() -> None:
    # 10 / 20: centre 0.5, half-width z sqrt(0.25/20 + z^2/1600) / (1 + z^2/20) = 0.2007
    lo, hi = wilson_interval(0.5, 20)
    assert lo == pytest.approx(0.2993, abs=1e-4) and hi == pytest.approx(0.7007, abs=1e-4)
    # 0 / 20: upper bound z^2 / (n + z^2) = 3.8415 / 23.8415
    assert wilson_interval(0.0, 20) == pytest.approx((0.0, 0.16113), abs=1e-5)
    assert wilson_interval(1.0, 20) == pytest.approx((0.83887, 1.0), abs=1e-5)
    assert wilson_interval(0.3, 0) == (0.0, 1.0)
    with pytest.raises(InputError):
        wilson_interval(1.5, 3)
