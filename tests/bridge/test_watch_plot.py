"""depth-watch plot: a recording that spans a daemon restart is drawn as one series per run."""
import csv
import json

import pytest

from bridge.watch import CSV_FIELDS, load_recording, main


def _records(vehicle, seqs, t0=0.0):
    return [{"vehicle": vehicle, "seq": s, "t_s": t0 + 0.1 * i, "depth_m": 2.0, "setpoint_m": 3.0,
             "u1_kg_s": 0.0, "u2_n": 1.0, "pwm_cmd": 10, "ballast_cmd": 0} for i, s in enumerate(seqs)]


def _write_jsonl(path, recs):
    with open(path, "w") as f:
        for r in recs:
            f.write(json.dumps({"kind": "telemetry", "key": f"auv/{r['vehicle']}/depth/telemetry",
                                "rx_wall_s": 0.0, "record": r}) + "\n")


def _write_csv(path, recs):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for r in recs:
            w.writerow([r.get(k, "") for k in CSV_FIELDS])


@pytest.mark.parametrize("fmt", ["jsonl", "csv"])
def test_a_restart_starts_a_new_run_and_other_vehicles_are_untouched(tmp_path, fmt):
    # auv1 runs, restarts (seq from 1 again, mission time from 0), runs again; auv2 interleaved once
    a1, a2 = _records("auv1", range(1, 31)), _records("auv1", range(1, 21))
    b = _records("auv2", range(1, 41))
    recs = a1[:15] + b[:20] + a1[15:] + a2 + b[20:]
    path = tmp_path / f"rec.{fmt}"
    (_write_jsonl if fmt == "jsonl" else _write_csv)(path, recs)
    runs = load_recording(str(path))
    assert set(runs) == {"auv1 run 1", "auv1 run 2", "auv2"}
    assert len(runs["auv1 run 1"]["t_s"]) == 30 and len(runs["auv1 run 2"]["t_s"]) == 20
    assert len(runs["auv2"]["t_s"]) == 40
    for d in runs.values():                       # mission time never steps back inside a run
        assert all(b > a for a, b in zip(d["t_s"], d["t_s"][1:]))


def test_plot_names_the_runs(tmp_path, capsys):
    path = tmp_path / "rec.jsonl"
    _write_jsonl(path, _records("auv1", range(1, 31)) + _records("auv1", range(1, 21)))
    out = tmp_path / "rec.png"
    assert main(["plot", str(path), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    assert "1 vehicle(s), 2 run(s), 50 records" in capsys.readouterr().out
