"""Muscle paths (E1): tendon length and moment arm of the torch plant against MuJoCo.

MuJoCo's ``d.ten_length`` / ``d.ten_J`` are the reference, on a dense grid over the joint range
that includes both sides of every wrap switch (located by bisection on MuJoCo's wrap status,
``d.wrap_obj`` / ``d.ten_wrapnum``), on random angles (hypothesis), and for the original myo_sim
model and a few compatible variants of the project model. The moment arm must also be the
derivative of the length: autograd dL/dq and a central finite difference.

Measured (mujoco 4.0.1, torch 2.13, x86-64, float64) -- the tolerances below are ~10x these:

* wrap switches of the project model: BRA leaves ``TRI_wrap`` at q = 0.781952 rad (wraps below),
  the three triceps start wrapping it at q = 1.242825 rad (wrap above); docs/physics.md §2 (E1) quotes
  these values.
* far from a switch (> 1e-2 rad): |dL| <= 6.4e-16 m, |dJ| <= 3.9e-16 m/rad.
* close to a switch the wrap arc is tiny and MuJoCo's ``acos`` of a cosine near 1 loses digits
  (in MuJoCo and in torch alike, with different round-off): the length error grows like
  ~8e-18/dist (3e-14 m at dist 1e-4 rad, 3e-12 m at 1e-6) up to about the bound
  r*sqrt(2*eps) = 3.4e-10 m (measured 3.8e-10 m within 1e-6 rad); the moment error stays below
  1.3e-12 m/rad.
* next to a switch the right tangent solution's two tangent segments are nearly collinear and
  MuJoCo's segment-crossing test is decided by round-off; before torchelbow/wrapping.py treated
  nearly parallel segments as not crossing, the torch path took the other tangent solution at
  random within ~1e-8 rad below the BRA switch (2.7 cm length jumps) while MuJoCo stayed
  continuous: ``test_no_jumps_next_to_switches`` samples that band densely.
"""

from __future__ import annotations

import math
import re

import mujoco
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchelbow
from torchelbow.sim.paths import MusclePaths, check_paths_against_mujoco
from torchelbow.sim.wrapping import wrap
from validate.parity import (mujoco_tendon_geometry, mujoco_wrapped_geoms, near_switch_length_tolerance,
                             switch_distance, switch_radius, wrap_switch_angles)

Q_MIN, Q_MAX = 0.0, 2.26893
OFFSETS = 10.0 ** np.arange(-13.0, -1.49, 0.5)  # distances from each switch that are sampled


def tol_moment(dist):
    """The same for the moment arm: 10x the measured min(1.3e-12, 8e-20/dist), plus 4e-15 m/rad
    (measured 3.9e-16 far from switches)."""
    return np.minimum(1.5e-11, 4e-15 + 8e-19 / np.maximum(dist, 1e-300))


def tol_autograd(dist):
    """autograd dL/dq vs the moment: acos' derivative amplifies round-off like 1/dist^2 near a
    switch (measured 2.4e-14 at dist >= 1e-2, 1.6e-12 at >= 1e-3, 9.5e-11 at >= 1e-4 rad)."""
    return 1e-15 + 2e-17 / np.maximum(dist, 1e-300) ** 2


TOL_FD = 3e-10  # central difference, h = 3e-5, dist > 1e-2: measured 2.6e-11 (truncation h^2 L'''/6)


def _grid(switches, n=4001):
    qs = [np.linspace(Q_MIN, Q_MAX, n)]
    for s in switches:
        qs.append(s["below"] - OFFSETS)
        qs.append(s["above"] + OFFSETS)
    q = np.concatenate(qs)
    return np.sort(q[(q >= Q_MIN) & (q <= Q_MAX)])


@pytest.fixture(scope="module")
def paths(model):
    return MusclePaths(model)


