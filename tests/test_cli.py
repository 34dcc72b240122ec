"""The ``torchelbow`` command line: an end-to-end ``stretch`` run, a small ``paper`` sweep, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from torchelbow.app.cli import CLIError, main, parse_velocities
from torchelbow.app.outputs import read_csv_rows

SHORT = ["--profile", "physiological", "--ramp", "step", "--start-angle", "80", "--end-angle", "120",
         "--hold-before-s", "0.1", "--hold-after-s", "0.1", "--no-progress"]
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
    # float columns byte-stream split, without a dictionary (nearly all values distinct); trial with one
    chunk = pq.ParquetFile(out / "timeseries.parquet").metadata.row_group(0)
    encodings = {name: set(chunk.column(i).encodings) for i, name in enumerate(table.column_names)}
    assert "BYTE_STREAM_SPLIT" in encodings["angle_deg"] and not any("DICT" in e for e in encodings["angle_deg"])
    assert any("DICT" in e for e in encodings["trial"])

    for name in ("torque_angle.png", "torque_time.png", "excitation.png"):
        assert (out / name).stat().st_size > 10_000
    vd = read_csv_rows(out / "velocity_dependence.csv")
    assert [r["model"] for r in vd] == ["hybrid", "none"] and float(vd[0]["peak_reflex_torque_nm_slope_per_deg_s"]) > 0
    assert (out / "viscous.csv").is_file() and (out / "summary.txt").is_file() and (out / "analysis.json").is_file()


def _png_title(path) -> str:
    from PIL import Image

    with Image.open(path) as im:
        return im.text.get("Title", "")


@pytest.mark.parametrize("profile", ["published", "physiological"])
def test_paper_small_sweep_writes_the_paper_figures(tmp_path, capsys, profile):
    """Issue 12: the paper's figures, and every output records the profile it was made under."""
    out = tmp_path / "paper"
    short = [] if profile == "published" else ["--end-angle", "130"]  # published replays the 80–160° recording
    rc = main(["paper", "--profile", profile, "--velocities", "90", "--hold-before-s", "0.1", "--hold-after-s", "0.1",
               *short, "--no-progress", "--no-timeseries", "--dpi", "40", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    # 4 models × G = 1, 2, 3, the three Fig. 5 hybrid variants, reflexes off
    assert "simulated 16 trials in" in captured.out and "RMSE = " in captured.out
    source = "recorded robot trajectory" if profile == "published" else "smooth ramp"
    assert f"trajectories ({profile} profile): {source} at 90 °/s" in captured.out
    for name in ("fig3_reflex_torque.png", "fig4_excitation_BIClong_90.png", "fig5_hybrid_vs_mcpherson.png",
                 "robot_torque_angle.png"):
        assert (out / name).stat().st_size > 5_000, name
        assert f"{profile} profile" in _png_title(out / name), name
    rows = read_csv_rows(out / "summary.csv")
    assert len(rows) == 16 and {r["model"] for r in rows} == {"length", "velocity", "force", "hybrid", "none"}
    assert {r["profile"] for r in rows} == {profile}
    assert all(r["trajectory_source"].startswith("recorded:" if profile == "published" else "smooth") for r in rows)
    for r in rows:  # honest metrics: a reason, and no number to misread
        assert (r["reason"] != "") == (r["peak_reflex_torque_nm"] == ""), r
    if any(r["reason"] for r in rows):
        assert "have empty reflex metrics" in captured.out and "– = not reported" in (out / "summary.txt").read_text()
    info = json.loads((out / "analysis.json").read_text())
    assert info["profile"] == profile and info["settings"]["profile"] == profile
    assert [(v["gain"], v["threshold"]) for v in info["fig5_hybrid_variants"]] == [(1.0, 0.2), (1.0, 0.35), (2.0, 0.35)]
    assert (out / "summary.txt").read_text().startswith(f"Protocol profile: {profile}")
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
    (["--backend", "mujoco", "--compile", "step"], ["--compile step", "--backend mujoco"]),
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


# ------------------------------------------------------------------ the real entry point, in a subprocess
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import torch


def _entry_point() -> list[str]:
    script = Path(sys.executable).with_name("torchelbow")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "torchelbow.app.cli"]


def _run(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """``torchelbow ARGV`` as a user runs it. The timeout stands for "before any work": each bad-input
    case below is given a protocol that would take minutes to simulate."""
    return subprocess.run([*_entry_point(), *argv], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})


def _one_error_line(proc: subprocess.CompletedProcess, *words: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("torchelbow: error: "), proc.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


SHORT_PAPER = ["--ramp", "smooth", "--hold-before-s", "0.1", "--hold-after-s", "0.1", "--end-angle", "100",
               "--no-progress", "--no-timeseries", "--dpi", "40"]
MCPHERSON = str(Path(__file__).resolve().parents[1] / "assets" / "mcpherson2019_reflex_torque.csv")
TRAJ90 = str(Path(__file__).resolve().parents[1] / "assets" / "robot_trajectories" / "stretch_90_deg_s.csv")


def test_paper_without_90_skips_the_mcpherson_comparison(tmp_path):
    """Issue 11.3: the 90 °/s patient curve is not compared with a 20 °/s run."""
    proc = _run("paper", "--velocities", "10,20", *SHORT_PAPER, "--out", str(tmp_path / "p"), timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "RMSE" not in proc.stdout
    assert "McPherson et al. 2019 comparison skipped" in proc.stdout and "90 °/s" in proc.stdout
    assert not (tmp_path / "p" / "fig5_hybrid_vs_mcpherson.png").exists()
    info = json.loads((tmp_path / "p" / "analysis.json").read_text())
    assert info["hybrid_vs_mcpherson_rmse_nm"] is None and "90" in info["hybrid_vs_mcpherson_skipped"]


def test_a_run_replaces_a_folder_only_with_overwrite_and_leaves_nothing_stale(tmp_path):
    """Issue 11.5: a second run into an earlier run's folder is refused; with --overwrite the folder
    holds exactly the new run (no old parquet beside a new summary), listed in manifest.json."""
    out = tmp_path / "D"
    short = ["--model", "length", "--gain", "1", "--start-angle", "80", "--end-angle", "90", "--hold-before-s", "0.05",
             "--hold-after-s", "0.05", "--no-progress", "--no-figures", "--out", str(out)]
    first = _run("stretch", "--velocities", "30,60", *short, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["files"]) == {p.name for p in out.iterdir()} - {"manifest.json"}
    assert "timeseries.parquet" in manifest["files"]

    again = _run("stretch", "--velocities", "45", *short, "--no-timeseries")
    _one_error_line(again, str(out), "already holds a run", "--overwrite")
    assert json.loads((out / "manifest.json").read_text()) == manifest  # untouched

    second = _run("stretch", "--velocities", "45", *short, "--no-timeseries", "--overwrite", timeout=600)
    assert second.returncode == 0, second.stderr[-3000:]
    assert not (out / "timeseries.parquet").exists()
    rows = read_csv_rows(out / "summary.csv")
    assert [float(r["velocity_deg_s"]) for r in rows] == [45.0, 45.0]
    new = json.loads((out / "manifest.json").read_text())
    assert set(new["files"]) == {p.name for p in out.iterdir()} - {"manifest.json"}
    assert "--overwrite" in new["argv"]
    assert [p.name for p in tmp_path.iterdir()] == ["D"]  # no staging folder left behind


def test_a_folder_that_is_not_a_run_is_never_replaced(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "fit.json").write_text("{}")  # e.g. a stale fit.json of an older version, or the user's own file
    _one_error_line(_run("fit", "--reference", MCPHERSON, "--velocity", "90", "--out", str(mine), "--overwrite"),
                    str(mine), "not empty")
    _one_error_line(_run("stretch", "--out", str(mine)), str(mine), "not empty")
    assert [p.name for p in mine.iterdir()] == ["fit.json"]


def _default_sigint() -> None:
    """In the child, before exec: SIGINT back to its default. A process started in the background
    of a non-interactive shell (e.g. `bash .ci/run &`) inherits SIGINT ignored, and Python then
    never raises KeyboardInterrupt: the Ctrl-C tests would test nothing."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(*argv: str):
    proc = subprocess.Popen([*_entry_point(), *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=_default_sigint)
    err = bytearray()

    def pump():
        for chunk in iter(lambda: proc.stderr.read1(4096), b""):
            err.extend(chunk)

    t = threading.Thread(target=pump, daemon=True)
    t.start()
    return proc, err, t


def test_ctrl_c_ends_with_one_line_exit_130_and_no_output(tmp_path):
    """Issue 11.5: SIGINT during ``torchelbow paper`` (the full default sweep: minutes of work)."""
    out = tmp_path / "paper_out"
    proc, err, pump = _start("paper", "--out", str(out))
    deadline = time.monotonic() + 120
    while b"simulating" not in err and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert b"simulating" in err, bytes(err).decode(errors="replace")[-2000:]
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    pump.join(timeout=10)
    text = bytes(err).decode(errors="replace")
    lines = [ln for ln in text.replace("\r", "\n").splitlines() if ln.strip() and "simulating" not in ln]
    assert proc.returncode == 130, text[-3000:]
    assert lines == ["torchelbow: interrupted; nothing was written to the output folder"], text[-3000:]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def _a_file(tmp_path) -> Path:
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    return f


@pytest.mark.parametrize("command", ["stretch", "paper", "fit"])
def test_out_folder_checked_first(tmp_path, command):
    """Issue 11.6: an --out that cannot take the run fails in seconds with one line (the full default
    protocol would take minutes; today it fails at the end with a traceback)."""
    argv = {"stretch": ["stretch"], "paper": ["paper"],
            "fit": ["fit", "--reference", MCPHERSON, "--velocity", "90"]}[command]
    f = _a_file(tmp_path)
    _one_error_line(_run(*argv, "--out", str(f)), "--out", str(f), "existing file")
    if command == "stretch":
        _one_error_line(_run(*argv, "--out", str(f / "sub")), "--out", "is a file")
        _one_error_line(_run(*argv, "--out", "/proc/torchelbow-out"), "--out", "not writable")
    assert f.read_text() == "mine"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        _one_error_line(_run("stretch", "--out", str(ro / "run")), "--out", "not writable")
        _one_error_line(_run("stretch", "--out", str(ro)), "--out", "not writable")
    finally:
        ro.chmod(0o755)


DEVICES = ["foo", "mps", "meta"] + ([] if torch.cuda.is_available() else ["cuda"])


@pytest.mark.parametrize("device", DEVICES)
def test_bad_device_refused_before_work(tmp_path, device):
    """Issue 11.8: unknown, unavailable or unsupported devices: one line naming --device."""
    _one_error_line(_run("stretch", "--device", device, "--out", str(tmp_path / "o")), "--device", device)
    assert not (tmp_path / "o").exists()


def test_bad_device_refused_by_fit_and_in_process(tmp_path, capsys):
    _one_error_line(_run("fit", "--reference", MCPHERSON, "--velocity", "90", "--device", "foo",
                         "--out", str(tmp_path / "o")), "--device", "foo")
    for device in ("xpu", "cuda:99", ""):
        assert main(["paper", "--device", device, "--out", str(tmp_path / "o")]) == 2
        assert "--device" in capsys.readouterr().err


FIT = ["fit", "--reference", MCPHERSON, "--velocity", "90"]


@pytest.mark.parametrize("extra, words", [
    (["--initial", "gain=50"], ["--initial", "gain=50", "[0"]),
    (["--reflex-period-ms", "3"], ["--reflex-period-ms"]),
    (["--checkpoint-every", "0", "--compile", "step"], ["--checkpoint-every"]),
    (["--checkpoint-every", "50"], ["--checkpoint-every", "--compile aot", "forward mode"]),
    (["--start-angle", "160", "--end-angle", "80"], ["--start-angle", "--end-angle"]),
], ids=lambda v: " ".join(v) if isinstance(v, list) and v and v[0].startswith("--") else None)
def test_fit_options_refused_before_work(tmp_path, extra, words):
    """Issue 11.8: fit options refused by the library before the passive runs, with the option's name."""
    _one_error_line(_run(*FIT, *extra, "--out", str(tmp_path / "o")), *words)


@pytest.mark.parametrize("extra, words", [
    (["--initial", "speed=2"], ["--initial", "speed"]),
    (["--initial", "gain"], ["--initial", "NAME=VALUE"]),
    (["--iterations", "-1"], ["--iterations"]),
    (["--restarts", "0"], ["--restarts"]),
    (["--learning-rate", "0"], ["--learning-rate"]),
    (["--reference", MCPHERSON], ["--velocity", "--reference"]),
    (["--reference", MCPHERSON, "--velocity", "500"], ["--velocity", "500"]),
    (["--trajectory", TRAJ90, "--trajectory", TRAJ90], ["--trajectory", "one --trajectory per --reference"]),
    (["--trajectory", "/nonexistent/t.csv"], ["--trajectory", "/nonexistent/t.csv", "not found"]),
    (["--profile", "paper"], ["--profile", "invalid choice"]),
])
def test_more_fit_options_refused(tmp_path, capsys, extra, words):
    assert main([*FIT, *extra, "--no-progress", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchelbow: error: ") and err.count("\n") == 1, err
    for w in words:
        assert w in err, (w, err)


def test_reference_csv_errors_reach_the_user_in_one_line(tmp_path):
    """Issue 11.9: the reader's message (naming the file) reaches the user on one line."""
    binary = tmp_path / "curve.xlsx"
    binary.write_bytes(b"PK\x03\x04\x14\x00\x06\x00\x08\x00\x00\x00!\x00\xff\xfe\x00\x81")
    _one_error_line(_run("fit", "--reference", str(binary), "--velocity", "90", "--out", str(tmp_path / "o")),
                    str(binary))
    semi = tmp_path / "semi.csv"
    semi.write_text("angle_deg;torque_nm\n80;0,5\n100;1,5\n120;2,5\n")
    _one_error_line(_run("fit", "--reference", str(semi), "--velocity", "90", "--out", str(tmp_path / "o")),
                    str(semi))


def test_small_inputs_that_were_silently_ignored(tmp_path, capsys):
    """Issue 11.10: an empty velocity list ran the default nine; a gain for 'none' was ignored."""
    _one_error_line(_run("stretch", "--velocities", "", "--out", str(tmp_path / "o")), "--velocities")
    _one_error_line(_run("stretch", "--model", "none", "--gain", "3", "--out", str(tmp_path / "o")),
                    "--gain", "--model none")
    for argv, words in ((["paper", "--velocities", ""], ["--velocities"]),
                        (["stretch", "--velocities", "10,,20"], ["--velocities"]),
                        (["stretch", "--model", "none", "--threshold", "0.2"], ["--threshold", "--model none"])):
        assert main([*argv, "--no-progress", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert all(w in err for w in words), err
    assert not (tmp_path / "o").exists()


def test_post_simulation_phase_shows_progress(tmp_path):
    """Issue 11.10: after the simulation, the analysis / Parquet / figures phase shows a bar."""
    proc = _run("stretch", "--model", "length", "--gain", "1", "--velocities", "60", "--start-angle", "80",
                "--end-angle", "90", "--hold-before-s", "0.05", "--hold-after-s", "0.05",
                "--out", str(tmp_path / "o"), timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for phase in ("simulating 2 trials", "analysing", "drawing figures", "writing timeseries.parquet"):
        assert phase in proc.stderr, (phase, proc.stderr[-3000:])


def test_run_dir_is_all_or_nothing(tmp_path):
    """A run that fails (or is interrupted) while writing leaves the previous run as it was; a
    complete run replaces it in one rename, with a manifest of exactly its files."""
    from torchelbow.app.rundir import MANIFEST, OutDirError, RunDir, check_out_dir

    out = check_out_dir(tmp_path / "run")
    with RunDir(out, {"command": "torchelbow test"}) as run:
        (run.path / "a.csv").write_text("1")
        assert not out.exists()  # nothing visible before the run is complete
    assert json.loads((out / MANIFEST).read_text())["files"] == {"a.csv": 1}
    check_out_dir(out, overwrite=True)
    with pytest.raises(OutDirError, match="already holds a run"):
        check_out_dir(out)
    for exc in (KeyboardInterrupt, RuntimeError):
        with pytest.raises(exc):
            with RunDir(out, {"command": "torchelbow test"}) as run:
                (run.path / "b.parquet").write_text("half")
                raise exc()
        assert sorted(p.name for p in out.iterdir()) == ["a.csv", MANIFEST]
    assert [p.name for p in tmp_path.iterdir()] == ["run"]
    with RunDir(out, {"command": "torchelbow test"}) as run:
        (run.path / "c.csv").write_text("22")
    assert sorted(p.name for p in out.iterdir()) == ["c.csv", MANIFEST]
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


def test_stretch_with_reflexes_off_runs_on_its_defaults(tmp_path, capsys):
    """`--model none` without --gain/--threshold is the reflexes-off stretch (the default gain is not passed)."""
    out = tmp_path / "off"
    rc = main(["stretch", "--model", "none", "--velocities", "60", *SHORT, "--no-figures", "--no-timeseries",
               "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    rows = read_csv_rows(out / "summary.csv")
    assert [(r["model"], float(r["velocity_deg_s"])) for r in rows] == [("none", 60.0)]
    assert all(float(r[g]) == 0.0 for r in rows for g in ("gain_length", "gain_velocity", "gain_force"))


def test_torch_s_own_deprecation_warnings_are_not_passed_on(monkeypatch):
    """The CLI passes on every warning of a simulation (``torchelbow: warning: …``) but those that
    torch's own code raises about torch's own deprecated APIs (``--compile step`` made torch.jit
    say so once per graph): the user can do nothing about them. Everything else still reaches them."""
    import argparse
    import warnings

    from torchelbow.app import run as app_run
    from torchelbow.experiment import protocol

    def noisy_run_stretch(*args, **kwargs):
        warnings.warn_explicit("`torch.jit.script_method` is deprecated", DeprecationWarning, "_script.py", 365,
                               module="torch.jit._script")
        warnings.warn_explicit("a deprecation of ours", DeprecationWarning, "protocol.py", 1,
                               module="torchelbow.experiment.protocol")
        warnings.warn("3 of 4 rollouts left the joint range", UserWarning)
        return "result"

    monkeypatch.setattr(protocol, "run_stretch", noisy_run_stretch)
    args = argparse.Namespace(no_progress=True, compile="off", backend="torch")
    result, _, caught = app_run.simulate([], None, args, None, None, None)
    assert result == "result"
    assert caught == ["a deprecation of ours", "3 of 4 rollouts left the joint range"]
