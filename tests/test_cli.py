"""The ``torchelbow`` command line: an end-to-end ``stretch`` run, a small ``paper`` sweep, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torchelbow.app.cli import CLIError, main, parse_velocities
from torchelbow.app.outputs import read_csv_rows

SHORT = ["--start-angle", "80", "--end-angle", "120", "--hold-before-s", "0.1", "--hold-after-s", "0.1",
         "--no-progress"]
REQUIRED_SUMMARY = ["model", "gain_length", "gain_velocity", "gain_force", "threshold_length", "threshold_velocity",
                    "threshold_force", "velocity_deg_s", "peak_reflex_torque_nm", "angle_at_peak_deg",
                    "onset_angle_deg", "reflex_stiffness_nm_per_deg", "shape_after_peak", "saturated"]


def test_stretch_end_to_end(tmp_path, capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    out = tmp_path / "run"
    rc = main(["stretch", "--model", "hybrid", "--gain", "2", "--threshold", "0.1", "--velocities", "60,90",
               *SHORT, "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "simulated 4 trials in" in captured.out and "figures in" in captured.out

    rows = read_csv_rows(out / "summary.csv")
    assert set(REQUIRED_SUMMARY) <= set(rows[0])
    assert [(r["model"], float(r["velocity_deg_s"])) for r in rows] == [
        ("hybrid", 60.0), ("hybrid", 90.0), ("none", 60.0), ("none", 90.0)]
    hybrid = rows[:2]
    assert all(float(r["gain_length"]) == 2.0 and float(r["threshold_velocity"]) == 0.1 for r in hybrid)
    assert float(hybrid[1]["peak_reflex_torque_nm"]) > float(hybrid[0]["peak_reflex_torque_nm"]) > 1.0
    assert all(r["shape_after_peak"] in ("rising", "plateau", "decline") for r in hybrid)
    assert all(r["saturated"] == "false" for r in rows)
    assert all(r["shape_after_peak"] == "none" and r["onset_angle_deg"] == "nan" for r in rows[2:])

    table = pq.read_table(out / "timeseries.parquet")
    cols = set(table.column_names)
    assert {"trial", "time_s", "angle_deg", "velocity_deg_s", "exo_torque_nm", "reflex_torque_nm"} <= cols
    for m in ("TRIlong", "BIClong", "BRA"):
        assert {f"{m}_length_m", f"{m}_velocity_m_s", f"{m}_force_n", f"{m}_excitation", f"{m}_activation"} <= cols
    trial = table.column("trial").to_numpy()
    assert sorted(set(trial.tolist())) == [0, 1, 2, 3]
    # only valid steps: 60 °/s lasts 0.1 + 40/60 + 0.1 s, 90 °/s 0.1 + 40/90 + 0.1 s (2 ms steps, both ends)
    n60, n90 = (math.ceil((0.2 + 40.0 / v) / 0.002 - 1e-9) + 1 for v in (60.0, 90.0))
    assert np.bincount(trial).tolist() == [n60, n90, n60, n90]
    for c in table.column_names:
        if c not in ("trial", "on_ramp"):
            assert np.isfinite(table.column(c).to_numpy()).all(), c
    assert (table.column("BIClong_force_n").to_numpy() >= 0).all()  # tension

    for name in ("torque_angle.png", "torque_time.png", "excitation.png"):
        assert (out / name).stat().st_size > 10_000
    vd = read_csv_rows(out / "velocity_dependence.csv")
    assert [r["model"] for r in vd] == ["hybrid", "none"] and float(vd[0]["peak_reflex_torque_nm_slope_per_deg_s"]) > 0
    assert (out / "viscous.csv").is_file() and (out / "summary.txt").is_file() and (out / "analysis.json").is_file()


def test_paper_small_sweep_writes_the_paper_figures(tmp_path, capsys):
    out = tmp_path / "paper"
    rc = main(["paper", "--velocities", "90", "--hold-before-s", "0.1", "--hold-after-s", "0.1", "--no-progress",
               "--no-timeseries", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "simulated 14 trials in" in captured.out and "RMSE = " in captured.out
    for name in ("torque_angle.png", "reflex_torque_angle.png", "torque_time_G3.png", "excitation_BIClong_90.png",
                 "hybrid_vs_mcpherson.png"):
        assert (out / name).stat().st_size > 10_000, name
    rows = read_csv_rows(out / "summary.csv")
    assert len(rows) == 14 and {r["model"] for r in rows} == {"length", "velocity", "force", "hybrid", "none"}
    assert not (out / "timeseries.parquet").exists()


def test_stretch_with_recorded_trajectory(tmp_path, capsys):
    csv = tmp_path / "traj.csv"
    csv.write_text("# a recorded stretch\ntime_s,angle_deg\n0,80\n0.1,80\n0.5,110\n0.6,110\n")
    rc = main(["stretch", "--model", "length", "--gain", "2", "--threshold", "0.1", "--trajectory", str(csv),
               "--no-progress", "--no-figures", "--out", str(tmp_path / "o")])
    assert rc == 0, capsys.readouterr().err
    rows = read_csv_rows(tmp_path / "o" / "summary.csv")
    assert [r["model"] for r in rows] == ["length", "none"]
    assert float(rows[0]["velocity_deg_s"]) == pytest.approx(75.0)  # mean speed while moving
    assert float(rows[0]["peak_reflex_torque_nm"]) > 0.5


def test_parse_velocities():
    assert parse_velocities("10:90:10") == [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0]
    assert parse_velocities("10,30,90") == [10.0, 30.0, 90.0]
    assert parse_velocities("0.1:0.3:0.1") == [0.1, 0.2, 0.3]
    assert parse_velocities("45") == [45.0]
    for bad in ("abc", "10:90", "10:90:0", "90:10:10", "10,10", ""):
        with pytest.raises(CLIError, match="--velocities"):
            parse_velocities(bad)


def _traj(tmp_path, text: str) -> str:
    p = tmp_path / "t.csv"
    p.write_text(text)
    return str(p)


BAD = [
    (["--velocities", "0"], ["--velocities", "(0, 180"]),
    (["--velocities", "10,200"], ["--velocities", "200", "180"]),
    (["--velocities", "-10:20:10"], ["--velocities"]),
    (["--velocities", "fast"], ["--velocities"]),
    (["--threshold", "1.5"], ["--threshold", "[0, 1]"]),
    (["--threshold-velocity", "-0.1"], ["--threshold-velocity", "[0, 1]"]),
    (["--gain", "-1"], ["--gain", "≥ 0"]),
    (["--gain-force", "nan"], ["--gain-force", "finite"]),
    (["--start-angle", "30"], ["--start-angle", "joint range"]),
    (["--end-angle", "190"], ["--end-angle", "joint range"]),
    (["--start-angle", "120", "--end-angle", "100"], ["--start-angle", "--end-angle"]),
    (["--reflex-muscles", "BIClong,DELT1"], ["--reflex-muscles", "DELT1", "BRA"]),
    (["--normalizers", "paper", "--reflex-muscles", "BRA"], ["--normalizers"]),
    (["--reflex-delay-ms", "500"], ["--reflex-delay-ms", "[0, 0.2] s"]),
    (["--reflex-period-ms", "3"], ["--reflex-period-ms", "0.002 s"]),
    (["--torque-limit-nm", "0"], ["--torque-limit-nm", "> 0"]),
    (["--backend", "mujoco", "--dtype", "float32"], ["--backend mujoco", "float64"]),
    (["--device", "warp-drive"], ["--device"]),
    (["--model", "spastic"], ["--model", "invalid choice"]),
    (["--velocities", "90", "--trajectory", "TRAJ:time_s,angle_deg\n0,80\n1,100\n"], ["--trajectory", "--velocities"]),
    (["--trajectory", "TRAJ:time_s,angle\n0,80\n1,100\n"], ["--trajectory", "missing column", "angle_deg"]),
    (["--trajectory", "TRAJ:time_s,angle_deg\n0,80\n1,100\n0.5,120\n"], ["--trajectory", "time_s", "increasing"]),
    (["--trajectory", "TRAJ:time_s,angle_deg\n0,80\n0.5,nan\n1,100\n"], ["--trajectory", "NaN"]),
    (["--trajectory", "TRAJ:time_s,angle_deg\n0,80\n1,200\n"], ["--trajectory", "joint range"]),
    (["--trajectory", "/nonexistent/traj.csv"], ["--trajectory", "not found"]),
]


@pytest.mark.parametrize("extra, words", BAD, ids=[" ".join(e)[:40] for e, _ in BAD])
def test_bad_input_exits_2_naming_the_parameter(tmp_path, capsys, extra, words):
    extra = [_traj(tmp_path, e[5:]) if e.startswith("TRAJ:") else e for e in extra]
    rc = main(["stretch", "--no-progress", "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err
    assert rc == 2
    assert "torchelbow: error:" in err and "Traceback" not in err
    for w in words:
        assert w in err, (w, err)
    assert not (tmp_path / "o" / "summary.csv").exists()


def test_paper_rejects_bad_velocity(tmp_path, capsys):
    assert main(["paper", "--velocities", "10,500", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "--velocities" in capsys.readouterr().err


def test_help_exits_0(capsys):
    assert main(["--help"]) == 0
    assert "stretch" in capsys.readouterr().out
    assert main([]) == 2  # a command is required