@pytest.fixture(scope="module")
def grid(model, paths, wrap_switches):
    q = _grid(wrap_switches)
    with torch.no_grad():
        L, J = paths(torch.as_tensor(q))
    L_mj, J_mj = mujoco_tendon_geometry(model, q)
    return {"q": q, "L": L.numpy(), "J": J.numpy(), "L_mj": L_mj, "J_mj": J_mj, "dist": switch_distance(q, wrap_switches),
            "radius": switch_radius(model, wrap_switches)}


# --------------------------------------------------------------------------- wrap switches
def test_wrap_switches_of_project_model(model, wrap_switches):
    by_tendons = {tuple(s["tendons"]): s for s in wrap_switches}
    assert set(by_tendons) == {("BRA_tendon",), ("TRIlong_tendon", "TRIlat_tendon", "TRImed_tendon")}
    bra = by_tendons[("BRA_tendon",)]
    tri = by_tendons[("TRIlong_tendon", "TRIlat_tendon", "TRImed_tendon")]
    assert bra["geoms"] == tri["geoms"] == ["TRI_wrap"]
    assert bra["above"] - bra["below"] <= 1e-14 and tri["above"] - tri["below"] <= 1e-14
    assert 0.7 < bra["below"] < 0.85 and 1.2 < tri["below"] < 1.3  # measured 0.781952, 1.242825
    g = mujoco.mj_name2id(model.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "TRI_wrap")
    names = [t.name for t in model.tendons]
    below, above = (mujoco_wrapped_geoms(model, q) for q in (bra["below"], bra["above"]))
    assert g in below[names.index("BRA_tendon")] and g not in above[names.index("BRA_tendon")]
    for t in tri["tendons"]:
        below, above = (mujoco_wrapped_geoms(model, q) for q in (tri["below"], tri["above"]))
        assert g not in below[names.index(t)] and g in above[names.index(t)]


def test_grid_covers_both_sides_of_every_switch(model, grid, wrap_switches):
    for s in wrap_switches:
        for lo_q, hi_q in ((s["below"] - 1e-6, s["above"] + 1e-6), (s["below"] - 1e-3, s["above"] + 1e-3)):
            assert np.any(np.isclose(grid["q"], lo_q, rtol=0, atol=1e-15))
            assert np.any(np.isclose(grid["q"], hi_q, rtol=0, atol=1e-15))
            assert mujoco_wrapped_geoms(model, lo_q) != mujoco_wrapped_geoms(model, hi_q)


# --------------------------------------------------------------------------- values
def _assert_close_by_distance(L, L_mj, J, J_mj, dist, radius):
    """Lengths within the acos conditioning bound of the nearest wrap switch (``radius``: its geom's,
    validate.parity.near_switch_length_tolerance), moment arms within :func:`tol_moment`."""
    eL = np.abs(L - L_mj)
    eJ = np.abs(J - J_mj)
    tL = near_switch_length_tolerance(dist, radius)[:, None]
    tJ = tol_moment(dist)[:, None]
    worst_L, worst_J = np.argmax((eL / tL).max(1)), np.argmax((eJ / tJ).max(1))
    assert np.all(eL <= tL), f"length: max err {eL.max():.3e} m, worst at dist {dist[worst_L]:.3e}"
    assert np.all(eJ <= tJ), f"moment: max err {eJ.max():.3e} m/rad, worst at dist {dist[worst_J]:.3e}"


def test_dense_grid_length_and_moment(grid):
    _assert_close_by_distance(grid["L"], grid["L_mj"], grid["J"], grid["J_mj"], grid["dist"], grid["radius"])
    far = grid["dist"] > 1e-2
    print(f"far from switches: max |dL| {np.abs(grid['L'] - grid['L_mj'])[far].max():.2e} m, "
          f"max |dJ| {np.abs(grid['J'] - grid['J_mj'])[far].max():.2e} m/rad")
    assert np.abs(grid["L"] - grid["L_mj"])[far].max() <= 5e-15  # measured 6.4e-16
    assert np.abs(grid["J"] - grid["J_mj"])[far].max() <= 4e-15  # measured 3.9e-16


