"""Malformed or incompatible models and bad states/controls give clear errors.

Models: ``torchelbow.ModelError`` (a ``ValueError``) whose message names the problem (and the
file, when MuJoCo's compiler rejects a file). Broken variants are built from the project's asset
text by string replacement. States and controls: ``ValueError`` / ``TypeError`` naming the field,
on the torch path (``ElbowPlant.initial_state`` / ``check_state`` / ``check_ctrl`` /
``rollout``) and on the MuJoCo path (``MujocoElbow.rollout``).
"""

from __future__ import annotations

import re

import pytest
import torch

import torchelbow
from torchelbow import ModelError, PlantState

F64 = torch.float64


@pytest.fixture(scope="module")
def base_xml(project_xml) -> str:
    return project_xml.read_text()


def _replace(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new)


# --------------------------------------------------------------------------- models
def test_model_error_is_a_value_error():
    assert issubclass(ModelError, ValueError)


def test_missing_file(tmp_path):
    path = tmp_path / "no_such_elbow.xml"
    with pytest.raises(ModelError, match="MJCF file not found") as err:
        torchelbow.load_model(path)
    assert str(path) in str(err.value)
    with pytest.raises(ModelError, match="not found"):
        torchelbow.ElbowPlant(str(path))


def test_xml_syntax_error(base_xml, tmp_path):
    broken = _replace(base_xml, "</worldbody>", "</worldbod>")
    with pytest.raises(ModelError, match="could not compile the MJCF string.*XML"):
        torchelbow.load_model(xml=broken)
    path = tmp_path / "syntax.xml"
    path.write_text(broken)
    with pytest.raises(ModelError, match="XML") as err:
        torchelbow.load_model(path)
    assert str(path) in str(err.value)


def test_muscle_on_missing_tendon_names_the_file(base_xml, tmp_path):
    path = tmp_path / "missing_tendon.xml"
    path.write_text(_replace(base_xml, 'tendon="BRA_tendon"', 'tendon="NOPE_tendon"'))
    with pytest.raises(ModelError) as err:
        torchelbow.load_model(path)
    msg = str(err.value)
    assert str(path) in msg and "NOPE_tendon" in msg and "BRA" in msg  # MuJoCo's compiler message, with our file


def test_slide_joint(base_xml):
    with pytest.raises(ModelError, match="'r_elbow_flex' must be a hinge, got mjJNT_SLIDE"):
        torchelbow.load_model(xml=_replace(base_xml, 'type="hinge"', 'type="slide"'))


def test_two_joints(base_xml):
    xml = _replace(base_xml, '<body name="carry_weight" pos="0.05 -.35 0.07">',
                   '<body name="carry_weight" pos="0.05 -.35 0.07">\n'
                   '              <joint name="wrist" type="hinge" axis="0 0 1" range="-1 1"/>')
    with pytest.raises(ModelError, match=r"exactly one hinge joint.*njnt=2"):
        torchelbow.load_model(xml=xml)


def test_ball_joint(base_xml):
    xml = _replace(base_xml, 'type="hinge" pos="0 0 0" axis="0.0494 0.0366 0.998108" limited="true" range="0 2.26893"',
                   'type="ball" pos="0 0 0" limited="false"')
    with pytest.raises(ModelError, match=r"exactly one hinge joint.*nq=4"):
        torchelbow.load_model(xml=xml)


def test_pulley(base_xml):
    # a valid MuJoCo pulley tendon (two branches), which torchelbow does not reproduce
    xml = _replace(base_xml, '<site site="BRA-P2"></site>\n    </spatial>',
                   '<site site="BRA-P2"></site>\n      <pulley divisor="2"/>\n      <site site="BRA-P1"></site>\n'
                   '      <site site="BRA-P2"></site>\n    </spatial>')
    with pytest.raises(ModelError, match=r"tendon 'BRA_tendon': unsupported wrap type mjWRAP_PULLEY"):
        torchelbow.load_model(xml=xml)


