"""bench/bench_modes.py end to end on one tiny scene with the 2D oracle (no model to load)."""

import json

from tests.bench_scripts import load_bench


def load_script():
    return load_bench("bench_modes")


def test_oracle_breakdown_and_json(tmp_path, capsys):
    bench = load_script()
    out = tmp_path / "modes.json"
    assert bench.main(["--split", "val", "--scenes", "miniroom:4", "--time", "day", "--frames", "3",
                       "--size", "96x72", "--modes", "2d", "--oracle-2d", "--breakdown", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ORACLE" in text and "false positives by kind" in text and "misses by class" in text
    doc = json.loads(out.read_text())
    run = doc["runs"][0]
    assert (run["scene"], run["time"]) == ("miniroom:4", "day")
    scores = run["modes"]["2d"]["result"]
    # the oracle's masks on three 96x72 frames (deterministic: no model) find 2 of the 20 objects
    assert (scores["TP"], scores["FP"], scores["FN"]) == (2, 0, 18)
    assert len(run["modes"]["2d"]["breakdown"]["misses"]) == scores["FN"]
    assert len(run["modes"]["2d"]["breakdown"]["false_positives"]) == scores["FP"]
    assert doc["means"]["day"]["2d"]["TP"] == scores["TP"]