def test_moment_changes_sign_and_is_nontrivial(grid):
    # flexors shorten with flexion (J < 0), extensors lengthen (J > 0): a check of the sign convention
    names = ("TRIlong", "TRIlat", "TRImed", "BIClong", "BICshort", "BRA")
    J = grid["J_mj"]
    for i, n in enumerate(names):
        assert (J[:, i] > 0).all() if n.startswith("TRI") else (J[:, i] < 0).all(), n
    np.testing.assert_array_less(1e-3, np.abs(grid["J"]).min(0))


@settings(max_examples=150, deadline=None)
@given(q=st.floats(min_value=Q_MIN, max_value=Q_MAX, allow_nan=False))
def test_random_angles(model, paths, wrap_switches, q):
    dist = switch_distance(np.array([q]), wrap_switches)
    with torch.no_grad():
        L, J = paths(torch.tensor([q], dtype=torch.float64))
    L_mj, J_mj = mujoco_tendon_geometry(model, [q])
    _assert_close_by_distance(L.numpy(), L_mj, J.numpy(), J_mj, dist, switch_radius(model, wrap_switches))


def test_no_jumps_next_to_switches(model, paths, wrap_switches):
    """Dense random sampling of 1e-13 ... 1e-5 rad on both sides of every switch (regression test for
    the tangent-solution flips fixed in torchelbow/wrapping.py; measured max error 3.5e-10 m)."""
    rng = np.random.default_rng(0)
    for s in wrap_switches:
        for base, sign in ((s["below"], -1.0), (s["above"], 1.0)):
            q = base + sign * 10.0 ** rng.uniform(-13, -5, 1000)
            with torch.no_grad():
                L, J = paths(torch.as_tensor(q))
            L_mj, J_mj = mujoco_tendon_geometry(model, q)
            _assert_close_by_distance(L.numpy(), L_mj, J.numpy(), J_mj, switch_distance(q, wrap_switches),
                                      switch_radius(model, wrap_switches))


def test_batch_shapes_and_order(model, paths):
    q = torch.linspace(0.1, 2.1, 5, dtype=torch.float64)
    L, J = paths(q)
    assert L.shape == J.shape == (5, len(model.tendons))
    assert [t.name for t in model.tendons] == [f"{n}_tendon" for n in model.muscles.names]


# --------------------------------------------------------------------------- derivative
def test_moment_equals_autograd_derivative(grid, paths, wrap_switches):
    sub = (np.arange(grid["q"].size) % 4 == 0) | (grid["dist"] < 1e-2)  # every 4th point, all near switches
    q = torch.tensor(grid["q"][sub], requires_grad=True)
    L, J = paths(q)
    G = torch.stack([torch.autograd.grad(L[:, t].sum(), q, retain_graph=True)[0] for t in range(L.shape[1])], 1)
    dist = grid["dist"][sub]
    keep = dist >= 1e-4
    err = (G - J).abs().detach().numpy()[keep]
    assert np.all(err <= tol_autograd(dist[keep])[:, None]), f"max err {err.max():.3e}"
    assert err[dist[keep] > 1e-2].max() <= 3e-13  # measured 2.4e-14


def test_moment_equals_central_difference(model, grid, paths):
    h = 3e-5
    far = grid["dist"] > 1e-2
    q = grid["q"][far]
    q = q[(q - h >= Q_MIN) & (q + h <= Q_MAX)][::4]
    with torch.no_grad():
        Lp, _ = paths(torch.as_tensor(q + h))
        Lm, _ = paths(torch.as_tensor(q - h))
        _, J = paths(torch.as_tensor(q))
    fd_torch = (Lp - Lm).numpy() / (2 * h)
    L_mjp, _ = mujoco_tendon_geometry(model, q + h)
    L_mjm, _ = mujoco_tendon_geometry(model, q - h)
    fd_mj = (L_mjp - L_mjm) / (2 * h)
    np.testing.assert_allclose(fd_torch, J.numpy(), rtol=0, atol=TOL_FD)
    np.testing.assert_allclose(fd_mj, J.numpy(), rtol=0, atol=TOL_FD)


