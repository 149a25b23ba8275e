"""The conversion benchmark's ratios: medians over the turns, and each turn's own pair."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fixtures.benchmark_scripts import load_benchmark

bench = load_benchmark("convert")

# seconds of each configuration's timed run per turn: the machine is slow in turn 1 for the two
# one-process runs only, so that the medians of 1w and of bare come from different turns
TIMED = {"1w": [10.0, 14.0, 12.0], "2w": [6.0, 8.0, 7.5], "bare": [8.0, 12.0, 9.0]}
FRAMES = 120


def _fake_measure(calls: list[tuple[str, bool]]):
    turns = {(name, sample): 0 for name in bench.CONFIGURATIONS for sample in (False, True)}
    names = {spec: name for name, spec in bench.CONFIGURATIONS.items()}

    def measure(kind, source, src, out, workers, size, sample):
        name = names[(kind, workers)]
        k = turns[(name, sample)]
        turns[(name, sample)] += 1
        calls.append((name, sample))
        seconds = TIMED[name][k] * (1.1 if sample else 1.0)
        result = {"frames": FRAMES, "seconds": seconds, "cpu": seconds, "load": 0.5, "base_pss_mib": 50.0}
        if sample:
            result.update(peak_rss_mib=100.0 + k, peak_pss_mib=80.0 + k, processes=workers)
        return result

    return measure


def test_paired_ratios_come_from_each_turn_and_medians_from_all(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[str, bool]] = []
    monkeypatch.setattr(bench, "measure", _fake_measure(calls))
    runs, paired, turns = bench.median_runs(3, "navsim", Path("src"), Path("out"), (512, 256))

    # the configurations take turns, timed then sampled, in every turn
    turn = [(n, False) for n in bench.CONFIGURATIONS] + [(n, True) for n in bench.CONFIGURATIONS]
    assert calls == turn * 3
    # each turn's 1w/bare is 10/8... as rates: 0.8, 0.857, 0.75 -> median 0.8
    assert paired["1w/bare"] == pytest.approx(0.8)
    # 2w/1w per turn: 10/6, 14/8, 12/7.5 -> median 1.667
    assert paired["2w/1w"] == pytest.approx(10.0 / 6.0)
    assert turns["1w/bare"] == pytest.approx([0.8, 12.0 / 14.0, 0.75])
    assert turns["2w/1w"] == pytest.approx([10.0 / 6.0, 1.75, 1.6])
    assert bench.turns_text(turns) == (
        "    per turn: 1w/bare 0.80 0.86 0.75 (range 0.11); 2w/1w 1.67 1.75 1.60 (range 0.15)"
    )
    # every configuration's median is its turn-2 run, and turn 2's ratios (0.75, 1.60) are the
    # outlying ones: the ratios of the medians are not the paired ones
    assert runs["1w"]["seconds"] == 12.0 and runs["2w"]["seconds"] == 7.5 and runs["bare"]["seconds"] == 9.0
    assert runs["bare"]["seconds"] / runs["1w"]["seconds"] == pytest.approx(0.75)
    # memory comes from the sampled runs only, and their seconds are kept apart
    assert runs["1w"]["peak_pss_mib"] == 81.0
    assert runs["1w"]["sampled_seconds"] == pytest.approx(12.0 * 1.1)


def test_row_text_prints_the_paired_ratios() -> None:
    one = {
        "frames": 120,
        "seconds": 12.0,
        "cpu": 12.0,
        "load": 0.5,
        "peak_pss_mib": 80.0,
        "peak_rss_mib": 100.0,
        "sampled_seconds": 13.0,
    }
    two = dict(one, seconds=7.5, cpu=14.0, peak_pss_mib=90.0, sampled_seconds=10.0)
    bare = dict(one, seconds=9.0, cpu=9.0)
    row = bench.row_text("navsim", one, two, bare, {"1w/bare": 0.8, "2w/1w": 1.667}, 7.9)
    cells = row.split("|")
    assert cells[2].split() == ["0.75", "1.60", "1.30"]  # 1w/bare, 2w/1w, sampled from the medians
    assert cells[3].split() == ["0.80", "1.67"]  # the paired ones
    # CPU s: 1w, 2w, bare, bare/1w by CPU, the cores one worker used, and the bound two workers had:
    # 2 cores run 14 CPU s in no less than 7 s, against one worker's 12 s wall
    assert cells[4].split() == ["12.00", "14.00", "9.00", "0.75", "1.00", "1.71"]
    one_threaded = dict(one, cpu=15.0)  # one worker's threads kept a quarter of the second core busy
    row = bench.row_text("navsim", one_threaded, two, bare, {"1w/bare": 0.8, "2w/1w": 1.667}, 7.9)
    cells = row.split("|")
    assert cells[4].split()[4:] == ["1.25", "1.71"]  # the bound is set by the wall, not the CPU, of 1w
    assert len(cells) == len(bench.HEADER.split("|"))
