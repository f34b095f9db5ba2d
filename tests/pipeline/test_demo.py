"""`datafarm demo`'s caching: a stage runs once, reruns when its inputs change or it was interrupted."""

from __future__ import annotations

from pathlib import Path

import pytest

from datafarm.errors import ConfigError
from datafarm.pipeline.demo import DemoConfig, DemoResult, _stage


def _result(root: Path) -> DemoResult:
    return DemoResult(root, root / "r", root / "m", {}, root / "rep")


def test_a_stage_is_reused_until_its_inputs_change(tmp_path: Path) -> None:
    out, calls, lines = tmp_path / "out.txt", [], []

    def work() -> None:
        calls.append(1)
        out.write_text("done")

    res = _result(tmp_path)
    key1 = _stage(tmp_path, "s", {"n": 1}, out, work, res, lines.append)
    key2 = _stage(tmp_path, "s", {"n": 1}, out, work, res, lines.append)
    assert len(calls) == 1 and key1 == key2 and "up to date" in lines[-1]
    _stage(tmp_path, "s", {"n": 2}, out, work, res, lines.append)  # changed input: runs again
    assert len(calls) == 2
    out.unlink()  # output gone: runs again even with a matching stamp
    _stage(tmp_path, "s", {"n": 2}, out, work, res, lines.append)
    assert len(calls) == 3 and res.ran == ["s", "s", "s"]


def test_an_interrupted_stage_leaves_no_stamp_and_runs_again(tmp_path: Path) -> None:
    out, calls = tmp_path / "out.txt", []

    def crash() -> None:
        out.write_text("half")
        raise KeyboardInterrupt

    def work() -> None:
        calls.append(1)
        out.write_text("done")

    res = _result(tmp_path)
    _stage(tmp_path, "s", {"n": 1}, out, work, res, print)
    with pytest.raises(KeyboardInterrupt):
        _stage(tmp_path, "s", {"n": 5}, out, crash, res, print)
    assert not (tmp_path / "stamps" / "s.json").exists()
    _stage(tmp_path, "s", {"n": 5}, out, work, res, print)
    assert len(calls) == 2 and out.read_text() == "done"


def test_demo_config() -> None:
    assert DemoConfig().modes == ("raw", "datafarm")
    assert DemoConfig(ablations=True).modes == ("raw", "no-joint", "no-style", "no-timing", "datafarm")
    with pytest.raises(ConfigError):
        DemoConfig(task="stack")