# --------------------------------------------------------------------------- the wrap function
def _mujoco_path_points(model, q):
    """Per tendon, MuJoCo's path points as (obj, xyz) pairs (obj -1 = site, >= 0 = geom tangent)."""
    m = model.mj_model
    d = mujoco.MjData(m)
    d.qpos[0] = q
    mujoco.mj_forward(m, d)
    obj = np.asarray(d.wrap_obj).reshape(-1)
    xyz = np.asarray(d.wrap_xpos).reshape(-1, 3)
    out = []
    for t in model.tendons:
        tid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, t.name)
        a, n = int(d.ten_wrapadr[tid]), int(d.ten_wrapnum[tid])
        out.append(list(zip(obj[a:a + n].tolist(), xyz[a:a + n].copy())))
    return d, out


def test_wrap_tangent_points_match_mujoco(model, wrap_switches):
    """torchelbow.sim.wrapping.wrap on MuJoCo's own site/geom poses: same wrap decision, same tangent
    points (measured 2.5e-16 m; 4.0e-13 m at 1e-6 rad from a switch, where the helix height of a
    cylinder depends on the ill-conditioned arc length)."""
    m = model.mj_model
    qs = np.concatenate([np.linspace(Q_MIN, Q_MAX, 181)] + [[s["below"] - 1e-6, s["above"] + 1e-6]
                                                            for s in wrap_switches])
    seen = {True: 0, False: 0}
    for q in qs:
        d, points = _mujoco_path_points(model, q)
        for t, tendon in enumerate(model.tendons):
            k = 0  # index into MuJoCo's points, at the span's first site
            for sp in tendon.spans:
                assert points[t][k][0] == -1
                if sp.wrap_geom < 0:
                    k += 1
                    continue
                mj_wrapped = k + 1 < len(points[t]) and points[t][k + 1][0] == sp.wrap_geom
                T = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
                res = wrap(T(d.site_xpos[sp.site0]), T(d.site_xpos[sp.site1]), T(d.geom_xpos[sp.wrap_geom]),
                           T(d.geom_xmat[sp.wrap_geom].reshape(3, 3)), T(m.geom_size[sp.wrap_geom, 0]),
                           sp.wrap_type, T(d.site_xpos[sp.side_site]) if sp.side_site >= 0 else None)
                assert bool(res.wrapped) == mj_wrapped, (tendon.name, q)
                seen[mj_wrapped] += 1
                if mj_wrapped:
                    tol = 5e-15 if switch_distance(np.array([q]), wrap_switches)[0] > 1e-4 else 5e-12
                    np.testing.assert_allclose(res.point0.numpy(), points[t][k + 1][1], rtol=0, atol=tol)
                    np.testing.assert_allclose(res.point1.numpy(), points[t][k + 2][1], rtol=0, atol=tol)
                    k += 3
                else:
                    k += 1
    assert seen[True] > 100 and seen[False] > 100


