"""The ReferenceModel bundle: round trip, version and missing-file errors, atomic save, the costs."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from datafarm.errors import BundleVersionError, DataError, InputError
from datafarm.reference import ReferenceModel
from datafarm.reference.bundle import BUNDLE_FILES, FORMAT_VERSION, configs_to_dict
from datafarm.reference.encoder import EncoderArchConfig, TrajectoryEncoder
from datafarm.reference.gmm import GMMConfig, fit_gmm
from datafarm.reference.latent import LatentConfig, LatentGaussian
from datafarm.reference.train_encoder import DescriptorNorm, EncoderTrainConfig
from datafarm.robot import HOME
from datafarm.trajectory.features import ChannelStats


def _model(seed: int = 0) -> ReferenceModel:
    """A real (untrained) model: a GMM fitted on random configurations near HOME, an encoder
    with warmed-up BatchNorm statistics, random channel statistics and latent Gaussian."""
    rng = np.random.default_rng(seed)
    gmm_cfg = GMMConfig(n_components=3, seed=seed)
    gmm = fit_gmm(HOME + 0.2 * rng.normal(size=(600, 7)), gmm_cfg)
    torch.manual_seed(seed)
    train_cfg = EncoderTrainConfig(arch=EncoderArchConfig(hidden=32, aux_hidden=32), seed=seed)
    encoder = TrajectoryEncoder(train_cfg.arch).train()
    with torch.no_grad():
        for _ in range(2):
            encoder(torch.randn(4, 28, 30))
    stats = ChannelStats(mean=rng.normal(0.0, 0.1, 28), std=rng.uniform(0.5, 2.0, 28))
    norm = DescriptorNorm.fit(rng.normal(size=(50, 113)))
    A = rng.normal(size=(16, 16))
    latent = LatentGaussian(mu=rng.normal(size=16), Sigma=A @ A.T / 16 + np.eye(16))
    metrics = {
        "percentiles": {
            "c_conf": {"p50": 1.0, "p90": 2.0, "p99": 3.0},
            "c_traj": {"p50": 10.0, "p90": 20.0, "p99": 40.0},
        },
        "heldout_r2": {"all": 0.5, "smoothness": float("nan")},
    }
    return ReferenceModel(
        gmm,
        encoder,
        stats,
        norm,
        latent,
        configs=configs_to_dict(gmm_cfg, train_cfg, LatentConfig(seed=seed), {"schedule": "custom"}),
        provenance={"episodes": 7, "frames": 700, "content_hash": "sha256:abc", "created": "now"},
        metrics=metrics,
        v_grip=0.05,
    )


def _inputs(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    q_conf = torch.tensor(HOME + 0.3 * rng.normal(size=(3, 5, 7)))
    q = torch.tensor(HOME + np.cumsum(0.02 * rng.normal(size=(4, 40, 7)), axis=1))
    t = torch.linspace(0.0, 3.0, 40, dtype=torch.float64).expand(4, 40) * torch.tensor(
        [[1.0], [1.2], [0.8], [2.0]]
    )
    return q_conf, q, t


def test_round_trip_gives_identical_costs_and_dicts(tmp_path: Path) -> None:
    model = _model()
    path = model.save(tmp_path / "model")
    assert sorted(os.listdir(path)) == sorted(BUNDLE_FILES)
    assert json.loads((path / "model.json").read_text())["format_version"] == FORMAT_VERSION
    back = ReferenceModel.load(path)
    q_conf, q, t = _inputs(1)
    with torch.no_grad():
        torch.testing.assert_close(back.c_conf(q_conf), model.c_conf(q_conf), rtol=0, atol=0)
        torch.testing.assert_close(back.c_traj(q, t), model.c_traj(q, t), rtol=0, atol=0)
    assert back.percentiles == model.percentiles
    assert back.v_grip == model.v_grip
    assert back.provenance == model.provenance
    assert back.configs == model.configs
    assert back.train_config == model.train_config and back.latent_config == model.latent_config
    assert back.metrics["heldout_r2"] == {"all": 0.5, "smoothness": None}  # NaN is written as null


def test_costs_have_the_documented_shapes_and_gradients() -> None:
    model = _model()
    q_conf, q, t = _inputs(2)
    q_conf.requires_grad_(True)
    c = model.c_conf(q_conf)
    assert c.shape == (3, 5) and c.dtype == torch.float64
    (g,) = torch.autograd.grad(c.sum(), q_conf)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    # c_conf's gradient against central finite differences at one configuration.
    x = q_conf[0, 0].detach().clone().requires_grad_(True)
    (g0,) = torch.autograd.grad(model.c_conf(x), x)
    x0, h = x.detach(), 1e-6
    fd = torch.stack(
        [(model.c_conf(x0 + h * e) - model.c_conf(x0 - h * e)) / (2 * h) for e in torch.eye(7).double()]
    )
    torch.testing.assert_close(g0, fd, rtol=1e-5, atol=1e-6)
    q.requires_grad_(True)
    t.requires_grad_(True)
    ct = model.c_traj(q, t)
    assert ct.shape == (4,)
    gq, gt = torch.autograd.grad(ct.sum(), [q, t])
    assert torch.isfinite(gq).all() and gq.abs().sum() > 0
    assert torch.isfinite(gt).all() and gt.abs().sum() > 0
    # On the 15 Hz grid, the timed entry and the resampled passthrough agree.
    q15 = q.detach()[:, :30]
    t15 = torch.arange(30, dtype=torch.float64) / 15.0
    torch.testing.assert_close(model.c_traj(q15, t15), model.c_traj_resampled(q15))
    with pytest.raises(InputError, match=r"\(\.\.\., 7\)"):
        model.c_conf(torch.zeros(3, 6))


def test_other_format_version_raises_one_line_naming_the_file(tmp_path: Path) -> None:
    path = _model().save(tmp_path / "model")
    meta = json.loads((path / "model.json").read_text())
    meta["format_version"] = FORMAT_VERSION + 1
    (path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(BundleVersionError) as info:
        ReferenceModel.load(path)
    message = str(info.value)
    assert str(path / "model.json") in message and "\n" not in message
    assert f"format_version {FORMAT_VERSION + 1}" in message


@pytest.mark.parametrize("name", BUNDLE_FILES)
def test_missing_file_raises_data_error_naming_it(tmp_path: Path, name: str) -> None:
    path = _model().save(tmp_path / "model")
    (path / name).unlink()
    with pytest.raises(DataError, match=name.replace(".", r"\.")) as info:
        ReferenceModel.load(path)
    assert not isinstance(info.value, BundleVersionError)
    with pytest.raises(DataError, match="not found"):
        ReferenceModel.load(tmp_path / "nowhere")


def test_corrupt_weights_raise_data_error(tmp_path: Path) -> None:
    path = _model().save(tmp_path / "model")
    (path / "encoder.pt").write_bytes(b"not a torch file")
    with pytest.raises(DataError, match=r"encoder\.pt"):
        ReferenceModel.load(path)


def test_failing_save_leaves_nothing_behind(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = _model()

    def disk_full(*args: object, **kwargs: object) -> None:
        raise OSError("No space left on device")

    # The failure happens after model.json and before the other files are written.
    monkeypatch.setattr(torch, "save", disk_full)
    with pytest.raises(OSError, match="No space"):
        model.save(tmp_path / "model")
    assert os.listdir(tmp_path) == []
    monkeypatch.undo()
    # A failing overwrite keeps the previous bundle intact.
    first = model.save(tmp_path / "model")
    before = {n: (first / n).read_bytes() for n in BUNDLE_FILES}
    monkeypatch.setattr(torch, "save", disk_full)
    with pytest.raises(OSError):
        _model(seed=1).save(first, overwrite=True)
    assert os.listdir(tmp_path) == ["model"]
    assert {n: (first / n).read_bytes() for n in BUNDLE_FILES} == before


def test_save_refuses_to_replace_unless_asked(tmp_path: Path) -> None:
    first = _model(seed=0).save(tmp_path / "model")
    with pytest.raises(InputError, match="already exists"):
        _model(seed=1).save(first)
    second = _model(seed=1)
    second.save(first, overwrite=True)
    assert os.listdir(tmp_path) == ["model"]
    q_conf, _, _ = _inputs(3)
    with torch.no_grad():
        torch.testing.assert_close(ReferenceModel.load(first).c_conf(q_conf), second.c_conf(q_conf))
    shutil.rmtree(first)


def test_percentiles_must_be_ordered() -> None:
    model = _model()
    metrics = {"percentiles": {**model.percentiles, "c_traj": {"p50": 3.0, "p90": 2.0, "p99": 4.0}}}
    with pytest.raises(InputError, match="c_traj"):
        ReferenceModel(
            model.gmm,
            model.encoder,
            model.channel_stats,
            model.descriptor_norm,
            model.latent,
            configs=model.configs,
            provenance={},
            metrics=metrics,
            v_grip=0.07,
        )
