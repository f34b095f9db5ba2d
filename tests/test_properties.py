"""Property-based tests (hypothesis) of what users feed the readers and the alignment operators:
whatever the input, the answer is either a correct result or one of datafarm's own errors
(`DatafarmError`, one line naming what was wrong), never another exception."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from datafarm.align.retime import arc_length_path, split_strokes
from datafarm.errors import DatafarmError, InputError
from datafarm.export.lerobot import LeRobotWriter
from datafarm.reference.readers import read_episodes
from datafarm.trajectory.descriptors import DESCRIPTOR_NAMES, descriptors
from tests.export.test_lerobot import make_episode

# derandomize: the same 40 examples on every run, so CI's verdict does not depend on luck (a
# random run once found the arc-length case `_clean_stroke` now handles).
SETTINGS = settings(
    max_examples=40, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)  # fmt: skip
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)


def test_the_arc_fraction_survives_steps_far_apart_in_scale() -> None:
    """The case a random run found: a 1e15 rad jump, then a 0.125 rad step."""
    q = np.zeros((3, 7))
    q[0, 0], q[1, 1] = 1.125899906842624e15, 0.125
    path = arc_length_path([q])
    s = path.s[0, : int(path.n[0])].numpy()
    assert s[0] == 0.0 and s[-1] == 1.0 and np.all(np.diff(s) > 0)


@SETTINGS
@given(q=arrays(np.float64, st.tuples(st.integers(0, 12), st.integers(5, 9)), elements=ANY_FLOAT))
def test_a_stroke_is_a_path_or_an_input_error(q: np.ndarray) -> None:
    """Any array as a stroke: InputError, or a path whose arc length runs monotonically 0 -> 1."""
    try:
        path = arc_length_path([q])
    except InputError:
        return
    assert q.shape[1] == 7 and np.isfinite(q).all()
    s = path.s[0, : int(path.n[0])].numpy()
    assert s[0] == 0.0 and s[-1] == 1.0 and np.all(np.diff(s) > 0)
    assert float(path.length[0]) > 0


@SETTINGS
@given(
    n=st.integers(2, 30),
    events=st.lists(st.integers(-3, 33), max_size=5),
)
def test_strokes_split_at_events_share_their_waypoints_or_refuse(n: int, events: list[int]) -> None:
    q = np.arange(n * 7, dtype=np.float64).reshape(n, 7)
    try:
        strokes = split_strokes(q, events)
    except InputError:
        assert not (all(0 < e < n - 1 for e in events) and events == sorted(set(events)))
        return
    assert len(strokes) == len(events) + 1
    np.testing.assert_array_equal(np.concatenate([strokes[0], *[s[1:] for s in strokes[1:]]]), q)


@SETTINGS
@given(q=arrays(np.float64, st.tuples(st.integers(0, 40), st.integers(6, 8)), elements=ANY_FLOAT))
def test_descriptors_are_113_finite_numbers_or_an_input_error(q: np.ndarray) -> None:
    try:
        d = descriptors(q)
    except InputError:
        assert q.ndim != 2 or q.shape[1] != 7 or len(q) < 3 or not np.isfinite(q).all()
        return
    assert list(d) == list(DESCRIPTOR_NAMES)
    # Finite for any finite input the size of a real trajectory (angles within a few turns).
    if np.abs(q).max(initial=0.0) < 1e3:
        assert np.isfinite(list(d.values())).all()


@pytest.fixture(scope="module")
def good_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("good") / "d"
    writer = LeRobotWriter(root)
    rng = np.random.default_rng(0)
    for i in range(2):
        writer.add_episode(make_episode(rng, i))
    return root


CORRUPTIONS = st.sampled_from(
    ["truncate_parquet", "garbage_parquet", "info_field", "info_json", "column_values", "delete_file"]
)


@SETTINGS
@given(kind=CORRUPTIONS, cut=st.floats(0.0, 1.0), value=ANY_FLOAT, field=st.sampled_from(
    ["fps", "total_episodes", "codebase_version", "features", "data_path", "chunks_size"]
))  # fmt: skip
def test_a_damaged_dataset_reads_or_fails_with_a_datafarm_error(
    good_dataset: Path,
    tmp_path_factory: pytest.TempPathFactory,
    kind: str,
    cut: float,
    value: float,
    field: str,
) -> None:
    """One damage of a real dataset (a cut or overwritten parquet file, a changed or broken
    meta/info.json field, a non-finite joint value, a missing file): reading it either gives
    valid episodes or raises a DatafarmError naming the file or field."""
    root = tmp_path_factory.mktemp("bad") / "d"
    shutil.copytree(good_dataset, root)
    data = sorted((root / "data").rglob("*.parquet"))[-1]
    info_path = root / "meta" / "info.json"
    if kind == "truncate_parquet":
        raw = data.read_bytes()
        data.write_bytes(raw[: int(cut * (len(raw) - 1))])
    elif kind == "garbage_parquet":
        data.write_bytes(b"PAR1" + bytes(int(cut * 200)) + b"PAR1")
    elif kind == "info_field":
        info = json.loads(info_path.read_text())
        info[field] = value if np.isfinite(value) else str(value)
        info_path.write_text(json.dumps(info))
    elif kind == "info_json":
        text = info_path.read_text()
        info_path.write_text(text[: int(cut * len(text))])
    elif kind == "column_values":
        table = pq.read_table(data)
        name = "joint_position"
        rows = np.array(table.column(name).to_pylist(), dtype=np.float64)
        rows[int(cut * (len(rows) - 1)), 2] = value
        col = pa.array([list(map(float, r)) for r in rows], pa.list_(pa.float32()))
        pq.write_table(table.set_column(table.schema.get_field_index(name), name, col), data)
    else:
        data.unlink()
    try:
        episodes = list(read_episodes(root))
    except DatafarmError as exc:
        assert "\n" not in str(exc) and str(exc)
        return
    for ep in episodes:
        assert np.isfinite(ep.joint_position).all() and ep.joint_position.shape[1] == 7
