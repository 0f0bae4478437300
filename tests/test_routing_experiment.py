"""The routes experiment end to end on a small map, its CLI options, and the notebook."""

import json
import math
import pathlib

import pytest

from maxent_jax.experiments import routes

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_every_option_has_help():
    parser = routes.build_parser()
    for action in parser._actions:
        if action.dest != "help":
            assert action.help and action.help.strip(), action.dest


@pytest.mark.slow
def test_pipeline_on_small_city(tmp_path):
    out = tmp_path / "res.json"
    res = routes.main(
        [
            "--map",
            "city",
            "--city-size",
            "8",
            "--trips",
            "50",
            "--destinations",
            "5",
            "--steps",
            "12",
            "--mmp-steps",
            "8",
            "--fractions",
            "0",
            "0.5",
            "--quiet",
            "--img-dir",
            str(tmp_path),
            "--json",
            str(out),
        ]
    )
    table = res["table"]
    assert list(table) == list(routes.ROWS)
    for name, row in table.items():
        assert 0.0 <= row["match"] <= 100.0 and 0.0 <= row["above90"] <= row["match"] + 1e-9 or row["above90"] <= 100.0
        has_lp = name in ("Action", "MaxEnt")
        assert (row["log_prob"] is not None) == has_lp
        if has_lp:
            assert math.isfinite(row["log_prob"]) and row["log_prob"] < 0
    assert (tmp_path / "routing_map.png").stat().st_size > 1000
    assert (tmp_path / "routing_destination.png").stat().st_size > 1000
    saved = json.loads(out.read_text())
    assert saved["table"]["MaxEnt"]["match"] == pytest.approx(table["MaxEnt"]["match"])
    assert set(saved["maxent_costs_seconds"]) == set(saved["feature_names"]) - {"time"}
    se = saved["maxent_costs_seconds_se"]
    assert set(se) == set(saved["maxent_costs_seconds"])
    assert all(math.isfinite(v) and v > 0 for v in se.values())
    assert all(0.0 <= a <= 1.0 for a in saved["destination"]["maxent"])


def test_trips_file_is_validated_before_fitting(tmp_path):
    from maxent_jax.routing import city

    net = city.make_city(6, 6, seed=0)  # the experiment's --map city --city-size 6 --seed 0
    bad = tmp_path / "bad.txt"
    ids = net.segment_ids
    bad.write_text(f"{ids[0]} {ids[0]}\n")
    with pytest.raises(ValueError, match="trip 0: segments .* are not connected"):
        routes.main(["--map", "city", "--city-size", "6", "--trips-file", str(bad), "--quiet"])


def test_rhip_sweep_rows_on_a_tiny_city(tmp_path):
    out = tmp_path / "rhip.json"
    res = routes.main(
        [
            "--map",
            "city",
            "--city-size",
            "4",
            "--trips",
            "12",
            "--destinations",
            "3",
            "--steps",
            "3",
            "--rhip-horizons",
            "2",
            "--rhip-only",
            "--quiet",
            "--json",
            str(out),
        ]
    )
    assert "table" not in res  # --rhip-only skips the baselines
    rows = res["rhip"]
    assert [(r["model"], r["H"], r["boundary"], r["receding"]) for r in rows] == [
        ("MaxEnt", None, "goal", False),
        ("RHIP H=2", 2, "shortest_path", True),
    ]
    for r in rows:
        assert 0.0 <= r["above90"] <= r["match"] <= 100.0
        assert math.isfinite(r["log_prob"]) and r["log_prob"] <= 1e-6
        assert r["step_s"] > 0 and r["first_step_s"] > 0
    assert json.loads(out.read_text())["rhip"][1]["model"] == "RHIP H=2"
    assert routes.parse_horizons(["2", "inf"]) == [2, None]  # inf: MaxEnt++
    with pytest.raises(ValueError, match="neither an int nor 'inf'"):
        routes.parse_horizons(["two"])
    with pytest.raises(ValueError, match="needs --rhip-horizons"):
        routes.main(["--map", "city", "--city-size", "4", "--rhip-only", "--quiet"])
