"""`datafarm serve`: a policy behind openpi's websocket protocol (`evaluate.wire`).

It is how the replay policy is served to `datafarm evaluate --policy ws://...`, so that the
check of our action convention goes through a real socket and the same client a fine-tuned
openpi checkpoint is scored with. The metadata sent on connecting names the policy.
"""

from __future__ import annotations

from typing import Any

from websockets.sync.server import Server

from datafarm.errors import InputError
from datafarm.evaluate.policies import ReplayPolicy, load_policy, parse_policy, replay_sources
from datafarm.evaluate.wire import policy_server


def serve_policy(policy: str, host: str = "0.0.0.0", port: int = 8000, convention: str = "droid") -> Server:
    """A server (not yet serving: call `serve_forever()`) for --policy replay:DATASET or lerobot:PATH."""
    spec = parse_policy(policy)
    if spec.kind == "ws":
        raise InputError(f"--policy {policy}: is a server already; serve replay:DATASET or lerobot:PATH")
    metadata: dict[str, Any] = {"policy": spec.kind, "target": spec.target, "convention": convention}
    if spec.kind == "replay":
        task, sources = replay_sources(spec.target, convention)
        served = ReplayPolicy(sources)
        metadata |= {"task": task, "episodes": len(sources)}
        return policy_server(served.infer, host, port, metadata)
    return policy_server(load_policy(spec).infer, host, port, metadata)
