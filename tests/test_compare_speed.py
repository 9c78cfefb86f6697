"""hwysim.benchmarks.compare_speed: every hwysim row in one short run, the libraries that do not import
skipped by name, and the ratios to EnvPool computed from the rows of the same run."""
from __future__ import annotations

import pytest

from hwysim.benchmarks.compare_speed import main, ratios


def test_ratios_are_hwysim_over_envpool_of_the_same_run():
    results = {"hwysim_64_envs": {"env_steps_per_s": 40_000.0, "vehicle_updates_per_s": 1e7},
               "hwysim_256_envs": {"skipped": "not installed (gymnasium)"},
               "hwysim_sim_64x51_one_step_calls": {"env_steps_per_s": 1e5, "vehicle_updates_per_s": 2.4e7},
               "envpool_64_envs_2_threads": {"env_steps_per_s": 8_000.0, "vehicle_updates_per_s": 2.04e6}}
    assert ratios(results) == pytest.approx({"hwysim_64_envs_over_envpool_env_steps_per_s": 5.0,
                                             "hwysim_sim_64x51_one_step_calls_over_envpool_vehicle_updates_per_s":
                                                 2.4e7 / 2.04e6})
    assert ratios({"envpool_64_envs_2_threads": {"skipped": "not installed (envpool)"}}) == {}


def test_one_short_run_measures_hwysim_and_names_what_is_missing(capsys):
    pytest.importorskip("gymnasium")
    results = main(["--seconds", "0.05"])
    for name in ("hwysim_64_envs", "hwysim_256_envs", "hwysim_sim_64x51_one_step_calls"):
        assert results[name]["env_steps_per_s"] > 0 and results[name]["vehicle_updates_per_s"] > 0, name
    assert results["hwysim_sim_64x51_one_step_calls"]["vehicles"] == pytest.approx(51, abs=1)
    for name, row in results.items():
        if name.startswith(("envpool", "highway_env")) and "skipped" in row:
            assert row["skipped"].startswith("not installed (")
    assert "hwysim_sim_64x51_one_step_calls {" in capsys.readouterr().out


def test_rounds_give_each_rounds_ratios_and_their_median():
    rounds = [{"hwysim_64_envs": {"env_steps_per_s": rate}, "envpool_64_envs_2_threads": {"env_steps_per_s": 1e3}}
              for rate in (9e3, 12e3, 10e3)]
    from hwysim.benchmarks.compare_speed import median_ratios

    assert median_ratios(rounds) == {"hwysim_64_envs_over_envpool_env_steps_per_s": (10.0, 9.0, 12.0)}


def test_two_short_rounds_print_the_median(capsys):
    pytest.importorskip("gymnasium")
    results = main(["--seconds", "0.05", "--rounds", "2"])
    assert len(results["rounds"]) == 2 and "ratios_median" in results
    assert "round 1 hwysim_256_envs {" in capsys.readouterr().out


def test_rounds_must_be_positive():
    with pytest.raises(SystemExit):
        main(["--rounds", "0"])