def test_side_site_inside_cylinder(base_xml):
    xml = _replace(base_xml, '<site name="TRI_site_BRA_side" pos="0.0188814 -0.25991 0.0179386">',
                   '<site name="TRI_site_BRA_side" pos="0.0028 -0.2919 -0.0069">')  # TRI_wrap's centre
    with pytest.raises(ModelError, match=r"'BRA_tendon'.*'TRI_site_BRA_side' lies inside wrap geom 'TRI_wrap'"):
        torchelbow.load_model(xml=xml)


def test_side_site_inside_sphere(base_xml):
    xml = _replace(base_xml, '<site name="BIClonghh_site_BIClong_side" pos="0.00 0.03 -0.02">',
                   '<site name="BIClonghh_site_BIClong_side" pos="-0.001 -0.0008 0.0012">')
    with pytest.raises(ModelError, match=r"'BIClong_tendon'.*lies inside wrap geom 'BIClonghh_wrap'"):
        torchelbow.load_model(xml=xml)


def test_wrapping_that_differs_from_mujoco_is_refused(base_xml):
    """A sphere with a side site where MuJoCo 4.0.1 picks another tangent solution than the
    published mju_wrap (torchelbow/paths.py: check_paths_against_mujoco)."""
    xml = _replace(base_xml, '<geom name="TRI_wrap"', '<geom name="BRA_sphere" type="sphere" size="0.016" '
                   'pos="0.0028 -0.2919 -0.0069" group="2"/>\n          <geom name="TRI_wrap"')
    xml = _replace(xml, '<geom geom="TRI_wrap" sidesite="TRI_site_BRA_side"></geom>',
                   '<geom geom="BRA_sphere" sidesite="TRI_site_BRA_side"></geom>')
    with pytest.raises(ModelError, match=r"tendon 'BRA_tendon': torchelbow's muscle path differs from MuJoCo"):
        torchelbow.load_model(xml=xml)


def test_fixed_tendon(base_xml):
    xml = _replace(base_xml, "<tendon>", '<tendon>\n    <fixed name="fx"><joint joint="r_elbow_flex" coef="1"/></fixed>')
    xml = _replace(xml, 'tendon="BRA_tendon"', 'tendon="fx"')
    with pytest.raises(ModelError, match="tendon 'fx' is a fixed tendon"):
        torchelbow.load_model(xml=xml)


@pytest.mark.parametrize("old, new, match", [
    ('<option timestep="0.002"/>', '<option timestep="0.002" integrator="RK4"/>', "integrator must be Euler"),
    ('<motor name="Exo" joint="r_elbow_flex" gear="8.5"/>', '<position name="Exo" joint="r_elbow_flex" kp="10"/>',
     "actuator 'Exo': unsupported type"),
])
def test_unsupported_options_and_actuators(base_xml, old, new, match):
    with pytest.raises(ModelError, match=match):
        torchelbow.load_model(xml=_replace(base_xml, old, new))


def test_no_muscles(base_xml):
    with pytest.raises(ModelError, match="no muscle actuators"):
        torchelbow.load_model(xml=re.sub(r"<muscle [^>]*></muscle>", "", base_xml))


def test_path_and_xml_together(project_xml, base_xml):
    with pytest.raises(ValueError, match="either path or xml"):
        torchelbow.load_model(project_xml, xml=base_xml)


# --------------------------------------------------------------------------- states and controls
def _state(B=2, q=1.0, dtype=F64):
    return PlantState(torch.full((B,), q, dtype=dtype), torch.zeros(B, dtype=dtype), torch.full((B, 6), 0.1, dtype=dtype))


def _controls(B=2, T=3, dtype=F64):
    return torch.full((B, T, 7), 0.1, dtype=dtype)


