"""The `embrl` command: task listing and one-line errors with exit code 2."""

import pytest

from embrl_jax import cli


def test_envs_lists_every_task(capsys):
    import envs

    assert cli.main(["envs"]) == 0
    out = capsys.readouterr().out
    for name in envs.names():
        assert name in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--env", "nope"], "unknown task 'nope'; known tasks: pendulum"),
        (["train", "--method", "dreamer"], "unknown method 'dreamer'"),
        (["train", "--seeds", "0"], "--seeds must be positive"),
        (["train", "--outer-steps", "-1"], "--outer-steps must be positive"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, argv, message):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_unknown_flag_exits_2(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["train", "--bogus"])
    assert info.value.code == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
