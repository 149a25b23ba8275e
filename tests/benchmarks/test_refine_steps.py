"""The refine-steps benchmark's summary over trained runs: spread of the runs and paired differences."""

from __future__ import annotations

import re

import pytest

from tests.fixtures.benchmark_scripts import load_benchmark

bench = load_benchmark("refine_steps")


def test_training_noise_pairs_each_run_with_itself(capsys: pytest.CaptureFixture[str]) -> None:
    # three runs a setting moves by -0.5, -0.3 and -0.1 PDMS: paired -0.3 +- 0.2, where the runs'
    # own PDMS range is 4.0 (70 .. 74); L2 is unchanged in every run
    means = {
        0: {"PDMS": [70.0, 74.0, 72.0], "uniad/L2@3s": [1.5, 1.4, 1.6]},
        1: {"PDMS": [69.5, 73.7, 71.9], "uniad/L2@3s": [1.5, 1.4, 1.6]},
    }
    bench.training_noise(means, [0, 1])
    out = capsys.readouterr().out
    assert "over 3 trained runs" in out
    assert "PDMS  72.000 ± 2.000 [ 70.000,  74.000]" in out  # the first setting's spread over the runs
    paired = re.search(
        r"PDMS paired per run ([-+.\d]+) ± ([.\d]+) \(range of 0 over the runs: ([.\d]+)\)", out
    )
    assert paired is not None
    assert float(paired.group(1)) == pytest.approx(-0.3)
    assert float(paired.group(2)) == pytest.approx(0.2)
    assert float(paired.group(3)) == pytest.approx(4.0)
    assert "uniad/L2@3s paired per run +0.000 ± 0.000" in out
