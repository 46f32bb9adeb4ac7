"""``sdprior eval-vectors``: the JSON layout, the table, and one-line errors (exit 2) for bad inputs."""

from __future__ import annotations

import json

import pytest
from vector_helpers import frames, seg

from cli.sdprior import main
from sdprior.vectors import write_vectors

GT = {"a": [("divider", seg(-20, 20)), ("boundary", seg(-20, 20, 10.0))], "b": [("ped_crossing", seg(0, 5, 3.0))]}
PRED = {"a": [("divider", seg(-20, 20, 0.2), 0.8), ("boundary", seg(-20, 20, 14.0), 0.6)], "b": []}


@pytest.fixture
def files(tmp_path):
    pred, gt = frames(PRED, GT)
    return write_vectors(tmp_path / "pred.parquet", pred), write_vectors(tmp_path / "gt.parquet", gt)


@pytest.mark.parametrize("protocol", ["maptr", "pmapnet", "pmapnet-fixed"])
def test_json_layout(files, capsys, protocol):
    assert main(["eval-vectors", *map(str, files), "--protocol", protocol, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["protocol"] == protocol
    assert list(result["ap"]) == ["divider", "ped_crossing", "boundary"]
    for values in result["ap"].values():
        assert list(values) == ["0.5", "1.0", "1.5"]
        assert all(v is None or 0.0 <= v <= 1.0 for v in values.values())
    assert result["ap"]["divider"] == {"0.5": 1.0, "1.0": 1.0, "1.5": 1.0}
    assert result["ap"]["ped_crossing"] == {"0.5": 0.0, "1.0": 0.0, "1.5": 0.0}  # GT only
    assert result["map"] == pytest.approx(1 / 3)  # the boundary is 4 m off: FP, its GT missed
    assert result["samples"] == 2 and result["range_m"] == [60.0, 30.0]


def test_table(files, capsys):
    assert main(["eval-vectors", *map(str, files), "--protocol", "pmapnet", "--range", "60x30"]) == 0
    out = capsys.readouterr().out
    assert "protocol: pmapnet" in out and "0.15 m/px" in out and "mAP: 33.33" in out


def test_subset_of_gt_is_scored_over_gt_with_a_note(tmp_path, capsys):
    pred, gt = frames({"a": PRED["a"]}, GT)
    args = [str(write_vectors(tmp_path / "p.parquet", pred)), str(write_vectors(tmp_path / "g.parquet", gt))]
    assert main(["eval-vectors", *args, "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["samples"] == 2
    assert "sdprior: warning: PRED covers 1 of GT's 2 samples" in captured.err


def _fails(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("sdprior: error: ") and err.count("\n") == 1 and message in err, err


def test_bad_inputs_are_one_line(tmp_path, capsys, files):
    pred, gt = map(str, files)
    extra, _ = frames({"a": [], "x": [], "y": [("divider", seg(0, 1), 0.5)]}, GT)
    _fails(capsys, ["eval-vectors", str(write_vectors(tmp_path / "e.parquet", extra)), gt], "2 sample id(s) of PRED")
    _fails(capsys, ["eval-vectors", gt, gt], "missing column(s) score")  # GT has no score: not a PRED
    text = tmp_path / "t.parquet"
    text.write_text("not parquet")
    _fails(capsys, ["eval-vectors", str(text), gt], "not a Parquet file")
    _fails(capsys, ["eval-vectors", pred, str(tmp_path / "none.parquet")], "not found")
    _fails(capsys, ["eval-vectors", pred, gt, "--protocol", "hdmapnet"], "invalid choice")
    _fails(capsys, ["eval-vectors", pred, gt, "--range", "60"], "--range")
    _fails(capsys, ["eval-vectors", pred, gt, "--res", "0.15"], "--res")
