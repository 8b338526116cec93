"""Run folders: typed settings, config.json, metrics.csv (torn writes, truncation), t-intervals, curves."""

import dataclasses
import math

import numpy as np
import pytest

from embrl_jax import em, ppo
from embrl_jax.cli import driver, flags, plots, runs
from embrl_jax.train import Metrics, TrainConfig
from tests.configs import TINY


@pytest.mark.parametrize(
    "text, hint, value",
    [
        ("3", int, 3),
        ("-0.5", float, -0.5),
        ("inf", float, math.inf),
        ("True", bool, True),
        ("off", bool, False),
        ("backward", str, "backward"),
        ("32, 16", tuple[int, ...], (32, 16)),
        ("", tuple[int, ...], ()),
        ("1.5,-2", tuple[float, float], (1.5, -2.0)),
        ("none", int | None, None),
        ("7", int | None, 7),
    ],
)
def test_values_parse_by_annotation_and_format_back(text, hint, value):
    parsed = flags.parse_value(text, hint)
    assert parsed == value and type(parsed) is type(value)
    if isinstance(value, tuple):
        assert all(type(a) is type(b) for a, b in zip(parsed, value))
    assert flags.parse_value(flags.format_value(parsed), hint) == value


@pytest.mark.parametrize(
    "text, hint, message",
    [
        ("2.5", int, "expected an int"),
        ("x", float, "expected a number"),
        ("maybe", bool, "expected true or false"),
        ("1,2,3", tuple[float, float], "expected 2 comma-separated values"),
        ("8,x", tuple[int, ...], "expected an int, got 'x'"),
    ],
)
def test_bad_values_are_clear_errors(text, hint, message):
    with pytest.raises(ValueError, match=message):
        flags.parse_value(text, hint)


def test_config_round_trips_through_json(tmp_path):
    import envs

    em_config = dataclasses.replace(TINY.em, gate_steps=None, hidden=(8, 4))
    config = dataclasses.replace(TINY, em=em_config, ppo=dataclasses.replace(TINY.ppo, value_clip_eps=math.inf))
    env = envs.make("lidar_nav", horizon=12, goal=(1.0, -1.0))
    run = runs.Run("lidar_nav", {"horizon": 12, "goal": (1.0, -1.0)}, runs.env_constants(env), 3, 7, 2, config)
    runs.write_run(str(tmp_path), run, created="now")
    back = runs.read_run(str(tmp_path))
    assert back.config == config and back.seeds == 3 and back.seed == 7 and back.checkpoint_every == 2
    assert runs.make_env(back.env, back.env_constants) == env


def test_broken_config_json_is_a_run_error(tmp_path):
    with pytest.raises(runs.RunError, match="has no config.json"):
        runs.read_run(str(tmp_path))
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(runs.RunError, match="cannot read"):
        runs.read_run(str(tmp_path))
    run = runs.Run("pendulum", {}, {}, 1, 0, 1, TrainConfig())
    data = run.to_json()
    data["config"]["em"]["no_such_setting"] = 1
    runs.write_json(str(tmp_path / "config.json"), data)
    with pytest.raises(runs.RunError, match=r"config.em has unknown setting\(s\) \['no_such_setting'\]"):
        runs.read_run(str(tmp_path))


def _metrics(num_seeds, length, offset=0.0):
    shape = (num_seeds, length)
    values = {name: np.full(shape, 0.1 + offset, np.float32) for name in Metrics._fields}
    values["env_steps"] = np.tile(np.arange(1, length + 1, dtype=np.int32) * 20, (num_seeds, 1))
    values["eval_return"] = np.arange(num_seeds * length, dtype=np.float32).reshape(shape) / 3
    return Metrics(**values)


def test_metrics_rows_are_exact_and_step_major(tmp_path):
    path = str(tmp_path / "metrics.csv")
    runs.start_metrics(path)
    runs.append_metrics(path, runs.metric_rows("tsr", 1, _metrics(2, 2)))
    rows = runs.read_metrics(path)
    assert list(rows[0]) == runs.metric_columns()
    assert runs.metric_columns()[:5] == ["method", "seed", "outer_step", "env_steps", "eval_return"]
    assert [(r["seed"], r["outer_step"]) for r in rows] == [("0", "1"), ("1", "1"), ("0", "2"), ("1", "2")]
    assert np.float32(rows[1]["eval_return"]) == np.float32(2) / np.float32(3)  # the shortest text reads back exactly
    assert runs.complete_through(rows, 2) == 2 and runs.complete_through(rows, 3) == 0


def _read(path):
    with open(path) as f:
        return f.read()


