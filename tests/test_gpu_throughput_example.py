"""hwysim/benchmarks/gpu_throughput.py, the prepared device check, run on the CPU with the small preset."""
from __future__ import annotations

import json

import pytest

from hwysim.benchmarks import gpu_throughput

pytest.importorskip("torch")


def test_runs_on_the_cpu_and_reports_every_worker_count(tmp_path, capsys):
    script = gpu_throughput
    out = tmp_path / "gt"
    result = script.main(["--device", "cpu", "--preset", "small", "--workers", "0,1", "--steps", "3",
                          "--batch", "32", "--episodes", "2", "--steps-per-episode", "700", "--out", str(out)])
    assert result["device"] == "cpu" and result["preset"] == "small" and result["batch"] == 32
    assert result["model_step_samples_per_s"]["fp32"] > 0
    assert [run["workers"] for run in result["end_to_end"]] == [0, 1]
    for run in result["end_to_end"]:
        assert run["samples_per_s"] > 0 and len(run["segment_samples_per_s"]) >= 1
    printed = capsys.readouterr().out
    written = json.loads((out / "gpu_throughput.json").read_text())
    assert written == json.loads(printed[printed.rindex('{\n "device"'):])  # the JSON it prints last
    # a second call reuses the dataset and replaces its own run folders
    again = script.main(["--device", "cpu", "--preset", "small", "--workers", "0", "--steps", "3",
                         "--batch", "32", "--episodes", "2", "--steps-per-episode", "700", "--out", str(out)])
    assert len(again["end_to_end"]) == 1


@pytest.mark.parametrize("argv", [["--workers", "a,b"], ["--workers", "-1"], ["--steps", "2"],
                                  ["--batch", "1"]])
def test_bad_arguments_exit_2_with_a_message(argv, capsys):
    script = gpu_throughput
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--device", "cpu", *argv])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert any(flag in error for flag in ("--workers", "--steps", "--batch"))
