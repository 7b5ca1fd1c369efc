"""metrics_frames.csv: the writer's columns come from the registry, and the report's reader reads
back exactly what was written (writer -> reader round trip)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from softennet.errors import DataError
from softennet.evaluation.frames_csv import (FRAMES_FILE, TABLE_COLUMNS, format_frame_table, frames_file_name,
                                             read_frame_rows, write_frame_table)
from softennet.metric_registry import FRAME_COLUMNS, FRAME_KEYS, LUMEN_COUNTS
from softennet.report.frame_metrics import KEY_COLUMNS, default_metric_stats, read_frame_table


def _rows():
    """Three frames: one with every value, one without depth ground truth, one of another sequence."""
    full = {"sequence": "S9", "index": 12, "abs_rel": 0.1, "sq_rel": 1 / 3, "rmse": 2.718281828459045,
            "rmse_log": 0.2, "a1": 0.75, "a2": 0.9, "a3": 1.0, "scale": 0.123456789012345678,
            "photometric": 0.046, "photometric_identity": 0.089,
            "lumen_tp": 40, "lumen_fp": 3, "lumen_fn": 5, "lumen_tn": 976}
    no_depth = {"sequence": "S9", "index": 13, **{k: None for k in FRAME_COLUMNS if k not in LUMEN_COUNTS},
                "lumen_tp": 0, "lumen_fp": 2, "lumen_fn": 0, "lumen_tn": 1022}
    other = {**full, "sequence": "S10", "index": 0, "abs_rel": 0.3, "photometric": float("nan")}
    return [full, no_depth, other]


def test_columns_come_from_the_registry_and_the_reader_agrees():
    assert TABLE_COLUMNS == (*FRAME_KEYS, *FRAME_COLUMNS) and KEY_COLUMNS == FRAME_KEYS == ("sequence", "index")
    assert set(LUMEN_COUNTS) <= set(TABLE_COLUMNS) and {"abs_rel", "a3", "scale", "photometric"} <= set(TABLE_COLUMNS)
    # every comparable metric's columns are in the table
    for stat in default_metric_stats().values():
        assert set(stat.aggregation.columns) <= set(TABLE_COLUMNS), stat.name
    assert frames_file_name() == FRAMES_FILE == "metrics_frames.csv"
    assert frames_file_name("val") == "metrics_frames_val.csv"
    assert frames_file_name("test", "last") == "metrics_frames_test_last.csv"


def test_round_trip_writer_to_the_report_reader(tmp_path):
    rows = _rows()
    path = write_frame_table(tmp_path / FRAMES_FILE, rows)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(TABLE_COLUMNS) and len(lines) == 4
    assert lines[2].startswith("S9,13,,,,,,,,,,,0,2,0,1022")  # empty cell = no value
    table = read_frame_table(path)
    assert table.frames == (("S9", 12), ("S9", 13), ("S10", 0)) and set(table.columns) == set(FRAME_COLUMNS)
    for name in FRAME_COLUMNS:
        want = np.array([np.nan if r[name] is None else r[name] for r in rows], dtype=np.float64)
        np.testing.assert_array_equal(table.column(name), want)  # floats round-trip exactly
    stats = default_metric_stats()
    assert stats["abs_rel"].table_value(table) == (rows[0]["abs_rel"] + 0.3) / 2
    assert stats["photometric"].table_value(table) == 0.046  # NaN and empty: no value
    assert stats["lumen_iou"].table_value(table) == 80 / (80 + 2 * 3 + 2 + 2 * 5)
    # and back into the values the writer was given
    back = read_frame_rows(path)
    assert back[:2] == rows[:2] and math.isnan(rows[2]["photometric"]) and back[2]["photometric"] is None
    assert isinstance(back[0]["lumen_tp"], int) and isinstance(back[0]["index"], int)


def test_bad_rows_and_files_are_errors_naming_them(tmp_path):
    with pytest.raises(ValueError, match=r"row 1: unknown columns \['iou'\]"):
        format_frame_table([{"sequence": "S1", "index": 0, "iou": 0.5}])
    with pytest.raises(ValueError, match="row 2: no index"):
        format_frame_table([{"sequence": "S1", "index": 0}, {"sequence": "S1"}])
    with pytest.raises(TypeError, match="row 1, column 'rmse': expected a number or None, got list"):
        format_frame_table([{"sequence": "S1", "index": 0, "rmse": [1.0]}])
    assert format_frame_table([]) == ",".join(TABLE_COLUMNS) + "\n"
    bad = tmp_path / "bad.csv"
    bad.write_text("sequence,index,rmse\nS1,0,high\n")
    with pytest.raises(DataError, match=r"bad.csv: row 1, column 'rmse': 'high' is not a number"):
        read_frame_rows(bad)
    bad.write_text("frame,rmse\n0,1.0\n")
    with pytest.raises(DataError, match="bad.csv: not a per-frame metrics table"):
        read_frame_rows(bad)
    with pytest.raises(DataError, match="cannot read"):
        read_frame_rows(tmp_path / "absent.csv")
