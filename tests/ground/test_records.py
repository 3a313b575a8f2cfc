"""A batch's records as a table: flat columns, every key any record has, CSV and Parquet that read
back to the same values, and a clear refusal of what cannot be written."""

import csv
import gzip
import itertools
import json
import shutil
import subprocess
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from ground.records import RecordsError, flatten, table, write
from tests.zenoh_procs import CMPC

RECORDS = [
    {"encounter": 0, "controller": "cmpc", "params": {"task": "transit", "i1_speed_m_s": 1.5}, "nmac": False,
     "time_to_goal_s": 3.25, "trail": [1, 2]},
    {"encounter": 0, "controller": "none", "params": {"task": "transit", "i1_speed_m_s": 1.5, "i2_speed_m_s": 0.5},
     "nmac": True, "time_to_goal_s": None},
]


def test_nested_keys_are_joined_and_every_key_any_record_has_is_a_column():
    assert flatten({"a": {"b": {"c": 1}}, "l": [1, 2]}) == {"a.b.c": 1, "l": "[1, 2]"}
    columns, rows = table(RECORDS)
    assert columns == ["encounter", "controller", "params.task", "params.i1_speed_m_s", "nmac", "time_to_goal_s",
                       "trail", "params.i2_speed_m_s"]
    assert "params.i2_speed_m_s" not in rows[0] and rows[1]["params.i2_speed_m_s"] == 0.5


def test_csv_and_parquet_read_back_to_the_records(tmp_path):
    write(RECORDS, "csv", tmp_path / "r.csv")
    with open(tmp_path / "r.csv", newline="") as f:
        got = list(csv.DictReader(f))
    assert got[0]["params.i2_speed_m_s"] == "" and got[1]["params.i2_speed_m_s"] == "0.5"
    assert [g["nmac"] for g in got] == ["False", "True"]
    write(RECORDS, "parquet", tmp_path / "r.parquet")
    t = pq.read_table(tmp_path / "r.parquet").to_pylist()
    assert t[0]["time_to_goal_s"] == 3.25 and t[1]["time_to_goal_s"] is None and t[0]["params.i2_speed_m_s"] is None
    assert [r["nmac"] for r in t] == [False, True] and t[1]["params.i2_speed_m_s"] == 0.5
    write(RECORDS, "jsonl", tmp_path / "r.jsonl")
    assert [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()] == RECORDS


def test_what_cannot_be_written_is_refused_with_the_reason(tmp_path):
    with pytest.raises(RecordsError, match="parquet writes a file"):
        write(RECORDS, "parquet", None)
    with pytest.raises(RecordsError, match="one of jsonl, csv, parquet"):
        write(RECORDS, "xlsx", None)
    for fmt in ("csv", "parquet"):
        with pytest.raises(RecordsError, match="No such file or directory"):
            write(RECORDS, fmt, tmp_path / "missing" / f"r.{fmt}")


def test_a_column_of_mixed_kinds_is_written_as_text(tmp_path):
    edited = [{"k": 1, "note": True}, {"k": 2, "note": "by hand"}, {"k": 3, "note": None}]
    write(edited, "parquet", tmp_path / "r.parquet")
    assert pq.read_table(tmp_path / "r.parquet").to_pylist() == [{"k": 1, "note": "true"}, {"k": 2, "note": "by hand"},
                                                                 {"k": 3, "note": None}]


@pytest.mark.integration
def test_a_campaigns_records_as_parquet_from_the_command_line(tmp_path):
    published = Path(__file__).resolve().parents[2] / "docs" / "campaign"
    shutil.copy(published / "plan.json", tmp_path / "plan.json")
    with gzip.open(published / "runs.jsonl.gz", "rt") as f:
        (tmp_path / "runs.jsonl").write_text("".join(itertools.islice(f, 11 * 3)))
    out = subprocess.run([*CMPC, "campaign", "records", str(tmp_path), "--format", "parquet", "--out",
                          str(tmp_path / "r.parquet")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    t = pq.read_table(tmp_path / "r.parquet")
    assert t.num_rows > 0 and {"encounter", "controller", "params.task", "nmac", "min_separation_m"} <= set(
        t.column_names)
    bad = subprocess.run([*CMPC, "campaign", "records", str(tmp_path), "--format", "parquet"], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2 and "give --out FILE" in bad.stderr


@pytest.mark.integration
def test_a_studys_records_as_csv_and_a_directory_without_records_refused(tmp_path):
    runs = [{"scenario": "headon", "controller": "cmpc", "contingency": "constant-velocity", "profile": "ours",
             "seed": s, "metrics": {"collided": False, "min_separation_m": 0.7 + s}} for s in (0, 1)]
    (tmp_path / "runs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in runs) + '{"cut sh')
    out = subprocess.run([*CMPC, "scenario", "records", str(tmp_path), "--format", "csv"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    rows = list(csv.DictReader(out.stdout.splitlines()))
    assert [r["metrics.min_separation_m"] for r in rows] == ["0.7", "1.7"]  # the cut line left out
    none = subprocess.run([*CMPC, "scenario", "records", str(tmp_path / "nothing")], capture_output=True, text=True,
                          timeout=120)
    assert none.returncode != 0 and "no runs.jsonl" in none.stderr
