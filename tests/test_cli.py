"""CLI smoke tests: every command runs, and bad input gives one error line, exit 2, no traceback."""
from __future__ import annotations

import json
import math

import pytest

from helpers import assert_one_line_error, hwysim


def test_help_lists_the_commands():
    result = hwysim("--help")
    assert result.returncode == 0
    for command in ("collect", "stats", "simulate", "bench", "track"):
        assert command in result.stdout


def test_track_summary_of_builtins():
    for name in ("train", "eval"):
        result = hwysim("track", name)
        assert result.returncode == 0, result.stderr
        assert "reference lap" in result.stdout and "zones" in result.stdout


def test_simulate_json_summary():
    result = hwysim("simulate", "--envs", "2", "--density", "20", "--steps", "200", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["envs"] == 2 and summary["steps"] == 200
    assert summary["traffic_collisions"] == 0
    assert summary["vehicles_per_env"] > 50


@pytest.mark.parametrize("text, fragment", [
    ("name = 'x'\nlanes = [\n", "TOML"),  # syntax error
    ("name = 'x'\nlanes = 3\nlane_width_m = 3.75\n[[segment]]\nkind = 'straight'\nlength_m = 100.0\n"
     "[[zone]]\nstart_m = 0.0\nlimit_kmh = 80\n", "clos"),  # a single straight does not close
    ("name = 'x'\nlanes = 0\n", "lanes"),
])
def test_bad_track_toml_is_one_error_line(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    result = hwysim("track", str(path))
    assert_one_line_error(result, str(path.name))
    assert fragment.lower() in result.stderr.lower()


def test_unknown_track():
    assert_one_line_error(hwysim("simulate", "--track", "nowhere", "--steps", "1"), "nowhere")


@pytest.mark.parametrize("args, fragment", [
    (("--density", "70"), "density"),
    (("--density", "-1"), "density"),
    (("--envs", "0"), "envs"),
    (("--steps", "0"), "steps"),
    (("--envs", "two"), "envs"),
])
def test_simulate_bad_arguments(args, fragment):
    assert_one_line_error(hwysim("simulate", *args), fragment)


@pytest.mark.slow
def test_bench_quick_json_has_the_keys():
    result = hwysim("bench", "--quick", "--json", threads=None, timeout=600)  # threads as a user runs it
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for key in ("sim_vehicle_updates_per_s", "sim_env_steps_per_s", "compile_cold_s", "compile_cached_s",
                "traffic_collisions_per_1e6_vehicle_steps", "collect_samples_per_s", "dataset_bytes_per_sample",
                "raster_images_per_s_per_core", "expert_ego_fault_collisions_per_episode",
                "expert_collisions_per_episode", "expert_overtakes_per_episode", "expert_rightmost_lane_share",
                "expert_mean_abs_speed_diff_mps", "loader_samples_per_s_per_worker",
                "train_samples_per_s_small_cpu", "train_samples_per_s_paper_cpu", "eval_policy_decisions_per_s_small",
                "eval_episodes_per_min_expert", "rrd_logging_overhead_fraction",
                "rrd_logging_overhead_fraction_expert", "train_step_ms_total_small_cpu",
                "train_step_ms_backward_torso_small_cpu", "eval_decision_ms_total_small",
                "eval_decision_ms_forward_small"):
        assert key in figures and math.isfinite(figures[key]), key
    from planner.precision import cpu_has_native_bf16

    for key in ("train_samples_per_s_small_cpu_bf16", "train_samples_per_s_paper_cpu_bf16"):
        assert (key in figures and math.isfinite(figures[key])) == cpu_has_native_bf16(), key
    assert figures["sim_vehicle_updates_per_s"] > 0 and figures["collect_samples_per_s"] > 0
    from hwysim.benchmarks.kernels import STAGES

    for name in (*STAGES, "sum_of_kernels", "full_step", "dispatch", "observation"):  # the per-kernel table
        assert figures[f"sim_ns_per_vehicle_{name}"] >= 0.0, name
    from hwysim.benchmarks.host import HOST_KEYS

    for key in HOST_KEYS:  # the host's phase at the start, before the planner's keys and at the end
        for suffix in ("", "_planner", "_end"):
            assert figures[key + suffix] > 0.0, key + suffix
    assert figures["host_cpu_model"] and figures["host_cpus"] >= 1  # what the run ran on
    assert figures["host_cpu_native_bf16"] == cpu_has_native_bf16() and figures["torch_version"]
