"""The ReferenceModel bundle: everything the alignment operators need from the reference, in one folder.

A bundle is what `datafarm fit` writes and what the planner loads. Its layout (format 1)::

    MODEL/
      model.json    format_version, datafarm version, creation time (UTC), provenance (reference
                    path, content hash of the data used, episode / frame / moving-frame counts,
                    the held-out episode ids, seed, schedule), the configs used (GMM, encoder
                    architecture + training, latent, fit) and v_grip
      encoder.pt    the trained encoder E_phi (torch state_dict, float32, CPU)
      gmm.npz       p_conf: weights (K,), means (K, 7), precisions_cholesky (K, 7, 7)
      stats.json    fixed channel statistics (28 mean / std), descriptor normalisation
                    (113 center / scale / weight), the latent Gaussian N(mu, Sigma) (d = 16)
      metrics.json  held-out quality figures: descriptor-prediction R^2 by group, c_conf and
                    c_traj percentiles (p50 / p90 / p99), v_grip and how it was measured, the
                    encoder's training history

`ReferenceModel.load` refuses a bundle of another ``format_version`` (`BundleVersionError`
naming ``model.json``) and names any missing file (`DataError`). `ReferenceModel.save` is
atomic: the files are written into a hidden temporary folder beside the destination, which is
renamed into place only when complete, so a failed save leaves no partial bundle. An existing
destination is replaced only when it is a bundle (`check_bundle_out`: its model.json says kind
"datafarm.ReferenceModel") or an empty folder; anything else is never deleted.

Floats are written to JSON with Python's shortest round-trip repr, so a saved and re-loaded
model gives bit-identical costs. Non-finite figures (an R^2 of a group that is constant on the
held-out set) are written as null.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import shutil
import uuid
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from datafarm import __version__
from datafarm.errors import BundleVersionError, DataError, InputError, OutputError
from datafarm.jsonutil import check_output_dir
from datafarm.jsonutil import json_safe as _json_safe
from datafarm.reference.encoder import TrajectoryEncoder
from datafarm.reference.gmm import GaussianMixtureModel, GMMConfig
from datafarm.reference.latent import LatentConfig, LatentGaussian, TrajectoryCost
from datafarm.reference.train_encoder import CropSpec, DescriptorNorm, EncoderTrainConfig
from datafarm.trajectory.features import ChannelStats

FORMAT_VERSION = 1
MODEL_FILE = "model.json"
ENCODER_FILE = "encoder.pt"
GMM_FILE = "gmm.npz"
STATS_FILE = "stats.json"
METRICS_FILE = "metrics.json"
BUNDLE_FILES = (MODEL_FILE, ENCODER_FILE, GMM_FILE, STATS_FILE, METRICS_FILE)
PERCENTILE_KEYS = ("p50", "p90", "p99")
KIND = "datafarm.ReferenceModel"


# ---------------------------------------------------------------- configs <-> JSON


def configs_to_dict(
    gmm: GMMConfig, encoder: EncoderTrainConfig, latent: LatentConfig, fit: dict[str, Any]
) -> dict[str, Any]:
    """The configs used to fit a bundle as one JSON-ready dict (the encoder's includes its arch)."""
    return {"gmm": asdict(gmm), "encoder": encoder.to_dict(), "latent": asdict(latent), "fit": dict(fit)}


def latent_config_from_dict(d: dict[str, Any]) -> LatentConfig:
    """Inverse of ``asdict(LatentConfig)`` (the nested crop spec becomes a `CropSpec` again)."""
    kw = dict(d)
    kw["crops"] = CropSpec(**kw["crops"])
    return LatentConfig(**kw)


def _write_json(path: Path, value: Any) -> None:
    path.write_text(json.dumps(_json_safe(value), indent=1, allow_nan=False) + "\n")


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise DataError(f"{path}: missing from the ReferenceModel bundle")
    try:
        value = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: cannot be read as JSON ({exc})") from None
    if not isinstance(value, dict):
        raise DataError(f"{path}: expected a JSON object")
    return value


def _field(d: dict[str, Any], key: str, where: Path) -> Any:
    if key not in d:
        raise DataError(f"{where}: field {key!r} missing")
    return d[key]


def check_percentiles(p: dict[str, Any], name: str) -> dict[str, float]:
    """{"p50", "p90", "p99"} as floats, finite and ordered; InputError naming ``name`` otherwise."""
    try:
        out = {k: float(p[k]) for k in PERCENTILE_KEYS}
    except (KeyError, TypeError, ValueError):
        raise InputError(f"percentiles[{name!r}] must hold p50, p90, p99 numbers, got {p!r}") from None
    if not all(math.isfinite(v) for v in out.values()) or not out["p50"] <= out["p90"] <= out["p99"]:
        raise InputError(f"percentiles[{name!r}] must be finite with p50 <= p90 <= p99, got {out}")
    return out


# ---------------------------------------------------------------- the model


class ReferenceModel:
    """The fitted reference models: p_conf (GMM), E_phi and N(mu, Sigma), with provenance and figures.

    c_conf(q) = -log p_conf(q) scores joint configurations; c_traj(q, t) is the squared
    Mahalanobis distance of the trajectory's embedding to the latent reference Gaussian.
    ``percentiles`` are both costs' held-out p50 / p90 / p99; ``v_grip`` is the mean joint
    speed (rad/s) of the reference at the frames just before and just after gripper events
    (the retimer's boundary-speed target). ``provenance``, ``configs`` and ``metrics`` are the
    JSON dicts stored in the bundle.
    """

    def __init__(
        self,
        gmm: GaussianMixtureModel,
        encoder: TrajectoryEncoder,
        channel_stats: ChannelStats,
        descriptor_norm: DescriptorNorm,
        latent: LatentGaussian,
        *,
        configs: dict[str, Any],
        provenance: dict[str, Any],
        metrics: dict[str, Any],
        v_grip: float,
    ) -> None:
        if gmm.dim != 7:
            raise InputError(f"p_conf must be over 7 joint angles, got a GMM of dimension {gmm.dim}")
        if not (math.isfinite(v_grip) and v_grip >= 0):
            raise InputError(f"v_grip must be a non-negative speed in rad/s, got {v_grip}")
        percentiles = metrics.get("percentiles", {})
        self.percentiles = {k: check_percentiles(percentiles.get(k, {}), k) for k in ("c_conf", "c_traj")}
        self.gmm = gmm
        self.channel_stats = channel_stats
        self.descriptor_norm = descriptor_norm
        self.latent = latent
        self.configs = configs
        self.gmm_config = GMMConfig(**configs["gmm"])
        self.train_config = EncoderTrainConfig.from_dict(configs["encoder"])
        self.latent_config = latent_config_from_dict(configs["latent"])
        self.provenance = provenance
        self.metrics = metrics
        self.v_grip = float(v_grip)
        self.cost = TrajectoryCost(encoder, channel_stats, latent, fs=self.train_config.fs)

    @property
    def encoder(self) -> TrajectoryEncoder:
        """The frozen encoder E_phi (eval mode, no parameter gradients)."""
        return self.cost.encoder

    # ------------------------------------------------------------ costs

    def c_conf(self, q: Tensor) -> Tensor:
        """c_conf(q) = -log p_conf(q) for joint configurations q: (..., 7) -> (...).

        Differentiable in q; evaluated in q's float dtype and on q's device.
        """
        if q.shape[-1:] != (7,):
            raise InputError(f"q must have shape (..., 7), got {tuple(q.shape)}")
        return self.gmm.c_conf(q)

    def c_traj(self, q: Tensor, t: Tensor) -> Tensor:
        """c_traj of timed joint trajectories: q (B, T, 7), t (B, T) or (T,) in seconds, any
        rate -> (B,). Resampled to 15 Hz inside; differentiable in q and t."""
        return self.cost.c_traj(q, t)

    def c_traj_resampled(self, q15: Tensor, mask: Tensor | None = None) -> Tensor:
        """c_traj of trajectories already on the 15 Hz grid: q15 (B, N, 7), mask (B, N) -> (B,)."""
        return self.cost.c_traj_resampled(q15, mask)

    def to(self, device: str | torch.device) -> ReferenceModel:
        """Move the trajectory cost to ``device`` (c_conf follows its input's device); returns self."""
        self.cost.to(device)
        return self

    # ------------------------------------------------------------ saving and loading

    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write the bundle folder ``path`` atomically (temporary folder beside it, then rename).

        An existing ``path`` is replaced only with ``overwrite=True`` (InputError otherwise), and
        only when it is a bundle (`check_bundle_out`). On any failure the temporary folder is
        removed and ``path`` is left as it was.
        """
        dest = Path(path)
        check_bundle_out(dest, overwrite)
        tmp = dest.parent / f".{dest.name}.tmp-{uuid.uuid4().hex[:12]}"
        try:
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp.mkdir()
            self._write(tmp)
            _replace_dir(tmp, dest)
        except OSError as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            raise OutputError(f"{dest}: cannot write the bundle ({exc.strerror or exc})") from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return dest

    def _write(self, folder: Path) -> None:
        """Write the five bundle files into ``folder``."""
        meta = {
            "format_version": FORMAT_VERSION,
            "kind": KIND,
            "datafarm_version": self.provenance.get("datafarm_version", __version__),
            "created": self.provenance.get("created"),
            "provenance": self.provenance,
            "configs": self.configs,
            "v_grip": self.v_grip,
            "files": list(BUNDLE_FILES),
        }
        _write_json(folder / MODEL_FILE, meta)
        state = {k: v.detach().cpu().clone() for k, v in self.encoder.state_dict().items()}
        torch.save(state, folder / ENCODER_FILE)
        self.gmm.save(folder / GMM_FILE)
        stats = {
            "channel_stats": self.channel_stats.to_dict(),
            "descriptor_norm": self.descriptor_norm.to_dict(),
            "latent": self.latent.to_dict(),
        }
        _write_json(folder / STATS_FILE, stats)
        _write_json(folder / METRICS_FILE, self.metrics)

    @classmethod
    def load(cls, path: str | Path) -> ReferenceModel:
        """Read a bundle folder written by `save` (BundleVersionError / DataError on a bad one)."""
        root = Path(path)
        if not root.is_dir():
            raise DataError(
                f"{root}: not found (expected a ReferenceModel bundle folder from `datafarm fit`)"
            )
        meta_path = root / MODEL_FILE
        meta = _read_json(meta_path)
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise BundleVersionError(
                f"{meta_path}: bundle format_version {version!r}, but datafarm {__version__} reads "
                f"format_version {FORMAT_VERSION}; refit it with `datafarm fit`"
            )
        for name in BUNDLE_FILES:
            if not (root / name).is_file():
                raise DataError(f"{root / name}: missing from the ReferenceModel bundle")
        configs = _field(meta, "configs", meta_path)
        try:
            train_config = EncoderTrainConfig.from_dict(configs["encoder"])
            parts = _load_stats(root / STATS_FILE)
            model = cls(
                _load_gmm(root / GMM_FILE),
                _load_encoder(root / ENCODER_FILE, train_config),
                *parts,
                configs=configs,
                provenance=_field(meta, "provenance", meta_path),
                metrics=_read_json(root / METRICS_FILE),
                v_grip=float(_field(meta, "v_grip", meta_path)),
            )
        except (KeyError, TypeError, ValueError) as exc:  # InputError / ConfigError are ValueErrors
            raise DataError(f"{meta_path}: malformed bundle ({type(exc).__name__}: {exc})") from None
        return model

    @property
    def objective(self) -> str:
        """The encoder's training objective: "fisher" (with planner negatives, `provenance
        ["negatives"]` names them) or "self-supervised" (the paper's; bundles from before the
        field say nothing and were trained so)."""
        return str(self.provenance.get("objective", "self-supervised"))

    def __repr__(self) -> str:
        p = self.provenance
        return (
            f"ReferenceModel(episodes={p.get('episodes')}, frames={p.get('frames')}, "
            f"gmm_components={self.gmm.n_components}, latent_dim={self.latent.dim}, "
            f"v_grip={self.v_grip:.3f}, objective={self.objective!r})"
        )


# What each part of stats.json holds, for the message when it is malformed.
_STATS_PARTS: dict[str, tuple[Any, str]] = {
    "channel_stats": (ChannelStats, "an object with 'mean' and 'std', 28 numbers each"),
    "descriptor_norm": (
        DescriptorNorm,
        "an object with the 113 descriptor 'names', 'center', 'scale', 'weight'",
    ),
    "latent": (LatentGaussian, "an object with 'mu' (d numbers) and 'Sigma' (d x d, positive definite)"),
}


def _load_stats(path: Path) -> tuple[ChannelStats, DescriptorNorm, LatentGaussian]:
    d = _read_json(path)
    parts = []
    for key, (cls, expected) in _STATS_PARTS.items():
        value = _field(d, key, path)
        try:
            if not isinstance(value, dict):
                raise TypeError
            parts.append(cls.from_dict(value))
        except InputError as exc:  # a message of ours: it says what is wrong
            raise DataError(f"{path}: field {key!r} is malformed ({exc}); expected {expected}") from None
        except (KeyError, TypeError, ValueError, AttributeError):
            raise DataError(f"{path}: field {key!r} is malformed; expected {expected}") from None
    return parts[0], parts[1], parts[2]


def _load_gmm(path: Path) -> GaussianMixtureModel:
    """p_conf from gmm.npz; a file that is no plain .npz of arrays (corrupted, truncated,
    another tool's, one holding pickled objects) is a DataError naming it."""
    try:
        return GaussianMixtureModel.load(path)
    except DataError as exc:
        if "pickle" not in str(exc):
            raise
    except Exception:  # zipfile.BadZipFile, EOFError, ...: where reading stopped
        pass
    raise DataError(
        f"{path}: not the GMM parameters `datafarm fit` writes (an .npz of the arrays weights, "
        "means, precisions_cholesky); the file is corrupted or foreign: refit with `datafarm fit`"
    )


def check_bundle_out(path: Path, overwrite: bool) -> bool:
    """Whether saving at `path` replaces something (checked before any work starts). `path`
    must be new or, with `overwrite`, an empty folder or a bundle datafarm wrote (model.json of
    kind "datafarm.ReferenceModel"); InputError for an existing folder without `overwrite`,
    OutputError for a file, an unwritable place or (with `overwrite`) a folder holding anything
    but a bundle, which is never deleted."""
    check_output_dir(path)
    if not path.exists():
        return False
    if not overwrite:
        raise InputError(f"{path}: already exists (--overwrite replaces a ReferenceModel bundle)")
    if not any(path.iterdir()):
        return True
    if not _is_bundle(path):
        found = ", ".join(sorted(p.name for p in path.iterdir())[:3])
        raise OutputError(
            f"{path}: is not a ReferenceModel bundle (found {found}); it is never replaced, "
            "--overwrite or not: remove it yourself or choose another --out"
        )
    return True


def _is_bundle(path: Path) -> bool:
    try:
        meta = json.loads((path / MODEL_FILE).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("kind") == KIND


def _load_encoder(path: Path, config: EncoderTrainConfig) -> TrajectoryEncoder:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        encoder = TrajectoryEncoder(config.arch)
        encoder.load_state_dict(state)
    # A truncated or foreign file surfaces as any of these, depending on where unpickling stops.
    except (
        OSError,
        RuntimeError,
        EOFError,
        pickle.UnpicklingError,
        ValueError,
        TypeError,
        AttributeError,
    ) as exc:
        raise DataError(f"{path}: cannot load the encoder weights ({exc})") from None
    return encoder.eval()


def _replace_dir(src: Path, dest: Path) -> None:
    """Rename folder ``src`` to ``dest``; an existing ``dest`` is moved aside first, removed
    after the rename, and restored if the rename fails."""
    if not dest.exists():
        os.rename(src, dest)
        return
    old = dest.parent / f".{dest.name}.old-{uuid.uuid4().hex[:12]}"
    os.rename(dest, old)
    try:
        os.rename(src, dest)
    except BaseException:
        os.rename(old, dest)
        raise
    shutil.rmtree(old, ignore_errors=True)


__all__ = [
    "BUNDLE_FILES",
    "FORMAT_VERSION",
    "ReferenceModel",
    "check_bundle_out",
    "check_percentiles",
    "configs_to_dict",
    "latent_config_from_dict",
]
