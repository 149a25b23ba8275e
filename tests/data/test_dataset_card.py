"""The dataset card every unified dataset carries, and the frames table's split column."""

from __future__ import annotations

import glob
import shutil
from pathlib import Path

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dawn_data.card import ALL_ROWS, to_yaml
from dawn_data.convert import ConvertOptions, convert
from dawn_data.dataset import Dataset
from dawn_data.merge import merge
from dawn_data.validate import validate
from dawn_data.windows import build_index

yaml = pytest.importorskip("yaml")


def card_header(root: Path) -> dict:
    text = (root / "README.md").read_text(encoding="utf-8")
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n")[1])


def config_rows(root: Path, config: dict) -> pl.DataFrame:
    """What `datasets` reads for a config: the Parquet files its data_files patterns match."""
    [files] = config["data_files"]
    assert files["split"] == ALL_ROWS
    paths = sorted(glob.glob(str(root / files["path"])))
    assert paths, files
    return pl.from_arrow(pq.read_table(paths))


@pytest.fixture()
def dataset(pattern_source, tmp_path) -> Path:
    convert("pattern", pattern_source, tmp_path / "ds", options=ConvertOptions(width=160, height=96))
    return tmp_path / "ds"


def test_card_configs_read_every_table(dataset):
    ds = Dataset(dataset)
    header = card_header(dataset)
    configs = {c["config_name"]: c for c in header["configs"]}
    assert set(configs) == {"frames", "logs"}  # no window index yet
    assert configs["frames"].get("default") is True
    frames = config_rows(dataset, configs["frames"])
    assert frames.equals(ds.frames())
    assert config_rows(dataset, configs["logs"])["log_id"].to_list() == ds.log_ids

    build_index(ds, 4, 12, 1)
    configs = {c["config_name"]: c for c in card_header(dataset)["configs"]}
    assert set(configs) == {"frames", "logs", "windows"}
    assert config_rows(dataset, configs["windows"]).equals(ds.windows(4, 12, 1))

    build_index(ds, 2, 4, 2)  # a second index: each gets a config, "windows" stays the default one
    configs = {c["config_name"]: c for c in card_header(dataset)["configs"]}
    assert set(configs) == {"frames", "logs", "windows", "windows-h4-f12-s1", "windows-h2-f4-s2"}
    assert configs["windows"]["data_files"][0]["path"] == "index/windows-h4-f12-s1.parquet"
    assert config_rows(dataset, configs["windows-h2-f4-s2"]).equals(ds.windows(2, 4, 2))
    assert validate(dataset) == []
    body = (dataset / "README.md").read_text()
    assert "3 logs" in body and "pattern" in body and "index/windows-h2-f4-s2.parquet" in body


def test_validate_reports_a_missing_or_stale_card(dataset):
    build_index(Dataset(dataset), 4, 12, 1)
    text = (dataset / "README.md").read_text()
    (dataset / "README.md").write_text(text.replace("windows-h4-f12-s1", "windows-h9-f9-s9"))
    assert any("README.md" in p and "windows" in p for p in validate(dataset))
    (dataset / "README.md").unlink()
    assert any("README.md: missing" in p for p in validate(dataset))


def test_split_column_follows_the_log(dataset, tmp_path):
    frames = Dataset(dataset).frames()
    logs = Dataset(dataset).logs
    expected = dict(zip(logs["log_id"], logs["split"]))
    assert frames["split"].to_list() == [expected[lid] for lid in frames["log_id"]]
    assert set(expected.values()) == {"train", "val"}

    # --split overrides the source's split in both tables.
    convert(
        "pattern", dataset.parent / "pattern_src", tmp_path / "test", options=ConvertOptions(split="test")
    )
    assert set(Dataset(tmp_path / "test").frames()["split"]) == {"test"}

    # A merged dataset keeps the column; validate notices a frame whose split disagrees with its log.
    merged = tmp_path / "merged"
    merge([dataset], merged)
    assert Dataset(merged).frames()["split"].to_list() == frames["split"].to_list()
    broken = tmp_path / "broken"
    shutil.copytree(merged, broken)
    path = broken / "data" / "frames-00000.parquet"
    table = pq.read_table(path)
    table = table.set_column(1, table.schema.field("split"), pa.array(["val"] * table.num_rows, pa.string()))
    pq.write_table(table, path)
    problems = validate(broken)
    assert any("log log-a: frames say split ['val']" in p for p in problems), problems


def test_yaml_writer_round_trips():
    value = {
        "tags": ["a", 'quote"d', "colon: yes"],
        "configs": [
            {"config_name": "x", "data_files": [{"split": "all", "path": "d/*.parquet"}], "default": True}
        ],
        "n": 3,
    }
    assert yaml.safe_load(to_yaml(value)) == value
