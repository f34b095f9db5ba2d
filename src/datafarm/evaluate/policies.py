"""The policies `datafarm evaluate` can score, each an `infer(observation) -> {"actions": (H, 8)}`.

* `ws://HOST:PORT`: an openpi policy server (`evaluate.wire.WebsocketPolicy`), e.g. a fine-tuned
  pi0.5-DROID served by openpi's `scripts/serve_policy.py`.
* `replay:DATASET`: a dataset written by `datafarm generate`, played back open loop: for the
  episode whose scene seed is the observation's `datafarm/scene_seed`, the chunk of its recorded
  actions (T, 8) from frame `datafarm/frame` on (`chunk` rows, default 10 as openpi's DROID
  checkpoints), padded past the recording's end with holds (zero joint velocity, the last
  gripper command). It is stateless, so it can be served (`datafarm serve`) and asked by any
  number of trials in any order. Its trials start where the recorded episodes did (each one's
  seed and `execution.q_start`, `meta/alignment.jsonl`, read with `pipeline.replay`'s readers);
  the rollout then goes through the same `sim.droid.run_frames` and `DroidRobot.command` as
  `pipeline.replay.replay_episode` (tests compare the two frame by frame).
  `convention` makes it wrong on purpose, so that the check is seen to fail: "positions" puts
  each frame's commanded joint target (q + 0.2 v, what a reader that took the actions for joint
  positions would have learnt) where the velocities go; "inverted-gripper" sends 1 - gripper.
* `lerobot:PATH`: a LeRobot policy loaded in-process by the installed `lerobot`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from datafarm.errors import ConfigError, DataError, InputError, PolicyError
from datafarm.pipeline.replay import _episode_index, dataset_task, episode_starts
from datafarm.reference.episode import Episode
from datafarm.reference.readers import read_episodes
from datafarm.sim.droid import joint_velocity_to_delta

REPLAY_CONVENTIONS = ("droid", "positions", "inverted-gripper")
REPLAY_CHUNK = 10


class Policy(Protocol):
    """What the environment asks: one observation in, an answer with "actions" (H, 8) out."""

    def infer(self, obs: dict[str, Any]) -> Mapping[str, Any]: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class ReplaySource:
    """One recorded episode to replay: its index, scene seed, start (7,) or None, actions (T, 8)."""

    episode_index: int
    seed: int
    q_start: np.ndarray | None
    actions: np.ndarray


def sent_actions(ep: Episode, convention: str) -> np.ndarray:
    """The rows (T, 8) the replay policy emits for a recorded episode under `convention`."""
    if convention not in REPLAY_CONVENTIONS:
        raise ConfigError(f"replay convention must be one of {list(REPLAY_CONVENTIONS)}, got {convention!r}")
    if ep.actions is None or ep.actions.ndim != 2 or ep.actions.shape[1] != 8:
        raise DataError(f"episode {ep.source!r}: field 'actions' must be (T, 8) to be replayed")
    a = np.asarray(ep.actions, dtype=np.float64).copy()  # (T, 8)
    if convention == "positions":
        a[:, :7] = ep.joint_position + joint_velocity_to_delta(a[:, :7])  # (T, 7) commanded targets
    elif convention == "inverted-gripper":
        a[:, 7] = 1.0 - a[:, 7]
    return a


def replay_sources(root: str | Path, convention: str = "droid") -> tuple[str, list[ReplaySource]]:
    """The task of the generated dataset at `root` and its episodes to replay, by episode index."""
    root = Path(root)
    task, starts = dataset_task(root), episode_starts(root)
    out = []
    for ep in read_episodes(root):
        index = _episode_index(ep)
        if index not in starts:
            raise DataError(f"{root / 'meta' / 'alignment.jsonl'}: no seed for episode {index}")
        seed, q_start = starts[index]
        out.append(ReplaySource(index, seed, q_start, sent_actions(ep, convention)))
    seeds = [s.seed for s in out]
    if len(set(seeds)) != len(seeds):
        raise DataError(f"{root / 'meta' / 'alignment.jsonl'}: two episodes share a scene seed")
    return task, sorted(out, key=lambda s: s.episode_index)


def replay_chunk(actions: np.ndarray, frame: int, chunk: int) -> np.ndarray:
    """Rows frame .. frame + chunk - 1 of actions (T, 8): (chunk, 8), holds past the end."""
    rows = actions[frame : frame + chunk]  # (<= chunk, 8)
    hold = np.zeros((chunk - rows.shape[0], 8))
    hold[:, 7] = actions[-1, 7]
    return np.concatenate([rows, hold])


class ReplayPolicy:
    """Replays recorded action chunks keyed by scene seed (module docstring)."""

    def __init__(self, sources: list[ReplaySource], chunk: int = REPLAY_CHUNK) -> None:
        if chunk < 1:
            raise ConfigError(f"replay chunk must be >= 1, got {chunk}")
        self.sources = {s.seed: s for s in sources}
        self.chunk = chunk

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        try:
            seed, frame = int(obs["datafarm/scene_seed"]), int(obs["datafarm/frame"])
        except (KeyError, TypeError, ValueError):
            raise PolicyError(
                "replay policy: the observation needs 'datafarm/scene_seed' and 'datafarm/frame'"
            ) from None
        if seed not in self.sources:
            raise PolicyError(f"replay policy: no recorded episode has scene seed {seed}")
        return {"actions": replay_chunk(self.sources[seed].actions, frame, self.chunk)}

    def close(self) -> None:
        pass


class LeRobotPolicy:
    """A LeRobot policy in-process: `lerobot`'s `PreTrainedPolicy` loaded from PATH; the DROID
    observation is given as LeRobot's batch (`observation.images.*` float (1, 3, 224, 224) in
    [0, 1], `observation.state` (1, 8) = joints + gripper, `task`), and its action chunk
    (`predict_action_chunk`, (1, H, 8)) is the answer."""

    def __init__(self, path: str) -> None:
        try:
            from lerobot.configs.policies import PreTrainedConfig
            from lerobot.policies.factory import get_policy_class
        except ImportError:
            raise ConfigError(
                f"--policy lerobot:{path}: the `lerobot` package is not installed (pip install lerobot)"
            ) from None
        if not Path(path).exists():
            raise InputError(f"--policy lerobot:{path}: no such checkpoint folder")
        cfg = PreTrainedConfig.from_pretrained(path)
        self.policy = get_policy_class(cfg.type).from_pretrained(path)
        self.policy.eval()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        import torch

        def image(key: str) -> torch.Tensor:
            return torch.from_numpy(np.asarray(obs[key])).permute(2, 0, 1)[None].float() / 255.0

        state = np.concatenate([obs["observation/joint_position"], obs["observation/gripper_position"]])
        batch = {
            "observation.images.exterior_image_1_left": image("observation/exterior_image_1_left"),
            "observation.images.wrist_image_left": image("observation/wrist_image_left"),
            "observation.state": torch.from_numpy(state)[None].float(),
            "task": [obs["prompt"]],
        }
        with torch.no_grad():
            chunk = self.policy.predict_action_chunk(batch)
        return {"actions": chunk[0].cpu().numpy()}

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class PolicySpec:
    """A parsed --policy: kind ("ws", "replay", "lerobot") and its target (URI, dataset, path)."""

    kind: str
    target: str

    @property
    def name(self) -> str:
        """A file-name-safe label of the policy for the output folder."""
        label = f"{self.kind}-{Path(self.target).name if self.kind != 'ws' else self.target.split('://')[-1]}"
        return "".join(c if c.isalnum() or c in "-_." else "_" for c in label)


def parse_policy(text: str) -> PolicySpec:
    """`ws://HOST:PORT`, `replay:DATASET` or `lerobot:PATH`; InputError naming --policy otherwise."""
    if text.startswith(("ws://", "wss://")):
        return PolicySpec("ws", text)
    kind, sep, target = text.partition(":")
    if sep and kind in ("replay", "lerobot") and target:
        return PolicySpec(kind, target)
    raise InputError(f"--policy must be ws://HOST:PORT, replay:DATASET or lerobot:PATH, got {text!r}")


def check_available(spec: PolicySpec) -> None:
    """ConfigError before any work when a LeRobot policy is asked for and `lerobot` is missing."""
    if spec.kind == "lerobot":
        import importlib.util

        if importlib.util.find_spec("lerobot") is None:
            raise ConfigError(
                f"--policy lerobot:{spec.target}: the `lerobot` package is not installed "
                "(pip install lerobot)"
            )


def load_policy(spec: PolicySpec, convention: str = "droid") -> Policy:
    """The policy a spec names, connected or loaded."""
    if spec.kind == "ws":
        from datafarm.evaluate.wire import WebsocketPolicy

        return WebsocketPolicy(spec.target)
    if spec.kind == "replay":
        return ReplayPolicy(replay_sources(spec.target, convention)[1])
    return LeRobotPolicy(spec.target)