def test_half_circle_wrap_length():
    """Antipodal tangent points (cos = -1 exactly): the arc is pi*r, as MuJoCo computes it (this was
    pi/2*r before the fix in torchelbow/wrapping.py)."""
    xml = """<mujoco><worldbody>
      <geom name="c" type="cylinder" size="0.5 0.2"/>
      <site name="a" pos="0.5 -1 0"/><site name="b" pos="-0.5 -1 0"/><site name="s" pos="0 1 0"/>
    </worldbody><tendon><spatial name="t"><site site="a"/><geom geom="c" sidesite="s"/><site site="b"/></spatial>
    </tendon></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    T = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    res = wrap(T([0.5, -1, 0]), T([-0.5, -1, 0]), T([0.0, 0, 0]), torch.eye(3, dtype=torch.float64), T(0.5),
               "cylinder", T([0.0, 1, 0]))
    total = (res.point0 - T([0.5, -1, 0])).norm() + res.length + (T([-0.5, -1, 0]) - res.point1).norm()
    assert bool(res.wrapped)
    assert abs(float(res.length) - 0.5 * math.pi) <= 1e-15
    assert abs(float(total) - d.ten_length[0]) <= 1e-15


# --------------------------------------------------------------------------- other compatible models
def _variant(project_xml, which: str) -> str:
    text = project_xml.read_text()
    bra_on_tri = '<geom geom="TRI_wrap" sidesite="TRI_site_BRA_side"></geom>'
    assert bra_on_tri in text
    if which == "cylinders_without_side_sites":  # shortest-path selection instead of side sites
        return re.sub(r'<geom geom="TRI_wrap" sidesite="[^"]*"></geom>', '<geom geom="TRI_wrap"></geom>', text)
    if which == "bra_on_humerus_sphere":  # a sphere whose wrap plane turns with the forearm site
        text = text.replace('<geom name="TRI_wrap"', '<geom name="BRA_sphere" type="sphere" size="0.016" '
                            'pos="0.0028 -0.2919 -0.0069" group="2"/>\n          <geom name="TRI_wrap"')
        return text.replace(bra_on_tri, '<geom geom="BRA_sphere"></geom>')
    if which == "bra_on_forearm_sphere":  # a wrap geom on the moving body
        text = text.replace('<site name="BRA-P2"', '<geom name="fore_sphere" type="sphere" size="0.012" '
                            'pos="0 0 0" group="2"/>\n            <site name="BRA-P2"')
        return text.replace(bra_on_tri, '<geom geom="fore_sphere"></geom>')
    raise ValueError(which)


def _check_model_parity(model, n=801):
    switches = wrap_switch_angles(model, n_grid=401)
    q = _grid(switches, n)
    with torch.no_grad():
        L, J = MusclePaths(model)(torch.as_tensor(q))
    L_mj, J_mj = mujoco_tendon_geometry(model, q)
    _assert_close_by_distance(L.numpy(), L_mj, J.numpy(), J_mj, switch_distance(q, switches),
                              switch_radius(model, switches))
    return switches


@pytest.mark.parametrize("which", ["cylinders_without_side_sites", "bra_on_humerus_sphere", "bra_on_forearm_sphere"])
def test_compatible_variants(project_xml, which):
    model = torchelbow.load_model(xml=_variant(project_xml, which))
    switches = _check_model_parity(model)
    assert any("BRA_tendon" in s["tendons"] for s in switches)  # the changed path really switches


def test_myo_sim_original_model(model, paths, myo_sim_xml):
    path = myo_sim_xml
    original = torchelbow.load_model(path)
    assert original.muscles.names == model.muscles.names
    assert [t.name for t in original.tendons] == [t.name for t in model.tendons]
    _check_model_parity(original)
    # and it is the same geometry as the project's copy (bit-identical positions, test_assets_model.py)
    q = torch.linspace(Q_MIN, Q_MAX, 301, dtype=torch.float64)
    with torch.no_grad():
        L0, J0 = MusclePaths(original)(q)
        L1, J1 = paths(q)
    np.testing.assert_allclose(L0.numpy(), L1.numpy(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(J0.numpy(), J1.numpy(), rtol=0, atol=1e-15)
    check_paths_against_mujoco(original)


def test_float32_paths_close_to_float64(model, paths):
    q = torch.linspace(Q_MIN, Q_MAX, 201, dtype=torch.float64)
    p32 = MusclePaths(model).to(torch.float32)
    with torch.no_grad():
        L32, J32 = p32(q.float())
        L64, J64 = paths(q)
    assert L32.dtype == torch.float32
    # float32 round-off through the chain: measured 2.2e-7 m / 5.7e-8 m/rad
    np.testing.assert_allclose(L32.double().numpy(), L64.numpy(), rtol=0, atol=3e-6)
    np.testing.assert_allclose(J32.double().numpy(), J64.numpy(), rtol=0, atol=1e-6)


def test_float32_paths_have_no_jump_next_to_a_wrap_switch(model, wrap_switches):
    """Every float32 joint angle within 3e-4 rad of each wrap switch, in both forms (eager stacked
    and traced components): lengths within float32 round-off of float64. The crossing test of the
    tangent segments once rejected the right solution in float32 at 13 of 140 angles up to 1.8e-4
    rad below BRA's switch (a 2.7 cm length jump, 67 N of BRA force in a closed-loop stretch)."""
    from unittest import mock

    p32, p64 = MusclePaths(model, dtype=torch.float32), MusclePaths(model)
    for s in wrap_switches:
        mid = torch.tensor(0.5 * (s["below"] + s["above"]), dtype=torch.float32)
        lo, hi = float(mid - 3e-4), float(mid + 3e-4)
        # every float32 value in [lo, hi]: consecutive bit patterns of positive floats
        bits = torch.arange(torch.tensor(lo).view(torch.int32), torch.tensor(hi).view(torch.int32) + 1, dtype=torch.int32)
        q = bits.view(torch.float32)
        assert q.numel() > 5000
        with torch.no_grad():
            L64, J64 = p64.forward_t(q.double())
            eager = p32.forward_t(q)
            with mock.patch("torch.compiler.is_compiling", return_value=True):
                traced = p32.forward_t(q)
        for L32, J32 in (eager, traced):
            err = (L32.double() - L64).abs()
            assert float(err.max()) <= 2e-5, (s["tendons"], float(q[err.amax(0).argmax()]), float(err.max()))
            assert float((J32.double() - J64).abs().max()) <= 1e-4, s["tendons"]


