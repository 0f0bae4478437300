"""Tests for the ``maxent-jax`` command line (maxent_jax.cli)."""

import subprocess
import sys
import types

import pytest

from maxent_jax import cli

ALL = ("gridworld", "routes", "intersection", "highway", "sweep")


def test_subcommand_table_names_every_experiment():
    assert tuple(cli.SUBCOMMANDS) == ALL
    assert cli.SUBCOMMANDS["gridworld"][0] == "maxent_jax.demo"
    assert cli.SUBCOMMANDS["sweep"][0] == "maxent_jax.experiments.sweep"
    for name in ("routes", "intersection", "highway"):
        assert cli.SUBCOMMANDS[name][0] == f"maxent_jax.experiments.{name}"


def test_help_lists_all_subcommands(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in ALL:
        assert name in out
    assert "usage: maxent-jax" in out


def test_no_arguments_prints_help_and_fails(capsys):
    assert cli.main([]) == 2
    assert "subcommands" in capsys.readouterr().out


def test_unknown_subcommand_exits_2(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["frobnicate"])
    assert e.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_dispatch_forwards_the_rest_of_argv(monkeypatch):
    seen = {}
    fake = types.ModuleType("fake_experiment")

    def main(argv):
        seen["argv"] = list(argv)
        return 3

    fake.main = main
    monkeypatch.setitem(sys.modules, "fake_experiment", fake)
    monkeypatch.setitem(cli.SUBCOMMANDS, "sweep", ("fake_experiment", "x"))
    # --help after the subcommand belongs to the subcommand, not to maxent-jax
    assert cli.main(["sweep", "--steps", "5", "--help"]) == 3
    assert seen["argv"] == ["--steps", "5", "--help"]


def test_missing_module_gives_a_clear_error(monkeypatch):
    monkeypatch.setitem(cli.SUBCOMMANDS, "routes", ("maxent_jax.experiments.no_such_module", "x"))
    with pytest.raises(SystemExit) as e:
        cli.main(["routes"])
    msg = str(e.value.code)
    assert "maxent-jax routes" in msg and "no_such_module" in msg and "not available" in msg


def test_module_without_main_is_reported(monkeypatch):
    fake = types.ModuleType("fake_no_main")
    monkeypatch.setitem(sys.modules, "fake_no_main", fake)
    monkeypatch.setitem(cli.SUBCOMMANDS, "highway", ("fake_no_main", "x"))
    with pytest.raises(SystemExit) as e:
        cli.main(["highway"])
    assert "no main(argv)" in str(e.value.code)


def test_sweep_subcommand_help_explains_its_options(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["sweep", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--learning-rates", "--l2", "--temperatures", "--seeds", "--steps", "--out"):
        assert opt in out


def test_module_entry_point_runs_in_a_fresh_process():
    proc = subprocess.run(
        [sys.executable, "-m", "maxent_jax.cli", "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    for name in ALL:
        assert name in proc.stdout


def test_sweep_subcommand_runs_end_to_end(tmp_path, capsys):
    import csv

    out, table, ckpt = tmp_path / "s.png", tmp_path / "t.csv", tmp_path / "f.npz"
    rc = cli.main(
        [
            "sweep",
            "--size",
            "3",
            "--horizon",
            "4",
            "--demos",
            "10",
            "--steps",
            "3",
            "--learning-rates",
            "0.05",
            "0.1",
            "--l2",
            "0",
            "--no-progress",
            "--out",
            str(out),
            "--csv",
            str(table),
            "--checkpoint",
            str(ckpt),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "sweep: 2 fits of 3 steps" in text and "best by held-out log-likelihood" in text
    assert out.read_bytes()[:4] == b"\x89PNG"
    rows = list(csv.DictReader(open(table)))
    assert [float(r["learning_rate"]) for r in rows] == [0.05, 0.1]
    from maxent_jax.checkpoint import load_checkpoint

    saved = load_checkpoint(ckpt)
    assert saved.step == 3 and saved.history.loss.shape == (2, 3)
    assert saved.metadata["learning_rate"] == [0.05, 0.1]


@pytest.mark.parametrize("name", ["gridworld", "routes", "intersection", "highway"])
def test_every_experiment_subcommand_explains_its_options(name, capsys):
    """The real modules are wired in: ``maxent-jax NAME --help`` reaches their own parser."""
    with pytest.raises(SystemExit) as e:
        cli.main([name, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: maxent-jax {name}")
    assert "--" in out  # it lists options


BAD_ARGUMENTS = [
    ("gridworld", ["--size", "0"], "--size"),
    ("gridworld", ["--size", "1"], "--size"),
    ("gridworld", ["--demos", "-3"], "--demos"),
    ("gridworld", ["--slip", "1.5"], "--slip"),
    ("gridworld", ["--lr", "nan"], "--lr"),
    ("sweep", ["--size", "0"], "--size"),
    ("sweep", ["--steps", "0"], "--steps"),
    ("sweep", ["--temperatures", "1", "-1"], "--temperatures"),
    ("sweep", ["--l2", "-0.1"], "--l2"),
    ("intersection", ["--runs", "-1"], "--runs"),
    ("intersection", ["--view-1", "0"], "--view-1"),
    ("routes", ["--temperature", "15", "5"], "--temperature"),
    ("routes", ["--sigma", "0.6", "0.2"], "--sigma"),
    ("routes", ["--trips", "0"], "--trips"),
    ("routes", ["--test-fraction", "1"], "--test-fraction"),
    ("highway", ["--discount", "0"], "--discount"),
    ("highway", ["--train-episodes", "-2"], "--train-episodes"),
]


@pytest.mark.parametrize("name, args, option", BAD_ARGUMENTS)
def test_out_of_range_arguments_give_a_usage_error_and_exit_2(name, args, option, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([name, *args])
    assert e.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert lines[0].startswith(f"usage: maxent-jax {name}")
    assert lines[-1].startswith(f"maxent-jax {name}: error: argument {option}"), err
    assert "Traceback" not in err


def test_out_of_range_argument_in_a_fresh_process_exits_2_without_traceback():
    proc = subprocess.run(
        [sys.executable, "-m", "maxent_jax.cli", "gridworld", "--size", "0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == ("maxent-jax gridworld: error: argument --size: must be >= 1, got 0")


@pytest.mark.parametrize("name", ALL)
def test_every_subcommand_help_shows_the_defaults(name, capsys):
    import re

    with pytest.raises(SystemExit):
        cli.main([name, "--help"])
    out = capsys.readouterr().out
    options = [m for m in re.findall(r"^  (-\S+)", out, flags=re.M) if m not in ("-h", "-h,")]
    assert len(options) >= 3
    assert out.count("(default") >= len(options), out