@pytest.mark.parametrize("q", [-0.01, 2.3, 10.0])
def test_state_outside_joint_range(plant, mujocos, q):
    with pytest.raises(ValueError, match=r"state\.q must lie in the joint range \[0.0, 2.26893\]"):
        plant.initial_state(torch.tensor([1.0, q], dtype=F64))
    bad = _state()._replace(q=torch.tensor([1.0, q], dtype=F64))
    with pytest.raises(ValueError, match=r"state\.q must lie in the joint range"):
        torchelbow.rollout(plant, bad, _controls())
    with pytest.raises(ValueError, match=r"state\.q must lie in the joint range"):
        mujocos[False].rollout(bad, _controls())


@pytest.mark.parametrize("field", ["q", "qdot", "act"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_state(plant, mujocos, field, value):
    state = _state()
    x = getattr(state, field).clone()
    x.view(-1)[-1] = value
    bad = state._replace(**{field: x})
    for run in (lambda: plant.check_state(bad), lambda: torchelbow.rollout(plant, bad, _controls()),
                lambda: mujocos[False].rollout(bad, _controls())):
        with pytest.raises(ValueError, match=rf"state\.{field} contains NaN or inf"):
            run()


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_controls(plant, mujocos, value):
    controls = _controls()
    controls[1, 2, 4] = value
    with pytest.raises(ValueError, match="controls contains NaN or inf"):
        torchelbow.rollout(plant, _state(), controls)
    with pytest.raises(ValueError, match="controls contains NaN or inf"):
        mujocos[False].rollout(_state(), controls)
    with pytest.raises(ValueError, match="ctrl contains NaN or inf"):
        plant.check_ctrl(controls[:, 2], 2)


def test_controller_returning_nan(plant, mujocos):
    def bad_controller(obs):
        ctrl = plant.make_ctrl(torch.full_like(obs.act, 0.1), torch.zeros_like(obs.q))
        return torch.where(obs.time[:, None] > 0.003, torch.full_like(ctrl, float("nan")), ctrl)

    with pytest.raises(ValueError, match=r"controller returned NaN/inf at step 2"):
        torchelbow.rollout(plant, _state(), controller=bad_controller, n_steps=5)
    with pytest.raises(ValueError, match=r"controller returned NaN/inf at step 2"):
        mujocos[False].rollout(_state(), controller=bad_controller, n_steps=5)


@pytest.mark.parametrize("field, shape, match", [
    ("q", (2, 1), r"state\.q must have shape \(batch,\)"),
    ("q", (0,), r"state\.q must have shape \(batch,\) with batch >= 1"),
    ("qdot", (3,), r"state\.qdot must have shape \(batch,\) = \(2,\), got \(3,\)"),
    ("act", (2, 5), r"state\.act must have shape \(batch, n_muscles\) = \(2, 6\), got \(2, 5\)"),
    ("act", (2,), r"state\.act must have shape \(batch, n_muscles\)"),
])
def test_wrong_state_shapes(plant, mujocos, field, shape, match):
    bad = _state()._replace(**{field: torch.zeros(shape, dtype=F64)})
    with pytest.raises(ValueError, match=match):
        plant.check_state(bad)
    with pytest.raises(ValueError, match=match):
        mujocos[False].rollout(bad, _controls())


@pytest.mark.parametrize("shape, match", [
    ((2, 3, 6), r"controls must have shape \(batch=2, \.\.\., n_actuators=7\) in actuator order \['Exo', 'TRIlong'"),
    ((3, 3, 7), r"controls must have shape \(batch=2"),
    ((2, 7), r"controls must have shape \(B, T, U\)"),
    ((7,), r"controls must have shape \(batch=2"),
])
def test_wrong_control_shapes(plant, shape, match):
    with pytest.raises(ValueError, match=match):
        torchelbow.rollout(plant, _state(), torch.zeros(shape, dtype=F64))


def test_wrong_control_shape_mujoco(mujocos):
    with pytest.raises(ValueError, match=r"controls must have shape \(B=2, T, U=7\)"):
        mujocos[False].rollout(_state(), torch.zeros(2, 3, 6, dtype=F64))


def test_wrong_dtypes(plant, mujocos):
    with pytest.raises(TypeError, match=r"state\.q is torch\.float32 on cpu; the plant is torch\.float64"):
        plant.check_state(_state(dtype=torch.float32))
    mixed = _state()._replace(act=torch.full((2, 6), 0.1, dtype=torch.float32))
    with pytest.raises(TypeError, match=r"state\.act is torch\.float32"):
        torchelbow.rollout(plant, mixed, _controls())
    with pytest.raises(TypeError, match=r"state\.act is torch\.float32"):
        mujocos[False].rollout(mixed, _controls())
    with pytest.raises(TypeError, match=r"controls is torch\.int64"):
        torchelbow.rollout(plant, _state(), torch.zeros(2, 3, 7, dtype=torch.int64))
    with pytest.raises(TypeError, match=r"state\.q is torch\.int64"):
        plant.check_state(_state()._replace(q=torch.ones(2, dtype=torch.int64)))


def test_not_tensors(plant, mujocos):
    with pytest.raises(TypeError, match="state must be a PlantState, got tuple"):
        plant.check_state((torch.zeros(2, dtype=F64),) * 3)
    with pytest.raises(TypeError, match=r"state\.q must be a torch\.Tensor, got list"):
        plant.check_state(_state()._replace(q=[1.0, 1.0]))
    with pytest.raises(TypeError, match=r"state\.qdot must be a torch\.Tensor, got float"):
        mujocos[False].rollout(_state()._replace(qdot=0.0), _controls())
    with pytest.raises(TypeError, match="controls must be a torch.Tensor, got list"):
        torchelbow.rollout(plant, _state(), [[0.1] * 7])
    with pytest.raises(TypeError, match="controls must be a torch.Tensor, got list"):
        mujocos[False].rollout(_state(), [[0.1] * 7])


def test_initial_state_arguments(plant):
    with pytest.raises(ValueError, match=r"act must be a scalar, \(n_muscles=6,\) or \(batch, n_muscles\)"):
        plant.initial_state(1.0, 0.0, torch.zeros(5, dtype=F64))
    with pytest.raises(TypeError, match="q must be a number or a tensor of numbers"):
        plant.initial_state("one")
    with pytest.raises(ValueError, match=r"state\.qdot must have shape"):
        plant.initial_state(torch.tensor([1.0, 1.2], dtype=F64), torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"state\.q contains NaN"):
        plant.initial_state(float("nan"))
    s = plant.initial_state(1.0, 0.5, 0.1, batch_size=3)  # and the good case
    assert s.q.shape == (3,) and s.act.shape == (3, 6) and s.q.dtype == F64


def test_rollout_arguments(plant, mujocos):
    for run in (torchelbow.rollout, lambda p, *a, **k: mujocos[False].rollout(*a, **k)):
        with pytest.raises(ValueError, match="exactly one of controls"):
            run(plant, _state())
        with pytest.raises(ValueError, match="exactly one of controls"):
            run(plant, _state(), _controls(), controller=lambda obs: None, n_steps=3)
        with pytest.raises(ValueError, match=r"n_steps \(an integer in \[1, [0-9]+\]\) is required with a controller"):
            run(plant, _state(), controller=lambda obs: None)
    with pytest.raises(ValueError, match="n_steps=5 disagrees with controls.shape"):
        torchelbow.rollout(plant, _state(), _controls(T=3), n_steps=5)


def test_joint_range_warning_speaks_elbow_degrees_and_names_the_column(plant):
    """Issue 11 item 10: the warning gives the clinical angle range and the per-trial flag's name."""
    state = plant.initial_state(q=torch.full((2,), 0.01, dtype=F64), qdot=torch.full((2,), -5.0, dtype=F64))
    with pytest.warns(torchelbow.LimitWarning, match=r"2 of 2 rollouts left the joint range \(elbow angle "
                      r"50\.0–180\.0°, q 0–2\.26893 rad\).*left_joint_range\)$"):
        record = torchelbow.rollout(plant, state, torch.zeros(2, 20, plant.n_actuators, dtype=F64))
    assert record.left_joint_range.tolist() == [True, True]