def test_cylinder_spans_with_and_without_side_sites(project_xml):
    """One geom type, some spans with a side site and some without (BRA's taken away): the wrap
    evaluates them in one call with a per-span mask (this combination was refused before) and
    matches MuJoCo on both sides of every switch."""
    text = project_xml.read_text()
    bra_on_tri = '<geom geom="TRI_wrap" sidesite="TRI_site_BRA_side"></geom>'
    assert bra_on_tri in text
    model = torchelbow.load_model(xml=text.replace(bra_on_tri, '<geom geom="TRI_wrap"></geom>'))
    paths = MusclePaths(model)
    assert paths.wrap_no_side is not None and 0 < int(paths.wrap_no_side.sum()) < paths.n_wrap
    switches = _check_model_parity(model)
    assert any("BRA_tendon" in s["tendons"] for s in switches)


@pytest.mark.parametrize("which", [None, "cylinders_without_side_sites", "bra_on_humerus_sphere",
                                   "bra_on_forearm_sphere", "mixed_side_sites"])
def test_traced_component_form_equals_the_eager_form(project_xml, which):
    """MusclePaths evaluates the spans stacked (eager: few large ops) or on components (under
    torch.compile: one iteration space); both must give bitwise the same lengths and moments."""
    from unittest import mock

    text = project_xml.read_text()
    if which == "mixed_side_sites":
        text = text.replace('<geom geom="TRI_wrap" sidesite="TRI_site_BRA_side"></geom>', '<geom geom="TRI_wrap"></geom>')
    elif which is not None:
        text = _variant(project_xml, which)
    model = torchelbow.load_model(xml=text)
    switches = wrap_switch_angles(model, n_grid=201)
    q = torch.as_tensor(np.concatenate([np.linspace(Q_MIN, Q_MAX, 2001)] +
                                       [np.linspace(s["below"] - 1e-7, s["above"] + 1e-7, 101) for s in switches]))
    for dtype in (torch.float64, torch.float32):
        paths = MusclePaths(model, dtype=dtype)
        with torch.no_grad():
            eager = paths.forward_t(q.to(dtype))
            with mock.patch("torch.compiler.is_compiling", return_value=True):
                traced = paths.forward_t(q.to(dtype))
        assert torch.equal(eager[0], traced[0]) and torch.equal(eager[1], traced[1]), (which, dtype)
