"""Virtual-patient cohorts (issue 14): config validation, sampling, per-trial muscle scales,
deterministic resumable sharded datasets, the Ray backend, the reader."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from statistics import NormalDist

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from torchelbow.cohort import CohortConfigError, DatasetError, generate, load_config, parse_config
from torchelbow.cohort.config import default_config_path
from torchelbow.cohort.distributions import Categorical, TruncatedNormal, parse_distribution, sample, uniform_stream
from torchelbow.cohort.distributions import Bounds
from torchelbow.cohort.reader import CohortDataset, CohortIterableDataset, read_cohort
from torchelbow.cohort.sampling import sample_patients, shard_ranges
from torchelbow.sim.plant import ElbowPlant

MUSCLES = ("TRIlong", "TRIlat", "TRImed", "BIClong", "BICshort", "BRA")

# a short protocol: 2 velocities, a 20° stretch, short holds — a few hundred steps per trial
SMALL = {
    "seed": 11,
    "protocol": {"profile": {"dist": "categorical", "values": ["physiological", "published"]},
                 "start_deg": 80.0, "end_deg": 100.0, "velocities_deg_s": [45.0, 90.0],
                 "hold_before_s": 0.06, "hold_after_s": 0.04},
    "reflex": {"model": {"dist": "categorical", "values": ["hybrid", "velocity", "none"]},
               "gain": {"dist": "uniform", "low": 1.0, "high": 3.0},
               "threshold": {"dist": "truncated_normal", "mean": 0.1, "std": 0.1, "low": 0.0, "high": 0.3},
               "delay_ms": {"dist": "uniform", "low": 0.0, "high": 40.0}},
    "muscles": {"strength": {"flexors": {"dist": "log_uniform", "low": 0.5, "high": 1.5}},
                "passive": {"flexors": {"dist": "uniform", "low": 0.5, "high": 2.0}}},
}
N, SHARDS = 4, 2


def _write(path: Path, cfg: dict) -> Path:
    path.write_text(json.dumps(cfg))
    return path


def _cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "torchelbow.app.cli", "cohort", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


def _snapshot(root: Path) -> dict[str, tuple[int, bytes]]:
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


@pytest.fixture(scope="module")
def small_config(tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("cfg") / "small.json", SMALL)


@pytest.fixture(scope="module")
def dataset(small_config, tmp_path_factory) -> Path:
    """The reference dataset, written through the real entry point."""
    out = tmp_path_factory.mktemp("ds") / "D"
    r = _cli("--config", str(small_config), "--n", str(N), "--shards", str(SHARDS), "--out", str(out))
    assert r.returncode == 0, r.stderr
    (out.parent / "stderr.txt").write_text(r.stderr)  # for test_progress_bar_counts_patients
    return out


def test_progress_bar_counts_patients(dataset):
    """A long run shows progress: a bar over the patients of the run, the per-shard lines above it."""
    err = (dataset.parent / "stderr.txt").read_text()
    assert f"cohort: 100%" in err and f"{N}/{N}" in err and "patient" in err, err
    assert all(f"torchelbow cohort: shard {i + 1}/{SHARDS} written" in err for i in range(SHARDS)), err


# ------------------------------------------------------------------------------------------ config
def test_default_config_is_valid_and_documented():
    cfg = load_config(None)
    assert cfg.source == str(default_config_path())
    assert cfg.protocol.velocities_deg_s == (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)
    text = default_config_path().read_text()
    for key in ("reflex.gain", "reflex.threshold", "reflex.delay_ms", "muscles.strength", "muscles.passive",
                "protocol.start_deg"):
        assert key in text, f"the default cohort does not say where {key} comes from"
    assert "A " in text and "C " in text  # assumptions and citations are marked


@pytest.mark.parametrize("patch, field", [
    ({"reflex": {"gain": {"dist": "gamma", "low": 1, "high": 2}}}, "reflex.gain.dist"),
    ({"reflex": {"gain": {"dist": "uniform", "low": -1.0, "high": 2.0}}}, "reflex.gain.low"),
    ({"reflex": {"gain": -0.5}}, "reflex.gain"),
    ({"reflex": {"threshold": {"dist": "uniform", "low": 0.2, "high": 1.2}}}, "reflex.threshold.high"),
    ({"reflex": {"threshold": {"dist": "normal", "mean": 0.2, "std": 0.1}}}, "reflex.threshold"),
    ({"reflex": {"delay_ms": {"dist": "uniform", "low": 10.0, "high": 250.0}}}, "reflex.delay_ms.high"),
    ({"reflex": {"model": "spastic"}}, "reflex.model"),
    ({"reflex": {"per_muscle_delay": True, "delay_ms": "profile"}}, "reflex.per_muscle_delay"),
    ({"reflex": {"per_muscle_delay": 1}}, "reflex.per_muscle_delay"),
    ({"reflex": {"muscles": ["BIClong", "BRA"]}}, "reflex.muscles"),  # the published profile's normalisers
    ({"reflex": {"gain": {"dist": "uniform", "low": 2.0, "high": 1.0}}}, "reflex.gain.low"),
    ({"muscles": {"strength": {"flexors": 0.0}}}, "muscles.strength.flexors"),
    ({"muscles": {"strength": {"biceps": 1.0}}}, "muscles.strength.biceps"),
    ({"muscles": {"passive": {"flexors": {"dist": "log_uniform", "low": 0.0, "high": 1.0}}}}, "muscles.passive.flexors"),
    ({"protocol": {"velocities_deg_s": [10.0, 400.0]}}, "protocol.velocities_deg_s[1]"),
    ({"protocol": {"start_deg": 170.0}}, "protocol.start_deg"),
    ({"protocol": {"profile": "textbook"}}, "protocol.profile"),
    ({"simulation": {"timeseries_period_ms": 3.0}}, "simulation.timeseries_period_ms"),
    ({"simulation": {"dtype": "float16"}}, "simulation.dtype"),
    ({"simulation": {"compile": "aot"}}, "simulation.compile = 'aot' is not for cohorts"),
    ({"simulation": {"compile": "fast"}}, "simulation.compile must be true, false or one of ['step', 'scan']"),
    ({"reflex": {"gains": 1.0}}, "reflex: unknown field"),
    ({"seed": -3}, "seed"),
])
def test_bad_config_is_refused_naming_the_field(patch, field):
    cfg = json.loads(json.dumps(SMALL))
    for section, values in patch.items():
        if isinstance(values, dict) and isinstance(cfg.get(section), dict):
            cfg[section] = {**cfg[section], **values}
        else:
            cfg[section] = values
    with pytest.raises(CohortConfigError) as exc:
        parse_config(cfg)
    assert field in str(exc.value)


def test_config_hash_ignores_name_and_changes_with_content():
    a = parse_config(SMALL)
    b = parse_config({**SMALL, "name": "renamed", "description": "x"})
    c = parse_config({**SMALL, "seed": 12})
    assert a.hash == b.hash != c.hash


def _main(capsys, *args: str) -> tuple[int, str, str]:
    """The command in this process (the same code as the console script, without a new interpreter)."""
    from torchelbow.app.cli import main

    code = main(["cohort", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_bad_input_before_any_work(small_config, tmp_path, capsys):
    # each refused with exit 2 and one line naming the option / field, before any simulation
    bad_cfg = _write(tmp_path / "bad.json", {**SMALL, "reflex": {**SMALL["reflex"], "threshold": 1.5}})
    r = _cli("--config", str(bad_cfg), "--n", "4", "--out", str(tmp_path / "a"))  # through a real process once
    assert r.returncode == 2 and "reflex.threshold" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "a").exists()
    cases = [
        (("--config", str(small_config), "--n", "0", "--out", str(tmp_path / "b")), "--n"),
        (("--config", str(small_config), "--n", "4", "--shards", "9", "--out", str(tmp_path / "c")), "--shards"),
        (("--config", str(small_config), "--n", "4", "--shard", "2/2", "--out", str(tmp_path / "d")), "--shard"),
        (("--config", str(small_config), "--n", "4", "--shard", "1/2", "--shards", "3", "--out", str(tmp_path / "f")),
         "--shards"),
        (("--config", str(tmp_path / "missing.toml"), "--n", "4", "--out", str(tmp_path / "e")), "--config"),
        (("--config", str(small_config), "--n", "4", "--address", "auto", "--out", str(tmp_path / "g")), "--address"),
    ]
    if not torch.cuda.is_available():
        cases.append((("--config", str(small_config), "--n", "4", "--device", "cuda", "--out", str(tmp_path / "h")),
                      "--device"))
    for args, name in cases:
        code, _, err = _main(capsys, *args)
        assert code == 2, (args, err)
        assert name in err and len(err.strip().splitlines()) == 1, err
        assert not any((tmp_path / args[-1]).rglob("*.parquet"))
    (tmp_path / "notes.txt").write_text("mine")
    code, _, err = _main(capsys, "--config", str(small_config), "--n", "4", "--out", str(tmp_path))
    assert code == 2 and "not empty" in err and (tmp_path / "notes.txt").read_text() == "mine"
    code, _, err = _main(capsys, "--config", str(small_config), "--n", "4", "--out", str(tmp_path / "notes.txt"))
    assert code == 2 and "not a folder" in err


# ------------------------------------------------------------------------------------------ sampling
def test_sampling_is_per_patient_index():
    cfg = parse_config(SMALL)
    a, b = sample_patients(cfg, 5, MUSCLES), sample_patients(cfg, 12, MUSCLES)
    for name in ("start_deg", "delay_ms", "force_scale", "passive_scale"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name)[:5])
    np.testing.assert_array_equal(a.model, b.model[:5])
    np.testing.assert_array_equal(a.reflex["gain_velocity"], b.reflex["gain_velocity"][:5])
    # a different distribution for one parameter leaves the others' draws alone
    other = parse_config({**SMALL, "reflex": {**SMALL["reflex"], "delay_ms": 30.0}})
    c = sample_patients(other, 5, MUSCLES)
    np.testing.assert_array_equal(a.force_scale, c.force_scale)
    assert (c.delay_ms == 30.0).all() and not (a.delay_ms == 30.0).all()
    # the model decides which feedback types carry G and λ (the paper's presets)
    for j in range(12):
        g = {k: b.reflex[k][j] for k in b.reflex}
        model = b.model[j]
        assert (g["gain_length"] > 0).all() == (model == "hybrid")
        assert (g["gain_velocity"] > 0).all() == (model in ("hybrid", "velocity"))
        assert (g["gain_force"] == 0).all()
    # strength of the flexors only; the extensors keep the model's F0
    flex = [MUSCLES.index(m) for m in ("BIClong", "BICshort", "BRA")]
    assert (b.force_scale[:, :3] == 1.0).all() and (b.force_scale[:, flex] >= 0.5).all()


def test_distributions_against_their_analytic_moments():
    u = uniform_stream(3, "x", 40000)
    tn = parse_distribution({"dist": "truncated_normal", "mean": 0.1, "std": 0.2, "low": 0.0, "high": 0.4},
                            "t", bounds=Bounds(0.0, 1.0))
    assert isinstance(tn, TruncatedNormal)
    x = sample(tn, u)
    nd = NormalDist()
    a, b = (0.0 - 0.1) / 0.2, (0.4 - 0.1) / 0.2
    z = nd.cdf(b) - nd.cdf(a)
    mean = 0.1 + 0.2 * (nd.pdf(a) - nd.pdf(b)) / z  # the truncated normal's mean
    var = 0.04 * (1 + (a * nd.pdf(a) - b * nd.pdf(b)) / z - ((nd.pdf(a) - nd.pdf(b)) / z) ** 2)
    assert x.min() >= 0.0 and x.max() <= 0.4
    assert abs(x.mean() - mean) < 4 * math.sqrt(var / x.size)
    lu = sample(parse_distribution({"dist": "log_uniform", "low": 0.5, "high": 2.0}, "s", bounds=Bounds(0, 10, True)), u)
    # log of a log-uniform is uniform: mean of log = (log 0.5 + log 2) / 2 = 0, sd (log 4)/sqrt(12)
    assert abs(np.log(lu).mean()) < 4 * math.log(4) / math.sqrt(12 * u.size)
    cat = parse_distribution({"dist": "categorical", "values": ["a", "b", "c"], "weights": [1, 2, 1]}, "m",
                             choices=("a", "b", "c"))
    assert isinstance(cat, Categorical)
    counts = {k: int((sample(cat, u) == k).sum()) for k in "abc"}
    for k, p in zip("abc", (0.25, 0.5, 0.25)):
        assert abs(counts[k] / u.size - p) < 4 * math.sqrt(p * (1 - p) / u.size)


def test_shard_ranges_cover_every_patient_once():
    for n, k in ((4, 2), (7, 3), (100, 7), (5, 5)):
        r = shard_ranges(n, k)
        assert r[0][0] == 0 and r[-1][1] == n and all(a[1] == b[0] for a, b in zip(r, r[1:]))
        assert max(b - a for a, b in r) - min(b - a for a, b in r) <= 1
    with pytest.raises(ValueError, match="--shards"):
        shard_ranges(3, 4)


# ------------------------------------------------------------------------------------------ plant
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_per_trial_muscle_scales(dtype):
    plant = ElbowPlant(gravity=False, dtype=dtype)
    B = 3
    state = plant.initial_state(q=torch.tensor([0.6, 1.0, 1.4], dtype=dtype), qdot=torch.tensor([-1.0, 0.5, 2.0],
                                dtype=dtype), act=torch.tensor([0.0, 0.3, 0.8], dtype=dtype).unsqueeze(1).expand(B, 6))
    ones = torch.ones(B, 6, dtype=dtype)
    base = plant.observe(state)
    same = plant.with_muscle_scales(ones, ones).observe(state)
    assert torch.equal(base.muscle_force, same.muscle_force)
    force = ones.clone()
    force[1] = 2.0
    passive = ones.clone()
    passive[0] = 3.0
    scaled = plant.with_muscle_scales(force, passive).observe(state)
    # E2: active part x force_scale, passive part x passive_scale; the parts from a relaxed copy of the state
    relaxed = plant.observe(state._replace(act=torch.zeros_like(state.act))).muscle_force
    active = base.muscle_force - relaxed
    tol = dict(rtol=1e-6 if dtype == torch.float32 else 1e-13, atol=1e-4 if dtype == torch.float32 else 1e-10)
    torch.testing.assert_close(scaled.muscle_force[1], 2 * active[1] + relaxed[1], **tol)
    torch.testing.assert_close(scaled.muscle_force[0], 3 * relaxed[0], **tol)
    torch.testing.assert_close(scaled.muscle_force[2], base.muscle_force[2], **tol)
    assert (relaxed[0] != 0).any() and (active[1] != 0).any()  # both parts are exercised
    assert plant.trial_batch is None and plant.with_muscle_scales(ones).trial_batch == B
    with pytest.raises(ValueError, match="force_scale"):
        plant.with_muscle_scales(torch.zeros(B, 6, dtype=dtype))
    with pytest.raises(ValueError, match="passive_scale"):
        plant.with_muscle_scales(ones, -ones)
    with pytest.raises(ValueError, match="batch"):
        plant.with_muscle_scales(ones).check_state(plant.initial_state(q=1.0, batch_size=2))


# ------------------------------------------------------------------------------------------ dataset
def test_dataset_reads_with_pyarrow_alone(dataset):
    code = (
        "import sys, json, pyarrow.parquet as pq\n"
        f"root = {str(dataset)!r}\n"
        "m = json.load(open(root + '/manifest.json'))\n"
        "t = pq.read_table(root + '/trials')\n"
        "p = pq.read_table(root + '/patients.parquet')\n"
        "assert 'torchelbow' not in sys.modules and 'torch' not in sys.modules\n"
        "print(json.dumps([m['complete'], t.num_rows, p.num_rows, m['n_shards']]))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == [True, N * 2, N, SHARDS]
    m = json.loads((dataset / "manifest.json").read_text())
    assert m["config_hash"] == parse_config(SMALL).hash and m["seed"] == SMALL["seed"]
    assert set(m["versions"]) >= {"torchelbow", "torch", "mujoco", "pyarrow"}
    for s in m["shards"]:
        assert s["status"] == "done" and s["rows"] == (s["patients"][1] - s["patients"][0]) * 2


def test_clinical_metrics_follow_their_definitions(dataset):
    tables = read_cohort(dataset)
    rows = tables.trials.to_pylist()
    patients = tables.patients.to_pylist()
    assert [r["patient_id"] for r in rows] == [j for j in range(N) for _ in range(2)]
    for j in range(N):
        slow, fast = [r for r in rows if r["patient_id"] == j]
        assert (slow["velocity_deg_s"], fast["velocity_deg_s"]) == (45.0, 90.0)
        usable = not (fast["saturated"] or fast["left_joint_range"])
        catch = fast["onset_angle_deg"] if usable else float("nan")
        assert fast["catch_angle_deg"] == pytest.approx(catch, nan_ok=True)
        assert slow["passive_range_deg"] == slow["max_angle_deg"] > 99.0
        assert fast["tardieu_difference_deg"] == pytest.approx(slow["max_angle_deg"] - catch, nan_ok=True)
        slope = (fast["peak_reflex_torque_nm"] - slow["peak_reflex_torque_nm"]) / 45.0
        if usable and not (slow["saturated"] or slow["left_joint_range"]):
            assert fast["velocity_dependence_nm_per_deg_s"] == pytest.approx(slope, rel=1e-9, abs=1e-12)
        if patients[j]["model"] == "none":
            assert math.isnan(fast["catch_angle_deg"]) and "no catch" in fast["clinical_reason"]
            assert abs(fast["peak_reflex_torque_nm"]) < 0.1
        # the patient's generating parameters are in patients.parquet
        assert patients[j]["patient_id"] == j and patients[j]["end_deg"] == 100.0
        drawn = sample_patients(parse_config(SMALL), N, MUSCLES).delay_ms[j]  # (R,), one shared delay
        assert patients[j]["reflex_delay_ms"] == pytest.approx(drawn[0])
        for r, m in enumerate(("BIClong", "BICshort", "BRA")):
            assert patients[j][f"reflex_delay_ms_{m}"] == patients[j]["reflex_delay_ms"] == pytest.approx(drawn[r])


def test_rerun_rewrites_nothing_and_redoes_what_is_missing(dataset, small_config):
    before = _snapshot(dataset)
    r = _cli("--config", str(small_config), "--n", str(N), "--shards", str(SHARDS), "--out", str(dataset))
    assert r.returncode == 0, r.stderr
    assert "0 shard(s) written, 2 already complete" in r.stdout
    assert _snapshot(dataset) == before
    # a lost shard and a corrupted one are redone, to the same bytes; the rest is not touched
    (dataset / "trials" / "shard-00000.parquet").unlink()
    bad = dataset / "trials" / "shard-00001.parquet"
    bad.write_bytes(bad.read_bytes()[:-10] + b"0123456789")
    r = _cli("--config", str(small_config), "--n", str(N), "--shards", str(SHARDS), "--out", str(dataset))
    assert r.returncode == 0 and "2 shard(s) written" in r.stdout, r.stderr
    after = _snapshot(dataset)
    assert {k: v[1] for k, v in after.items()} == {k: v[1] for k, v in before.items()}
    assert after["patients.parquet"] == before["patients.parquet"]  # not rewritten


def test_another_config_is_refused_naming_the_difference(dataset, small_config, tmp_path, capsys):
    other = _write(tmp_path / "other.json", {**SMALL, "reflex": {**SMALL["reflex"], "gain": 2.0}})
    before = _snapshot(dataset)
    code, _, err = _main(capsys, "--config", str(other), "--n", str(N), "--shards", str(SHARDS), "--out", str(dataset))
    assert code == 2 and "reflex.gain" in err and "another dataset" in err, err
    code, _, err = _main(capsys, "--config", str(small_config), "--n", str(N + 1), "--shards", str(SHARDS),
                         "--out", str(dataset))
    assert code == 2 and "n_patients" in err
    code, _, err = _main(capsys, "--config", str(small_config), "--n", str(N), "--out", str(dataset), "--timeseries")
    assert code == 2 and "timeseries" in err
    assert _snapshot(dataset) == before


def test_array_job_shards_and_interrupt_give_the_same_bytes(dataset, small_config, tmp_path):
    ref = {k: v[1] for k, v in _snapshot(dataset).items()}
    out = tmp_path / "array"
    cfg = load_config(small_config)
    for task in (1, 0):  # any order (an array job's tasks; the CLI's --shard i/K calls this)
        assert generate(cfg, N, out, shards=SHARDS, shard=task).written == (task,)
    assert {k: v[1] for k, v in _snapshot(out).items()} == ref
    # Ctrl-C after the first shard: that shard is kept, no temporary file is left, a rerun completes it
    out2 = tmp_path / "interrupted"

    def stop(line):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate(cfg, N, out2, shards=SHARDS, log=stop)
    m = json.loads((out2 / "manifest.json").read_text())
    assert [s["status"] for s in m["shards"]] == ["done", "pending"] and not m["complete"]
    assert not [p for p in out2.rglob(".*tmp*")]
    with pytest.raises(DatasetError, match="pending"):
        read_cohort(out2)
    report = generate(cfg, N, out2, shards=SHARDS)
    assert report.written == (1,) and report.skipped == (0,)
    assert {k: v[1] for k, v in _snapshot(out2).items()} == ref


def test_ray_backend_writes_the_same_bytes(dataset, small_config, tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    try:
        report = generate(load_config(small_config), N, tmp_path / "R", shards=SHARDS, backend="ray")
    finally:
        ray.shutdown()
    assert sorted(report.written) == [0, 1]
    ref = {k: v[1] for k, v in _snapshot(dataset).items()}
    assert {k: v[1] for k, v in _snapshot(tmp_path / "R").items()} == ref


def test_timeseries_shards(small_config, tmp_path):
    cfg = parse_config({**SMALL, "protocol": {**SMALL["protocol"], "profile": "physiological"}})
    report = generate(cfg, 2, tmp_path / "T", shards=1, timeseries=True)
    assert report.written == (0,)
    ts = pq.read_table(tmp_path / "T" / "timeseries")
    assert ts.schema.names[:6] == ["patient_id", "velocity_deg_s", "time_s", "angle_deg", "resistance_torque_nm",
                                   "reflex_torque_nm"]
    assert {"excitation_BIClong", "excitation_BICshort", "excitation_BRA"} <= set(ts.schema.names)
    rows = ts.to_pydict()
    first = [i for i, (p, v) in enumerate(zip(rows["patient_id"], rows["velocity_deg_s"])) if p == 0 and v == 90.0]
    dt = np.diff(np.array(rows["time_s"])[first])
    np.testing.assert_allclose(dt, 0.010, rtol=1e-9)  # 10 ms = every 5th 2 ms step
    assert np.array(rows["angle_deg"])[first][0] == pytest.approx(80.0, abs=1e-4)
    exc = np.array(rows["excitation_BIClong"])
    assert (exc >= 0).all() and (exc <= 1).all()


# ------------------------------------------------------------------------------------------ reader
def test_reader_datasets(dataset):
    tables = read_cohort(dataset)
    inputs, targets = ["peak_reflex_torque_nm", "velocity_deg_s"], ["gain_velocity_BIClong", "force_scale_BIClong"]
    ds = CohortDataset(dataset, inputs, targets, dtype=torch.float64)
    assert len(ds) + ds.n_dropped == N * 2 and ds.n_dropped == 0
    rows = tables.trials.to_pylist()
    pat = tables.patients.to_pylist()
    for i in range(len(ds)):
        x, y = ds[i]
        r = rows[i]
        assert x.tolist() == [r["peak_reflex_torque_nm"], r["velocity_deg_s"]]
        assert y.tolist() == [pat[r["patient_id"]]["gain_velocity_BIClong"], pat[r["patient_id"]]["force_scale_BIClong"]]
    it = CohortIterableDataset(dataset, inputs, targets, dtype=torch.float64, shuffle=True, seed=1)
    streamed = sorted(tuple(torch.cat([x, y]).tolist()) for x, y in it)
    assert streamed == sorted(tuple(torch.cat([x, y]).tolist()) for x, y in (ds[i] for i in range(len(ds))))
    loader = torch.utils.data.DataLoader(ds, batch_size=3)
    assert sum(xb.shape[0] for xb, _ in loader) == len(ds)
    with pytest.raises(KeyError, match="no_such_column"):
        CohortDataset(dataset, ["no_such_column"], [])
    # NaN metrics (no catch) are dropped, or refused on request
    ds2 = CohortDataset(dataset, ["catch_angle_deg"], ["gain_velocity_BIClong"])
    n_nan = sum(math.isnan(r["catch_angle_deg"]) for r in rows)
    assert ds2.n_dropped == n_nan
    if n_nan:
        with pytest.raises(ValueError, match="drop_missing"):
            CohortDataset(dataset, ["catch_angle_deg"], [], drop_missing=False)
    assert os.path.isfile(dataset / "manifest.json")


def test_train_estimator_on_a_cohort(dataset, tmp_path):
    from train.cohort_reflex import EstimatorConfig, main, split_patients, train_estimator

    cfg = EstimatorConfig(inputs=("velocity_deg_s", "peak_reflex_torque_nm", "peak_resistance_torque_nm"),
                          targets=("force_scale_BIClong",), epochs=5, heldout_fraction=0.5)
    data = CohortDataset(dataset, cfg.inputs, cfg.targets, dtype=torch.float64)
    train, held = split_patients(data.patient_id, cfg.heldout_fraction, cfg.seed)
    assert not set(data.patient_id[train].tolist()) & set(data.patient_id[held].tolist())
    model, metrics = train_estimator(data, cfg)
    with torch.no_grad():
        err = model(data.x[held]) - data.y[held]
    m = metrics["targets"]["force_scale_BIClong"]
    assert m["heldout_rmse"] == pytest.approx(float(err.pow(2).mean().sqrt()), rel=1e-12)
    base = float((data.y[train].mean() - data.y[held]).pow(2).mean().sqrt())
    assert m["mean_predictor_rmse"] == pytest.approx(base, rel=1e-12)
    assert main(["--data", str(dataset), "--out", str(tmp_path / "est"), "--epochs", "2", "--inputs",
                 ",".join(cfg.inputs), "--targets", "force_scale_BIClong", "--heldout-fraction", "0.5"]) == 0
    saved = json.loads((tmp_path / "est" / "metrics.json").read_text())
    assert saved["data"]["config_hash"] == parse_config(SMALL).hash


def test_ctrl_c_keeps_finished_shards(small_config, tmp_path):
    import signal
    import time

    out = tmp_path / "I"
    shards = N  # one patient per shard: after the first, three are left when the signal comes
    # SIGINT back to its default in the child (a shell's background job inherits it ignored)
    p = subprocess.Popen([sys.executable, "-m", "torchelbow.app.cli", "cohort", "--config", str(small_config),
                          "--n", str(N), "--shards", str(shards), "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 300
    while not (out / "shards" / "shard-00000.json").exists() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=300)
    if p.returncode == 0:  # the second shard finished before the signal arrived: nothing to check
        pytest.skip("the run finished before Ctrl-C")
    assert p.returncode == 130, err[-2000:]
    m = json.loads((out / "manifest.json").read_text())
    status = [s["status"] for s in m["shards"]]
    done = status.count("done")
    assert status == ["done"] * done + ["pending"] * (shards - done) and 1 <= done < shards, status
    line = [x for x in err.splitlines() if "interrupted" in x]
    assert line and f"{done} complete shard(s) kept" in line[0] and "Traceback" not in err
    assert not [q for q in out.rglob(".*tmp*")]


def test_toml_and_json_describe_the_same_cohort(tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text('seed = 11\n[reflex]\nper_muscle = true\ngain = { dist = "uniform", low = 1.0, high = 2.0 }\n'
                    '[protocol]\nvelocities_deg_s = [90.0, 30.0]\n')
    js = _write(tmp_path / "c.json", {"seed": 11, "reflex": {"per_muscle": True,
                                                             "gain": {"dist": "uniform", "low": 1.0, "high": 2.0}},
                                      "protocol": {"velocities_deg_s": [90, 30]}})
    a, b = load_config(toml), load_config(js)
    assert a.hash == b.hash and a.protocol.velocities_deg_s == (30.0, 90.0)
    pts = sample_patients(a, 50, MUSCLES)
    g = pts.reflex["gain_length"]  # per muscle: the three reflex muscles draw their own gains
    assert g.shape == (50, 3) and (g[:, 0] != g[:, 1]).all() and (g[:, 1] != g[:, 2]).all()
    (tmp_path / "bad.toml").write_text("seed = \n")
    with pytest.raises(CohortConfigError, match="TOML syntax"):
        load_config(tmp_path / "bad.toml")


def test_patients_table_records_each_profiles_timing():
    from torchelbow.cohort.runner import patients_table

    t = patients_table(parse_config({**SMALL, "reflex": {**SMALL["reflex"], "delay_ms": "profile"}}), 40, 3).to_pylist()
    for row in t:
        if row["profile"] == "published":
            assert row["reflex_delay_ms"] == 0.0 and row["reflex_period_ms"] == 20.0
        else:
            assert row["reflex_delay_ms"] == pytest.approx(30.0) and math.isnan(row["reflex_period_ms"])
    assert {r["profile"] for r in t} == {"published", "physiological"}
    assert [r["shard"] for r in t] == sorted(r["shard"] for r in t) and t[-1]["shard"] == 2


# a per-muscle-delay cohort: one velocity, a 10° stretch, the physiological profile (about 90 steps a trial)
PER_MUSCLE_DELAY = {
    "seed": 5,
    "protocol": {"profile": "physiological", "start_deg": 80.0, "end_deg": 90.0, "velocities_deg_s": [90.0],
                 "hold_before_s": 0.02, "hold_after_s": 0.02},
    "reflex": {"model": "hybrid", "gain": 2.0, "threshold": 0.05, "per_muscle_delay": True,
               "delay_ms": {"dist": "uniform", "low": 5.0, "high": 40.0}},
}


def test_per_muscle_delays_are_drawn_written_and_simulated(monkeypatch):
    """reflex.per_muscle_delay: each reflex muscle draws its own delay from reflex.delay_ms (its own
    stream, per patient index, deterministic); patients.parquet carries reflex_delay_ms_<muscle>
    (reflex_delay_ms NaN: no one delay); the shard runs the (B, R) delays and is reproducible."""
    from torchelbow.cohort import runner
    from torchelbow.cohort.runner import patients_table, simulate_shard, table_bytes

    cfg = parse_config(PER_MUSCLE_DELAY)
    a, b = sample_patients(cfg, 3, MUSCLES), sample_patients(cfg, 8, MUSCLES)
    assert a.delay_ms.shape == (3, 3)
    np.testing.assert_array_equal(a.delay_ms, b.delay_ms[:3])  # per patient index
    np.testing.assert_array_equal(a.delay_ms, sample_patients(parse_config(PER_MUSCLE_DELAY), 3, MUSCLES).delay_ms)
    d = b.delay_ms
    assert ((d >= 5.0) & (d <= 40.0)).all()
    assert (d[:, 0] != d[:, 1]).all() and (d[:, 1] != d[:, 2]).all()  # every muscle its own draw
    shared = sample_patients(parse_config({**PER_MUSCLE_DELAY, "reflex": {**PER_MUSCLE_DELAY["reflex"],
                                                                         "per_muscle_delay": False}}), 8, MUSCLES)
    assert (shared.delay_ms == shared.delay_ms[:, :1]).all() and not np.isin(shared.delay_ms[:, 0], d).any()
    other_seed = sample_patients(parse_config({**PER_MUSCLE_DELAY, "seed": 6}), 8, MUSCLES)
    assert not np.isin(other_seed.delay_ms, d).any()
    # the patients table
    rows = patients_table(cfg, 3, 1).to_pylist()
    for j, row in enumerate(rows):
        assert math.isnan(row["reflex_delay_ms"])
        assert [row[f"reflex_delay_ms_{m}"] for m in ("BIClong", "BICshort", "BRA")] == a.delay_ms[j].tolist()
    # the shard passes each trial's (R,) delays (reflex trial and its reflexes-off pair alike) to run_stretch
    seen = []

    def spy(trials, protocol, **kwargs):
        seen.append((len(trials), protocol.reflex.delay_s.detach().clone()))
        return run_stretch(trials, protocol, **kwargs)

    run_stretch = runner.run_stretch
    monkeypatch.setattr(runner, "run_stretch", spy)
    first = simulate_shard(cfg, 3, 1, 0)["trials"]
    assert len(seen) == 1 and seen[0][0] == 6  # one group: 3 patients × (reflex, reflexes-off)
    expected = torch.as_tensor(np.repeat(a.delay_ms, 2, axis=0), dtype=torch.float64) / 1000.0
    assert torch.equal(seen[0][1], expected)
    again = simulate_shard(cfg, 3, 1, 0)["trials"]
    assert table_bytes(first) == table_bytes(again)
    assert all(r["peak_reflex_torque_nm"] > 0.1 for r in first.to_pylist())  # the reflexes fired


def test_the_cohorts_reflex_muscles_are_the_loops():
    """reflex.muscles other than the default three (physiological profile): G, λ and the per-muscle
    delays are drawn for those muscles, and the shard's reflex loop acts on them."""
    from torchelbow.cohort.runner import patients_table, simulate_shard

    cfg = parse_config({**PER_MUSCLE_DELAY, "reflex": {**PER_MUSCLE_DELAY["reflex"], "muscles": ["BIClong", "BRA"]}})
    assert sample_patients(cfg, 2, MUSCLES).delay_ms.shape == (2, 2)
    columns = patients_table(cfg, 2, 1).column_names
    assert "reflex_delay_ms_BRA" in columns and "reflex_delay_ms_BICshort" not in columns
    out = simulate_shard(cfg, 1, 1, 0, timeseries=True)
    ts = out["timeseries"]
    assert ts.column_names[-2:] == ["excitation_BIClong", "excitation_BRA"]
    assert max(ts.column("excitation_BRA").to_pylist()) > 0.01
    assert out["trials"].to_pylist()[0]["peak_reflex_torque_nm"] > 0.1