def test_torn_and_surplus_rows_are_dropped(tmp_path):
    path = str(tmp_path / "metrics.csv")
    runs.start_metrics(path)
    runs.append_metrics(path, runs.metric_rows("tsr", 1, _metrics(2, 3)))
    whole = _read(path)
    with open(path, "a") as f:
        f.write("tsr,0,4,80,1.")  # a crash in the middle of a row
    rows = runs.read_metrics(path)
    assert len(rows) == 6 and runs.complete_through(rows, 2) == 3
    assert runs.truncate_metrics(path, 3) == 0
    assert _read(path) == whole
    assert runs.truncate_metrics(path, 1) == 4
    assert [r["outer_step"] for r in runs.read_metrics(path)] == ["1", "1"]
    with open(path, "a") as f:
        f.write("tsr,0,2\n")
    with pytest.raises(runs.RunError, match="malformed row: tsr,0,2"):
        runs.read_metrics(path)


def test_a_metrics_file_without_the_fault_columns_reads_and_resumes(tmp_path):
    # A run folder written before num_dropped/num_gated existed: its rows read with
    # those cells empty, and truncating it (what a resume does) rewrites the header,
    # so the rows a resumed run appends match it.
    from embrl_jax.metrics import DREAMER_FIELDS

    assert set(DREAMER_FIELDS) <= set(runs.LATER_COLUMNS)  # run folders from before DreamerV3's losses read too
    path = str(tmp_path / "metrics.csv")
    old = [c for c in runs.metric_columns() if c not in runs.LATER_COLUMNS]
    with open(path, "w") as f:
        f.write(",".join(old) + "\n" + ",".join(["tsr", "0", "1", "20"] + ["0.5"] * (len(old) - 4)) + "\n")
    rows = runs.read_metrics(path)
    assert rows[0]["num_dropped"] == "" and rows[0]["eval_return"] == "0.5"
    runs.truncate_metrics(path, 1)
    runs.append_metrics(path, runs.metric_rows("tsr", 2, _metrics(1, 1)))
    assert [r["outer_step"] for r in runs.read_metrics(path)] == ["1", "2"]
    with open(path, "w") as f:
        f.write(",".join(old[:-1]) + "\n")
    with pytest.raises(runs.RunError, match="has columns"):
        runs.read_metrics(path)


def test_fault_warning_names_the_counts_and_first_step():
    clean = _metrics(2, 3)._replace(num_dropped=np.zeros((2, 3), np.int32), num_gated=np.zeros((2, 3), np.int32))
    assert driver.fault_warning(clean, 4) is None
    hit = clean._replace(num_gated=np.array([[0, 2, 0], [0, 0, 1]], np.int32))
    text = driver.fault_warning(hit, 4)
    assert "left out 0 non-finite batch trajectories and gated 3 outlying observations in outer steps 5-6" in text


def test_curve_is_a_real_plot(tmp_path):
    from matplotlib import image

    steps = np.arange(1, 6) * 100.0
    rng = np.random.default_rng(0)
    curves = [
        plots.Curve("p-embrl", "pendulum", steps, np.cumsum(rng.normal(1, 1, (4, 5)), axis=1)),
        plots.Curve("tsr", "pendulum", steps, np.cumsum(rng.normal(2, 1, (4, 5)), axis=1)),
        plots.Curve("or", "pendulum", steps[:1], rng.normal(0, 1, (1, 1))),
    ]
    path = str(tmp_path / "curve.png")
    plots.plot_curves(curves, path)
    pixels = image.imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 300 and pixels.shape[1] > 500
    assert len(np.unique(pixels.reshape(-1, pixels.shape[-1]), axis=0)) > 50  # lines, band, text: not one flat colour


def test_progress_line(capsys):
    import io

    stream = io.StringIO()
    bar = driver.Progress(10, 0, stream=stream)
    bar.update(5, -12.345)
    bar.update(10, 3.0)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and "5/10 outer steps" in lines[0] and "eval return -12.35" in lines[0]
    assert "ETA 0:00:00" in lines[1] and lines[1].startswith("[" + "#" * 24 + "]")


def test_em_and_ppo_fields_are_parseable():
    for cls in (TrainConfig, em.EMConfig, ppo.PPOConfig):
        import typing

        for name, hint in typing.get_type_hints(cls).items():
            assert dataclasses.is_dataclass(hint) or flags.supported(hint), f"{cls.__name__}.{name}: {hint}"


def test_every_flag_is_documented_in_its_config_docstring():
    # The flag help comes from the config classes' ``Attributes:`` sections only
    # (embrl_jax/config.py, DreamerConfig): every field must have an entry there.
    hints = {f.name: type(getattr(TrainConfig(), f.name)) for f in dataclasses.fields(TrainConfig)}
    missing = []
    for s in flags.settings():
        cls = TrainConfig if len(s.path) == 1 else hints[s.path[0]]
        text = flags._field_docs(cls).get(s.path[-1], "")
        if len(text) < 8:
            missing.append(".".join(s.path))
    assert not missing, f"settings without a description in their class's Attributes: {missing}"
    assert flags._field_docs(em.EMConfig)["num_particles"] == "PF particles N"
    assert flags._field_docs(ppo.PPOConfig)["gamma"] == "discount"
