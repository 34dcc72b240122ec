"""Neural reflex, voluntary policy and their training (issue 5): tiny configurations, fast."""

from __future__ import annotations

import json
import warnings

import pytest
import torch

from torchelbow import ElbowPlant
from torchelbow.control.neural import (
    CheckpointError,
    ConcatLaw,
    NeuralReflex,
    NeuralReflexConfig,
    VoluntaryPolicy,
    VoluntaryPolicyConfig,
    load_checkpoint,
    load_policy_checkpoint,
    load_reflex_checkpoint,
    save_checkpoint,
    stack_condition,
)
from torchelbow.experiment.protocol import StretchProtocol, Trial, run_stretch
from torchelbow.control.reflex import ReflexConfig, derive_normalizers, spasticity_preset
from train.common import ConfigError, load_config
from train.reflex import (
    ImitationData,
    PlantLoss,
    RecordingLaw,
    ReflexTrainConfig,
    equation_law,
    imitation_loss,
    make_trials,
    record_imitation,
    train_imitation,
    train_through_plant,
)
from train.voluntary import VoluntaryTrainConfig, build_policy, episode_loss, policy_rollout

# a short stretch: 80 -> 100 deg at 90 deg/s (0.22 s ramp) with tiny holds, ~135 steps; the step
# ramp, on which these sizes and the tests' thresholds were set
TINY = StretchProtocol(start_deg=80.0, end_deg=100.0, hold_before_s=0.02, hold_after_s=0.03, ramp="step")


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small ops: one intra-op thread is fastest (and much faster on a shared 2-core machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def plant() -> ElbowPlant:
    return ElbowPlant(gravity=False)


@pytest.fixture(scope="module")
def norms(plant):
    return derive_normalizers(plant)  # the default protocol's (80 -> 160 deg), as the trainer uses


def _protocol(norms, base=TINY):
    return StretchProtocol(start_deg=base.start_deg, end_deg=base.end_deg, hold_before_s=base.hold_before_s,
                           hold_after_s=base.hold_after_s, ramp=base.ramp, normalizers=norms)


def _net(norms, arch="mlp", seed=0, **kw):
    torch.manual_seed(seed)
    return NeuralReflex(NeuralReflexConfig(arch=arch, hidden=16, layers=2, gru_hidden=8, **kw), norms)


@pytest.fixture(scope="module")
def recorded(plant, norms):
    """Equation run of length and velocity models (G = 1, 3) at 90 deg/s, law recorded."""
    trials = make_trials(["length", "velocity"], [1.0, 3.0], [90.0], 0.1)
    protocol = _protocol(norms)
    recorder = RecordingLaw(equation_law(stack_condition(trials, 3), norms))
    with torch.no_grad():
        result = run_stretch(trials, protocol, plant=plant, law=recorder)
    return trials, protocol, result, recorder


# ----------------------------------------------------------------------------------- module
@pytest.mark.parametrize("arch", ["mlp", "gru"])
def test_output_is_in_unit_interval_and_zero_is_reachable(norms, arch):
    net = _net(norms, arch)
    law = net.bind([spasticity_preset("hybrid", 2.0)] * 5)
    x = torch.randn(5, 3, dtype=torch.float64)
    out, _ = law(0.3 + 0.05 * x, 0.2 * x, 300 * x.abs(), law.initial_state(5))
    assert out.shape == (5, 3) and bool(((out >= 0) & (out <= 1)).all())
    with torch.no_grad():
        net.head.bias.fill_(-100.0)
    assert bool((law(0.3 + 0.05 * x, 0.2 * x, 300 * x.abs(), law.initial_state(5))[0] == 0).all())  # exactly no reflex
    with torch.no_grad():
        net.head.bias.fill_(100.0)
    assert bool((law(0.3 + 0.05 * x, 0.2 * x, 300 * x.abs(), law.initial_state(5))[0] == 1).all())


def test_gru_step_calls_equal_the_sequence_form(norms):
    net = _net(norms, "gru")
    trials = [Trial(spasticity_preset("velocity", g), 50.0) for g in (1.0, 2.0)]
    law = net.bind(trials)
    g = torch.Generator().manual_seed(1)
    l, v, f = (torch.rand(2, 7, 3, generator=g, dtype=torch.float64) for _ in range(3))
    state, outs = law.initial_state(2), []
    for k in range(7):
        out, state = law(l[:, k], v[:, k], 500 * f[:, k], state)
        outs.append(out)
    steps = torch.stack(outs, dim=1)
    seq, _ = net.sequence(l, v, 500 * f, law.condition)
    assert torch.allclose(steps, seq, atol=1e-14, rtol=0)
    # the law keeps no state of its own: run again from the initial state, same outputs
    state = law.initial_state(2)
    for k in range(7):
        out, state = law(l[:, k], v[:, k], 500 * f[:, k], state)
        assert torch.allclose(out, steps[:, k], atol=1e-14, rtol=0)
    assert not hasattr(law, "hidden")


def test_bound_law_rejects_a_wrong_batch(norms):
    law = _net(norms).bind([spasticity_preset("length", 1.0)] * 3)
    x = torch.zeros(4, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="bound to 3 trials"):
        law(x, x, x, None)


# ----------------------------------------------------------------------------------- training
def test_imitation_reduces_the_loss(recorded, norms):
    trials, _, result, recorder = recorded
    data = record_imitation(result, recorder, range(len(trials)))
    for arch in ("mlp", "gru"):
        net = _net(norms, arch)
        before = imitation_loss(net, data)
        losses = train_imitation(net, data, norms, steps=40, batch=256, lr=1e-2, jitter=0.02, augment_fraction=0.5, relabel_gains=(1.0, 3.0),
                                 window=40, burn_in=5, generator=torch.Generator().manual_seed(0))
        after = imitation_loss(net, data)
        assert len(losses) == 40
        assert after < 0.5 * before, f"{arch}: imitation MSE {before:.3g} -> {after:.3g}"


def test_recorded_law_reproduces_the_equation_run(plant, recorded):
    """Wrapping the equation law to record it does not change the rollout."""
    trials, protocol, result, _ = recorded
    plain = run_stretch(trials, protocol, plant=plant)
    assert torch.equal(plain.resistance_torque_nm, result.resistance_torque_nm)


def test_training_through_the_plant_reduces_the_loss(plant, recorded, norms):
    trials, protocol, result, _ = recorded
    idx = [0, 2]  # length G=1, velocity G=1
    nets = {"length": _net(norms, seed=1), "velocity": _net(norms, seed=2)}
    with torch.no_grad():  # start from an obviously wrong reflex: constant excitation 0.3
        for n in nets.values():
            n.head.bias.fill_(0.3)
    loss = PlantLoss([trials[i] for i in idx], protocol, plant, norms, result, idx, ramp_s=0.06)
    history = train_through_plant(nets, loss, iters=3, lr=3e-2, grad_clip=10.0)
    assert len(history) == 4
    assert min(history[1:]) < 0.8 * history[0], history
    assert loss(nets).item() == pytest.approx(min(history), rel=1e-9)  # the best iterate is kept


def test_concat_law_matches_separate_runs(plant, recorded, norms):
    trials, protocol, _, _ = recorded
    nets = {"length": _net(norms, seed=3), "velocity": _net(norms, seed=4)}
    with torch.no_grad():
        both = run_stretch(trials, protocol, plant=plant,
                           law=ConcatLaw([nets["length"].bind(trials[:2]), nets["velocity"].bind(trials[2:])], [2, 2]))
        alone = run_stretch(trials[2:], protocol, plant=plant, law=nets["velocity"].bind(trials[2:]))
    assert (both.resistance_torque_nm[2:] - alone.resistance_torque_nm).abs().max() < 1e-9


# ----------------------------------------------------------------------------------- backends
@pytest.mark.parametrize("arch", ["mlp", "gru"])
def test_neural_reflex_gives_the_same_torque_on_both_backends(plant, norms, arch):
    net = _net(norms, arch, seed=5)
    with torch.no_grad():
        net.head.bias.add_(0.2)  # make sure the reflex is active (nonzero excitation)
    trials = [Trial(spasticity_preset("hybrid", 2.0), 90.0), Trial(spasticity_preset("length", 1.0), 60.0)]
    protocol = _protocol(norms)
    with torch.no_grad():
        a = run_stretch(trials, protocol, plant=plant, law=net.bind(trials))
        b = run_stretch(trials, protocol, plant=plant, law=net.bind(trials), backend="mujoco")
    assert float(a.excitation[..., 3:].max()) > 0.01
    err = (a.resistance_torque_nm - b.resistance_torque_nm).abs().max().item()
    # measured 1.3e-13 (mlp) and 9.9e-14 (gru) N·m here, ≤ 1.0e-12 N·m for the trained default networks
    # over full 80 -> 160 deg stretches (float64 round-off of the two plants through the closed loop)
    assert err < 1e-8, f"{arch}: torch and MuJoCo torque traces differ by {err:.3g} N·m"
    assert (a.record.q - b.record.q).abs().max().item() < 1e-10


# ----------------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("arch", ["mlp", "gru"])
def test_reflex_checkpoint_round_trip(tmp_path, norms, arch):
    net = _net(norms, arch, seed=6, model="hybrid")
    path = save_checkpoint(net, tmp_path / "net.pt", metadata={"note": "x"})
    loaded, meta = load_checkpoint(path)
    assert isinstance(loaded, NeuralReflex) and loaded.config == net.config and meta == {"note": "x"}
    trials = [Trial(spasticity_preset("hybrid", g), 50.0) for g in (1.0, 2.5)]
    g = torch.Generator().manual_seed(2)
    la, lb = net.bind(trials), loaded.bind(trials)
    sa, sb = la.initial_state(2), lb.initial_state(2)
    for _ in range(3):
        l, v, f = (torch.rand(2, 3, generator=g, dtype=torch.float64) for _ in range(3))
        (ea, sa), (eb, sb) = la(0.3 + 0.05 * l, v, 400 * f, sa), lb(0.3 + 0.05 * l, v, 400 * f, sb)
        assert torch.equal(ea, eb)
    assert loaded.normalizers() == net.normalizers()


def test_policy_checkpoint_round_trip_and_drive(tmp_path, plant):
    policy = build_policy(VoluntaryTrainConfig(hidden=8, layers=1), plant)
    loaded = load_policy_checkpoint(save_checkpoint(policy, tmp_path / "p.pt"))
    state = plant.initial_state(torch.tensor([1.0, 1.5], dtype=torch.float64))
    obs = plant.observe(state)
    assert torch.equal(policy(torch.tensor(0.5), obs), loaded(torch.tensor(0.5), obs))
    with torch.no_grad():  # usable as the supraspinal drive of the stretch protocol
        r = run_stretch([Trial(spasticity_preset("none"), 90.0)], TINY, plant=plant, drive=loaded.as_drive(80.0, 0.5))
    assert float(r.excitation.min()) > 0 and bool(torch.isfinite(r.resistance_torque_nm).all())


# ----------------------------------------------------------------------------------- voluntary
def test_voluntary_training_through_the_plant_reduces_the_loss(plant):
    cfg = VoluntaryTrainConfig(hidden=16, layers=1, settle_s=0.05, horizon_start_s=0.12, horizon_s=0.12)
    policy = build_policy(cfg, plant)
    start = torch.tensor([100.0, 140.0, 80.0], dtype=torch.float64)
    target = torch.tensor([120.0, 110.0, 90.0], dtype=torch.float64)
    idx = torch.as_tensor(plant.model.muscles.actuator_ids)
    opt = torch.optim.Adam(policy.parameters(), lr=2e-2)
    losses = []
    for _ in range(4):
        rec, tq = policy_rollout(policy, plant, start, target, 0.12)
        loss = episode_loss(rec, tq, cfg, idx)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    with torch.no_grad():
        rec, tq = policy_rollout(policy, plant, start, target, 0.12)
        final = episode_loss(rec, tq, cfg, idx).item()
    assert final < losses[0], losses + [final]
    assert rec.ctrl[..., 0].abs().max() == 0  # the robot is passive


# ----------------------------------------------------------------------------------- bad input
def _payload(path):
    return torch.load(path, weights_only=True)


def test_checkpoint_of_another_architecture_is_rejected(tmp_path, norms):
    path = save_checkpoint(_net(norms), tmp_path / "a.pt")
    p = _payload(path)
    p["config"]["hidden"] = 32
    torch.save(p, tmp_path / "b.pt")
    with pytest.raises(CheckpointError, match=r"shapes do not match.*encoder\.0\.weight"):
        load_reflex_checkpoint(tmp_path / "b.pt")
    p["config"]["hidden"] = 16
    p["config"]["arch"] = "gru"
    torch.save(p, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match=r"missing keys \['gru\."):
        load_reflex_checkpoint(tmp_path / "c.pt")


def test_checkpoint_with_missing_keys_is_rejected(tmp_path, norms):
    p = _payload(save_checkpoint(_net(norms), tmp_path / "a.pt"))
    del p["state_dict"]["head.weight"]
    torch.save(p, tmp_path / "b.pt")
    with pytest.raises(CheckpointError, match=r"missing keys \['head.weight'\]"):
        load_reflex_checkpoint(tmp_path / "b.pt")
    del p["state_dict"]["l_r"]
    torch.save(p, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match="normaliser buffer.*l_r"):
        load_reflex_checkpoint(tmp_path / "c.pt")
    del p["config"]
    torch.save(p, tmp_path / "d.pt")
    with pytest.raises(CheckpointError, match="missing the 'config' entry"):
        load_reflex_checkpoint(tmp_path / "d.pt")


def test_checkpoint_config_with_unknown_field_is_rejected(tmp_path, norms):
    p = _payload(save_checkpoint(_net(norms), tmp_path / "a.pt"))
    p["config"]["dropout"] = 0.1
    torch.save(p, tmp_path / "b.pt")
    with pytest.raises(CheckpointError, match=r"unknown field\(s\) \['dropout'\]"):
        load_reflex_checkpoint(tmp_path / "b.pt")
    p["config"].pop("dropout")
    p["config"]["arch"] = "lstm"
    torch.save(p, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match="arch must be 'mlp' or 'gru'"):
        load_reflex_checkpoint(tmp_path / "c.pt")


def test_wrong_kind_or_file_is_rejected(tmp_path, plant, norms):
    policy_path = save_checkpoint(build_policy(VoluntaryTrainConfig(hidden=8, layers=1), plant), tmp_path / "p.pt")
    with pytest.raises(CheckpointError, match="holds a 'voluntary_policy', expected a 'neural_reflex'"):
        load_reflex_checkpoint(policy_path)
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        load_reflex_checkpoint(tmp_path / "junk.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a torchelbow neural checkpoint"):
        load_reflex_checkpoint(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_reflex_checkpoint(tmp_path / "missing.pt")
    p = _payload(save_checkpoint(_net(norms), tmp_path / "a.pt"))
    p["state_dict"]["head.bias"] = torch.full_like(p["state_dict"]["head.bias"], float("nan"))
    torch.save(p, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match=r"NaN/inf: \['head.bias'\]"):
        load_reflex_checkpoint(tmp_path / "nan.pt")


def test_training_configs_with_unknown_or_bad_fields_are_rejected(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown field\(s\) \['learning_rate'\]"):
        load_config(ReflexTrainConfig, {"learning_rate": 1e-3})
    (tmp_path / "c.json").write_text(json.dumps({"plant_iters": 2, "typo_field": 1}))
    with pytest.raises(ConfigError, match="typo_field"):
        load_config(ReflexTrainConfig, tmp_path / "c.json")
    with pytest.raises(ConfigError, match="not held out"):
        load_config(ReflexTrainConfig, {"eval_velocities": [40.0]})
    with pytest.raises(ConfigError, match="models must be"):
        load_config(ReflexTrainConfig, {"models": ["spastic"]})
    with pytest.raises(ConfigError, match=r"unknown field\(s\) \['horizon'\]"):
        load_config(VoluntaryTrainConfig, {"horizon": 1.0})
    with pytest.raises(ConfigError, match="not held out"):
        load_config(VoluntaryTrainConfig, {"eval_targets_deg": [60.0]})
    cfg = load_config(ReflexTrainConfig, {"train_gains": [1, 2.5]}, {"plant_iters": 3})
    assert cfg.train_gains == (1, 2.5) and cfg.plant_iters == 3


def test_imitation_data_with_nan_is_rejected(recorded):
    trials, _, result, recorder = recorded
    data = record_imitation(result, recorder, range(len(trials)))
    bad = data.velocity.clone()
    bad[1, 7, 2] = float("nan")
    with pytest.raises(ValueError, match=r"imitation data 'velocity' contains 1 NaN/inf value\(s\) \(first at index \(1, 7, 2\)\)"):
        ImitationData(data.length, bad, data.force, data.target, data.condition, data.mask, data.models)
    bad_t = data.target.clone()
    bad_t[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="'target' contains"):
        ImitationData(data.length, data.velocity, data.force, bad_t, data.condition, data.mask, data.models)


def test_bad_module_configs_are_rejected(norms):
    with pytest.raises(ValueError, match="conditioning must be .film., .gain. or .concat."):
        NeuralReflexConfig(conditioning="mul")
    with pytest.raises(ValueError, match="hidden must be an integer"):
        NeuralReflexConfig(hidden=0)
    with pytest.raises(ValueError, match=r"floor must lie in \[0, 1\), got 1.5"):
        NeuralReflexConfig(floor=1.5)
    net = NeuralReflex(NeuralReflexConfig(floor=0.001, leak=0.1), norms)
    assert NeuralReflexConfig.from_dict(net.config.to_dict()) == net.config  # saved with a checkpoint
    with torch.no_grad():
        net.head.bias.fill_(-5.0)
    x = torch.full((2, 3), 0.3, dtype=torch.float64)
    out, _ = net(x, x, 100 * x, stack_condition([spasticity_preset("length", 1.0)] * 2, 3))
    assert torch.equal(out, torch.full_like(out, 0.001))  # clipped at the floor, not at 0
    with pytest.raises(ValueError, match="per-trial normalisers"):
        from torchelbow.control.reflex import ReflexNormalizers
        NeuralReflex(NeuralReflexConfig(), ReflexNormalizers(norms.muscles, *(torch.ones(2, 3) for _ in range(4))))
    with pytest.raises(ValueError, match="unknown field|VoluntaryPolicyConfig"):
        VoluntaryPolicyConfig.from_dict({"hiden": 3})


def test_binding_to_another_model_type_warns(norms):
    net = _net(norms, model="length")
    with pytest.warns(UserWarning, match="trained for the 'length' model is bound to \\['force'\\]"):
        net.bind([Trial(spasticity_preset("force", 1.0), 50.0)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        net.bind([Trial(spasticity_preset("length", 2.0), 50.0)])


# ----------------------------------------------------------------------------------- honest evaluation (issue 15)
def test_reflex_torque_is_the_analysis_definition(plant, norms):
    """train.evaluate's T_s of a run equals analyze()'s own T_s of the same sweep, and the error
    of one trial against another is the RMSE of analyze()'s two T_s traces over the reflex peak."""
    from torchelbow.experiment.analysis import analyze
    from train.evaluate import compare_trial, passive_analysis, reflex_torque, slice_result

    protocol = _protocol(norms)
    trials = [Trial(spasticity_preset("none"), 90.0), Trial(spasticity_preset("length", 2.0), 90.0),
              Trial(spasticity_preset("length", 2.4), 90.0)]
    with torch.no_grad():
        res = run_stretch(trials, protocol, plant=plant)
    reference = analyze(res, plant=plant)  # baseline = the reflexes-off trial of the sweep
    passive = passive_analysis(protocol, [90.0], plant)  # its own reflexes-off run
    for b in (1, 2):
        ramp = res.on_ramp[b, : int(res.n_steps[b])].numpy()
        ours = reflex_torque(passive, res, b)[ramp]
        assert ours.shape == reference.ramp_reflex_torque_nm[b].shape
        assert abs(ours - reference.ramp_reflex_torque_nm[b]).max() < 1e-12
    eq, nn = slice_result(res, 1, 2), slice_result(res, 2, 3)
    row = compare_trial(passive, eq, nn, 0)
    a, b = reference.ramp_reflex_torque_nm[1], reference.ramp_reflex_torque_nm[2]
    expected = float(((b - a) ** 2).mean() ** 0.5)
    assert row["reflex_peak_nm"] == pytest.approx(float(a.max()), abs=1e-12)
    assert row["reflex_peak_nm"] > 0.5 and not row["small_reflex"]  # a reflex worth a ratio
    assert row["reflex_rmse_nm"] == pytest.approx(expected, rel=1e-12)
    assert row["reflex_rel_err"] == pytest.approx(expected / float(a.max()), rel=1e-12)
    ex = res.excitation[:, :, 3:]  # BIClong, BICshort, BRA: the reflex muscles (columns 3..5)
    assert [res.muscle_names[i] for i in range(3, 6)] == list(res.reflex_muscles)
    m = res.on_ramp[1]
    expected_ex = float(((ex[2][m] - ex[1][m]) ** 2).mean().sqrt() / ex[1][m].max())
    assert row["excitation_rel_err"] == pytest.approx(expected_ex, rel=1e-12)


def test_saturated_trials_are_counted_apart(plant, norms):
    """A robot that cannot apply the torque saturates: the trial is counted, its error never used."""
    from dataclasses import replace

    from train.evaluate import compare_trial, passive_analysis, summarise_split

    weak = replace(_protocol(norms), robot=replace(_protocol(norms).robot, torque_limit_nm=1.0))
    trials = [Trial(spasticity_preset("length", 3.0), 90.0)]
    with torch.no_grad():
        eq = run_stretch(trials, weak, plant=plant)
        other = run_stretch([Trial(spasticity_preset("length", 1.0), 90.0)], weak, plant=plant)
    passive = passive_analysis(weak, [90.0], plant)
    row = compare_trial(passive, eq, other, 0)
    assert row["saturated"] and row["saturated_eq"]
    good = dict(row, saturated=False, out_of_range=False, small_reflex=False, reflex_rel_err=0.05,
                excitation_rel_err=0.02)
    small = dict(good, small_reflex=True, reflex_rel_err=None, excitation_rel_err=None, reflex_rmse_nm=0.07,
                 excitation_rmse=0.003)
    s = summarise_split([row, good, dict(good, reflex_rel_err=0.08), small])
    assert s["n_trials"] == 4 and s["n_saturated"] == 1 and s["n_small_reflex"] == 1 and s["n_rel"] == 2
    assert s["reflex_rel_err"] == 0.08 and s["reflex_rel_err_mean"] == pytest.approx(0.065)  # worst, not mean
    assert s["small_reflex_abs_err_nm"] == 0.07 and s["small_excitation_abs_err"] == 0.003
    assert summarise_split([row])["reflex_rel_err"] is None  # never a number from a clamped trace


def test_held_out_splits_are_really_held_out():
    cfg = ReflexTrainConfig()
    assert all(not min(cfg.train_gains) <= g <= max(cfg.train_gains) for g in cfg.eval_gains)
    with pytest.raises(ValueError, match=r"eval_gains \[1.5\] lie inside the trained gain range"):
        ReflexTrainConfig(eval_gains=(1.5, 3.0))
    with pytest.raises(ValueError, match="eval_thresholds .* not held out"):
        ReflexTrainConfig(eval_thresholds=(0.2,))
    with pytest.raises(ValueError, match="torque_eval_velocities .* not held out"):
        ReflexTrainConfig(torque_eval_velocities=(30.0,))


def test_relabelling_keeps_held_out_thresholds_out():
    from train.reflex import _regain

    cond = stack_condition([spasticity_preset("hybrid", 1.0, 0.1)] * 500, 3)
    g = torch.Generator().manual_seed(0)
    new = _regain(cond, torch.tensor([1.0, 2.0]), g, (1.0, 2.0), torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64))
    gains, lams = new[..., 0], new[..., 3]
    assert bool(((gains >= 1.0) & (gains <= 2.0)).all()) and float(gains.std()) > 0.2  # uniform in [1, 2]
    assert torch.equal(new[..., 1], gains) and torch.equal(new[..., 2], torch.zeros_like(gains))  # hybrid: l+v
    assert set(lams.flatten().tolist()) == {0.1, 0.2, 0.3, 0.4} and torch.equal(new[..., 4], lams)


# ----------------------------------------------------------------------------------- learning from torque (issue 15)
@pytest.fixture(scope="module")
def torque_setup(plant, norms):
    """Patients' T_s curves on a short stretch (80 -> 100 deg) at 90 deg/s."""
    from train.from_torque import patient_curves

    protocol = StretchProtocol(start_deg=80.0, end_deg=100.0, hold_before_s=0.02, hold_after_s=0.02,
                               normalizers=norms)
    patients = {"length": (2.0, 0.1), "velocity": (1.5, 0.1)}
    curves, bad, passive = patient_curves(plant, protocol, None, [90.0], patients)
    return protocol, curves, bad, passive


def test_patient_curves_are_the_fitting_loss_definition(plant, torque_setup):
    """The fitting loss (an independent implementation of T_s) at the patient's true parameters
    reproduces the patient's curve; a joint loss gives each fit's own RMSE and gradient."""
    from torchelbow.experiment.fitting import StretchLoss, default_fit_parameters
    from train.from_torque import JointStretchLoss

    protocol, curves, bad, passive = torque_setup
    assert not any(bad[m][90.0] for m in bad) and curves["length"][90.0].torque_nm.max() > 0.5
    losses = {m: StretchLoss([curves[m][90.0]], default_fit_parameters(m), spasticity_preset(m, 1.0), protocol,
                             plant=plant, passive=passive) for m in ("length", "velocity")}
    for m, loss in losses.items():  # the patients' own (G, λ)
        truth = torch.tensor([[{"length": 2.0, "velocity": 1.5}[m], 0.1]], dtype=torch.float64)
        assert float(loss(truth)) < 1e-9, m
    joint = JointStretchLoss(losses)
    values = torch.tensor([[1.3, 0.2, 0.8, 0.15]], dtype=torch.float64, requires_grad=True)
    per = joint.per_loss_rmse(values)
    alone = torch.stack([losses["length"](values[:, :2]), losses["velocity"](values[:, 2:])], dim=1)
    assert torch.allclose(per, alone, rtol=1e-10, atol=0)
    (g_joint,) = torch.autograd.grad(joint(values).pow(2).sum(), values)
    (g_alone,) = torch.autograd.grad(alone.pow(2).sum(), values)
    assert torch.allclose(g_joint, g_alone, rtol=1e-8, atol=1e-12)
    assert [p.name for p in joint.parameters] == ["length/gain", "length/threshold", "velocity/gain",
                                                  "velocity/threshold"]


def test_neural_torque_loss_of_a_silent_network_is_the_reflexes_off_error(plant, norms, torque_setup):
    """A network with no output is a reflexes-off arm: its loss is the mean over its curves of the
    fitting loss at G = 0, squared and over that curve's squared peak (per curve: a small reflex
    weighs as much as a large one)."""
    from torchelbow.experiment.fitting import StretchLoss, default_fit_parameters
    from train.from_torque import NeuralTorqueLoss, make_torque_net

    protocol, curves, _, passive = torque_setup
    live = make_torque_net("gru", norms)  # its all-zero (patient) condition must not silence it
    with torch.no_grad():
        live.head.bias.fill_(0.2)
        x = torch.full((1, 3), 0.3, dtype=torch.float64)
        out, _ = live(x, x, 100 * x, stack_condition([spasticity_preset("none")], 3))
    assert bool((out > 0.1).all())
    net = make_torque_net("mlp", norms)
    with torch.no_grad():
        net.head.bias.fill_(-10.0)
    target = [curves["length"][90.0], curves["velocity"][90.0]]  # two curves, peaks 2.5x apart
    peaks = [float(c.torque_nm.max()) for c in target]
    assert max(peaks) > 2 * min(peaks) >= 1.0, peaks
    loss = NeuralTorqueLoss({"p": target}, protocol, plant, passive)
    with torch.no_grad():
        value, per = loss({"p": net})
    rel2 = []
    for c, peak in zip(target, peaks):
        ref = StretchLoss([c], default_fit_parameters("length"), spasticity_preset("length", 1.0), protocol,
                          plant=plant, passive=passive)
        rel2.append(float(ref(torch.tensor([[0.0, 0.1]], dtype=torch.float64))) ** 2 / peak ** 2)
    assert per["p"] == pytest.approx(sum(rel2) / 2, rel=1e-9)
    assert float(value) == pytest.approx(per["p"], rel=1e-12)


@pytest.mark.parametrize("arch", ["mlp", "gru"])
def test_a_torque_network_below_the_ctrlrange_still_gets_a_gradient(plant, norms, torque_setup, arch):
    """The plant clamps the muscles' excitation to ctrlrange [0.001, 1], which passes no gradient
    below 0.001: networks clipped at 0 whose outputs all fell below it had a gradient of exactly 0
    and stopped learning (the GRUs of the length and hybrid patients for all 60 iterations of the
    full run). Clipped at the ctrlrange low instead, the clip's leak reaches the network."""
    from train.from_torque import INITIAL_EXCITATION, NeuralTorqueLoss, ctrl_floor, make_torque_net

    protocol, curves, _, passive = torque_setup
    floor = ctrl_floor(plant, protocol.reflex.muscles)
    assert floor == 0.001 and INITIAL_EXCITATION > 10 * floor
    norms_of = {}
    for f in (0.0, floor):
        net = make_torque_net(arch, norms, seed=1, floor=f)
        with torch.no_grad():
            net.head.bias.fill_(-1.0)  # every output below the ctrlrange
        loss = NeuralTorqueLoss({"p": [curves["length"][90.0]]}, protocol, plant, passive)
        res = run_stretch(loss.trials, protocol, plant=plant, law=loss.law({"p": net}), record=("ctrl",))
        # BIClong, BICshort, BRA at the floor
        assert float(res.record.ctrl[..., 4:].detach().max()) == floor or f == 0.0
        value, _ = loss({"p": net})
        value.backward()
        norms_of[f] = float(torch.sqrt(sum((q.grad ** 2).sum() for q in net.parameters() if q.grad is not None)))
    assert norms_of[0.0] == 0.0 and norms_of[floor] > 0, norms_of


def test_the_force_family_fit_starts_where_its_gradient_is_not_zero(plant, norms):
    """On the from-torque stretches (80 -> 150 deg) the relaxed flexors' normalised tension stays
    near 0.10, so a force fit started at λ = 0.2 never fires: its gradient is exactly zero and the
    fit never leaves its start (every force fit of the full run ended at G = 1, λ = 0.2). From
    :data:`FIT_START_THRESHOLD` it fires and both parameters get a gradient."""
    from torchelbow.experiment.fitting import StretchLoss, default_fit_parameters
    from train.from_torque import FIT_START_THRESHOLD, PATIENTS, patient_curves, torque_protocol

    protocol = torque_protocol(ReflexTrainConfig(), norms)
    curves, bad, passive = patient_curves(plant, protocol, None, [90.0], {"force": PATIENTS["force"]})
    assert not bad["force"][90.0] and curves["force"][90.0].torque_nm.max() > 0.5
    grads = {}
    for lam in (0.2, FIT_START_THRESHOLD["force"]):
        loss = StretchLoss([curves["force"][90.0]], default_fit_parameters("force", initial_threshold=lam),
                           spasticity_preset("force", 1.0, lam), protocol, plant=plant, passive=passive)
        values = torch.tensor([[1.0, lam]], dtype=torch.float64, requires_grad=True)
        (grads[lam],) = torch.autograd.grad(loss(values), values)
    assert torch.equal(grads[0.2], torch.zeros_like(grads[0.2])), grads
    assert bool((grads[FIT_START_THRESHOLD["force"]].abs() > 1e-3).all()), grads


def test_a_network_starts_from_the_same_seed_in_a_run_of_some_patients():
    """Seeds were ``seed + i`` over the run's own targets: a run of the force patient alone started
    its networks where a full run starts the length patient's."""
    from train.from_torque import MCPHERSON, PATIENTS, net_seed

    archs = ("mlp", "gru")
    full = [net_seed(0, k, a, archs) for k in [*PATIENTS, MCPHERSON] for a in archs]
    assert full == list(range(2 * (len(PATIENTS) + 1)))  # every network its own seed
    assert net_seed(0, "force", "gru", archs) == full[2 * list(PATIENTS).index("force") + 1]
    assert net_seed(7, MCPHERSON, "mlp", ("mlp",)) == 7 + len(PATIENTS)


def test_train_reflex_writes_the_issue_schema(tmp_path):
    """A tiny end-to-end run of ``python -m train.reflex``: metrics.json in issue 15's schema, figures."""
    from train.reflex import main

    args = ["--out", str(tmp_path), "--models", "length", "--archs", "mlp", "--end-deg", "95",
            "--hold-before-s", "0.02", "--hold-after-s", "0.02",
            "--train-velocities", "90", "--eval-velocities", "60", "--split-velocities", "90",
            "--train-thresholds", "0.1", "--eval-thresholds", "0.2", "--imitation-steps", "20",
            "--imitation-batch", "64", "--hidden", "8", "--layers", "1",
            "--torque-velocities", "90", "--torque-eval-velocities", "60", "--torque-end-deg", "95",
            "--torque-iters", "1", "--torque-fit-iters", "1", "--torque-mcpherson", "false", "--progress", "false"]
    assert main(args) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    splits = m["imitation"]["length"]["mlp"]
    assert set(splits) == {"train", "heldout_gain", "heldout_threshold", "heldout_velocity", "other_profile",
                           "other_delay"}
    for s in splits.values():
        assert {"reflex_rel_err", "excitation_rel_err", "n_trials", "n_saturated"} <= set(s)
        assert s["n_trials"] >= 1
    ft = m["from_torque"]["length"]["mlp"]
    assert set(ft["equation_fit_rel_err"]) == {"length", "velocity", "force", "hybrid"}
    assert "reflex_rel_err" in ft["heldout_velocity"]
    held = ft["heldout_velocity"]["per_velocity"]["60"]
    assert held["rmse_nm"] >= 0 and (held["rel_err"] is None) == (held["small_reflex"] or held["saturated_or_out_of_range"])
    assert (tmp_path / "from_torque_heldout.png").stat().st_size > 0
    assert len(list(tmp_path.glob("imitation_*.png"))) == 3


@pytest.mark.parametrize("arch", ["mlp", "gru"])
def test_gain_conditioning_is_proportional_to_the_gain(norms, arch):
    """conditioning="gain" has E5's structure Σ_k G_k·s_k: no reflex at G = 0, exactly 3x the
    pre-clip output at 3x the gain (for every feedback and threshold), unlike FiLM's affine gate."""
    g = torch.Generator().manual_seed(3)
    x = torch.rand(4, 6, 3, generator=g, dtype=torch.float64)
    l, v, f = 0.3 + 0.02 * x, 0.5 * x - 0.1, 300 * x
    for conditioning, proportional in (("gain", True), ("film", False)):
        net = _net(norms, arch, seed=7, conditioning=conditioning)
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g, dtype=p.dtype))  # any weights

        def raw(gain):
            cond = stack_condition([spasticity_preset("hybrid", gain, 0.25)] * 4, 3)
            with torch.no_grad():
                return net.sequence(l, v, f, cond, clip=False)[0]

        err = float((raw(3.0) - 3 * raw(1.0)).abs().max())
        if proportional:
            assert err < 1e-12 and float(raw(0.0).abs().max()) == 0.0
        else:
            assert err > 1e-3  # FiLM's intercept: affine, not proportional
