"""Figures of stretch experiments (matplotlib, PNG), from a :class:`~torchelbow.experiment.analysis.StretchAnalysis`.

Figures are drawn on :class:`matplotlib.figure.Figure` objects (Agg canvas), never through
``pyplot``'s global state, so importing this module does not change the user's backend.
Angles are clinical (180° = extended); torques are positive when they oppose the extension.

Paper figures (:func:`paper_figures`), laid out as the paper's: ``fig3_reflex_torque.png`` (Fig. 3:
rows length / velocity / force, columns G = 1, 2, 3 reflex torque vs angle and G = 3 vs time),
``fig4_excitation_BIClong_90.png`` (Fig. 4), ``fig5_hybrid_vs_mcpherson.png`` (Fig. 5, RMSE in the
legend), and ``robot_torque_angle.png`` (the robot torque of all four models). Every title
names the protocol profile.
Single-parameter-set figures (:func:`stretch_figures`): ``torque_angle.png``, ``torque_time.png``,
``excitation.png``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import cached_property
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure

from torchelbow.experiment.analysis import StretchAnalysis, load_mcpherson_reference, reference_rmse

__all__ = [
    "velocity_colors",
    "plot_torque_angle_grid",
    "plot_fig3",
    "plot_fig4",
    "plot_fig5",
    "paper_figures",
    "stretch_figures",
    "plot_fit",
]

PAPER_MODELS = ("length", "velocity", "force", "hybrid")
MODEL_COLORS = {"length": "tab:blue", "velocity": "tab:orange", "force": "tab:green", "hybrid": "tab:red",
                "none": "black", "custom": "tab:purple"}
DPI = 120


def velocity_colors(velocities: Sequence[float]) -> dict[float, tuple]:
    """A viridis colour per velocity (slowest dark, fastest yellow)."""
    vs = sorted(set(float(v) for v in velocities))
    cmap = colormaps["viridis"]
    return {v: cmap(0.9 * i / max(1, len(vs) - 1)) for i, v in enumerate(vs)}


def _np(x) -> np.ndarray:
    return x.detach().cpu().double().numpy()


def _save(fig: Figure, path: Path, dpi: int = DPI) -> Path:
    """Write the PNG; its title (the suptitle, or the first axes' title) is also stored in the PNG's
    ``Title`` text chunk, so the profile a figure was made under can be read back."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    title = fig.get_suptitle()
    if not title and fig.axes:
        title = fig.axes[0].get_title()
    fig.savefig(path, dpi=dpi, metadata={"Title": title, "Software": "torchelbow"})
    return path


def _panel_grid(fig: Figure, nrows: int, ncols: int, *, legend_rows: int = 0, left: float = 0.75,
                right: float = 0.2, top: float = 0.6, bottom: float = 0.55, wspace: float = 0.6,
                hspace: float = 0.62, **kw) -> np.ndarray:
    """``fig.subplots(nrows, ncols)`` (squeezed to a 2-D array) with fixed margins and gaps, in inches:
    room for a suptitle (``top``), axes titles and tick labels (``hspace``, ``wspace``), the y label
    (``left``), the bottom row's x label (``bottom``) and ``legend_rows`` rows of a figure legend
    below it (see :func:`_bottom_legend`). A constrained layout measures every label with a draw
    of its own before the real one (~40 % of a 12-panel figure's time here)."""
    width, height = fig.get_size_inches()
    bottom += 0.2 * legend_rows
    axes_w = (width - left - right - wspace * (ncols - 1)) / ncols
    axes_h = (height - top - bottom - hspace * (nrows - 1)) / nrows
    grid = dict(left=left / width, right=1 - right / width, top=1 - top / height, bottom=bottom / height,
                wspace=wspace / axes_w, hspace=hspace / axes_h)
    return fig.subplots(nrows, ncols, squeeze=False, gridspec_kw=grid, **kw)


def _suptitle(fig: Figure, text: str, fontsize: float = 11) -> None:
    """The figure's title, 0.1 inch below its top edge (above the room :func:`_panel_grid` keeps)."""
    fig.suptitle(text, fontsize=fontsize, y=1 - 0.1 / fig.get_size_inches()[1], va="top")


def _title(ax, text: str, **kw) -> None:
    """An axes title at the axes' top (y = 1). Left to matplotlib (y = None), the title is placed by
    measuring the x axis' and y axis' tick labels again at every draw (≈ 7 % of the paper figures'
    time); with the x ticks at the bottom, as on every axes here, it lands at y = 1 all the same."""
    ax.set_title(text, y=1.0, **kw)


def _bottom_legend(fig: Figure, handles, labels, ncol: int) -> None:
    """A figure legend centred below the panels (in the room :func:`_panel_grid` left for it)."""
    fig.legend(handles, labels, loc="lower center", bbox_to_anchor=(0.5, 0.005), ncol=ncol, fontsize=8,
               frameon=False)


def _vlabel(v: float) -> str:
    return f"{v:g} °/s"


class _Series:
    """The result's per-step arrays as numpy, each computed once (the result's properties compute the
    whole batch on every access)."""

    def __init__(self, an: StretchAnalysis):
        self.an = an

    @cached_property
    def n_steps(self) -> np.ndarray:
        return _np(self.an.result.n_steps)

    @cached_property
    def time_s(self) -> np.ndarray:
        return _np(self.an.result.time_s)

    @cached_property
    def angle_deg(self) -> np.ndarray:
        return _np(self.an.result.angle_deg)

    @cached_property
    def feedback_torque_nm(self) -> np.ndarray:
        return _np(self.an.result.feedback_torque_nm)

    @cached_property
    def stretch_mask(self) -> np.ndarray:
        return _np(self.an.result.stretch_mask).astype(bool)

    @cached_property
    def excitation(self) -> np.ndarray:
        return _np(self.an.result.excitation)

    @cached_property
    def activation(self) -> np.ndarray:
        return _np(self.an.result.record.act)

    def trial(self, b: int) -> dict[str, np.ndarray]:
        n = int(self.n_steps[b])
        return dict(t=self.time_s[b, :n], torque=self.feedback_torque_nm[b, :n], excitation=self.excitation[b, :n],
                    activation=self.activation[b, :n])

    def stretch(self, b: int, quantity: str = "reflex") -> tuple[np.ndarray, np.ndarray]:
        """(angle, torque) of trial ``b`` over the stretch movement up to its first maximum angle
        (``StretchResult.stretch_mask``: no backward loops), in time order. ``quantity``: ``"reflex"`` =
        the analysis' reflex torque ``T_s``; ``"total"`` = the robot's feedback torque (paper sign; the
        resistance torque when there is no passive feed-forward)."""
        mask = self.stretch_mask[b]
        y = self.an.reflex_torque_nm[b] if quantity == "reflex" else self.feedback_torque_nm[b]
        return self.angle_deg[b][mask], np.asarray(y)[mask]


def _torque_angle_panel(ax, an: StretchAnalysis, idx: Sequence[int], quantity: str, colors, baseline: bool,
                        series: _Series):
    for b in sorted(idx, key=lambda i: an.metrics[i].velocity_deg_s):
        m = an.metrics[b]
        a, y = series.stretch(b, quantity)
        label = _vlabel(m.velocity_deg_s) + (" (robot saturated)" if m.saturated else "")
        ax.plot(a, y, color=colors[m.velocity_deg_s], lw=1.2, label=label)
    if baseline and quantity == "total" and an.settings.get("reflex_torque_definition") != "reflex-off difference":
        ax.plot(an.baseline.angle_deg, an.baseline.torque_nm, "k--", lw=1.0,
                label=f"$T_e$ (reflexes off, {an.baseline.velocity_deg_s:g} °/s)")
    ax.axhline(0.0, color="0.7", lw=0.6, zorder=0)
    ax.grid(alpha=0.3)


def _total_label(an: StretchAnalysis) -> str:
    comp = getattr(an.result.protocol, "passive_compensation", None) is not None
    return "robot feedback torque (PID) [N·m]" if comp else "resistance torque $T_{total}$ [N·m]"


def plot_torque_angle_grid(an: StretchAnalysis, path: Path, *, quantity: str = "total",
                           models: Sequence[str] = PAPER_MODELS, gains: Sequence[float] = (1.0, 2.0, 3.0),
                           threshold: float = 0.1,
              dpi: int = DPI, series: _Series | None = None) -> Path:
    """Rows = models, columns = gains G (threshold λ), lines = velocities; ``quantity`` is
    ``"total"`` (resistance torque, with the elastic baseline dashed) or ``"reflex"`` (``T_s``)."""
    series = series or _Series(an)
    colors = velocity_colors([m.velocity_deg_s for m in an.metrics])
    baseline = quantity == "total" and an.settings.get("reflex_torque_definition") != "reflex-off difference"
    n_labels = len(colors) + baseline
    ncol = min(6, n_labels)
    fig = Figure(figsize=(4.0 * len(gains), 2.9 * len(models) + 0.6))
    axes = _panel_grid(fig, len(models), len(gains), legend_rows=-(-n_labels // ncol), sharex=True, hspace=0.45)
    ylab = _total_label(an) if quantity == "total" else "reflex torque $T_s$ [N·m]"
    for i, model in enumerate(models):
        for j, g in enumerate(gains):
            ax = axes[i, j]
            idx = an.find(model=model, gain=g, threshold=threshold)
            if idx:
                _torque_angle_panel(ax, an, idx, quantity, colors, baseline=True, series=series)
                sat = sorted(an.metrics[b].velocity_deg_s for b in idx if an.metrics[b].saturated)
                if sat:
                    ax.text(0.02, 0.97, f"robot saturated at {_ranges(sat, colors)} °/s", transform=ax.transAxes,
                            va="top", fontsize=7, color="tab:red",
                            bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=1.0))
            else:
                ax.text(0.5, 0.5, "not simulated", ha="center", va="center", transform=ax.transAxes, color="0.5")
            _title(ax, f"{model}, G = {g:g}, λ = {threshold:g}", fontsize=10)
            if j == 0:
                ax.set_ylabel(ylab, fontsize=9)
            if i == len(models) - 1:
                ax.set_xlabel("elbow angle θ [deg] (180 = extended)", fontsize=9)
    _ramp_xlim(axes.ravel(), an)
    handles, labels = _velocity_legend(axes, colors, an, baseline=baseline)
    _bottom_legend(fig, handles, labels, ncol)
    what = "Robot" if quantity == "total" else "Reflex"
    _suptitle(fig, f"{what} torque vs elbow angle during the stretch" + _profile_title(an))
    return _save(fig, path, dpi)


def _ranges(values: Sequence[float], all_values) -> str:
    """'30–90' for consecutive runs of the sweep's velocities, joined by commas."""
    order = sorted(all_values)
    pos = [order.index(v) for v in values]
    runs, start = [], 0
    for i in range(1, len(pos) + 1):
        if i == len(pos) or pos[i] != pos[i - 1] + 1:
            a, b = values[start], values[i - 1]
            runs.append(f"{a:g}" if a == b else f"{a:g}–{b:g}")
            start = i
    return ", ".join(runs)


def _ramp_xlim(axes, an: StretchAnalysis) -> None:
    """Show the protocol's angle range (± 4°): trials that overshoot it (robot saturated, joint range
    left) are flagged in the summary, not drawn to the end."""
    p = an.result.protocol
    if abs(an.result.ramp_start_s - p.hold_before_s) < 1e-9:
        for ax in axes:
            ax.set_xlim(p.start_deg - 4.0, p.end_deg + 4.0)


def _velocity_legend(axes, colors, an: StretchAnalysis, baseline: bool = True):
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=c, lw=1.5) for c in colors.values()]
    labels = [_vlabel(v) for v in colors]
    if baseline:
        handles.append(Line2D([], [], color="k", ls="--", lw=1.0))
        labels.append(f"$T_e$ (reflexes off, {an.baseline.velocity_deg_s:g} °/s)")
    return handles, labels


FIG3_MODELS = ("length", "velocity", "force")
#: Fig. 5's hybrid variants (G, λ), drawn when the sweep has them at the McPherson velocity
FIG5_VARIANTS = ((1.0, 0.2), (1.0, 0.35), (2.0, 0.35))


def _profile_title(an: StretchAnalysis) -> str:
    """' — <profile> profile' for figure titles (every figure records the profile it was made under)."""
    return f" — {an.result.profile} profile"


def _sweep_trials(an: StretchAnalysis, model: str, gain: float) -> list[int]:
    """Trials of a Table I preset (the model at gain G, its sweep threshold), by velocity."""
    idx = [b for b in an.find(model=model, gain=gain)
           if model != "hybrid" or math.isclose(float(an.metrics[b].threshold_length), 0.1)]
    return sorted(idx, key=lambda i: an.metrics[i].velocity_deg_s)


def _flag_saturated(ax, an: StretchAnalysis, idx, colors) -> None:
    sat = sorted(an.metrics[b].velocity_deg_s for b in idx if an.metrics[b].saturated)
    if sat:
        ax.text(0.02, 0.97, f"robot saturated at {_ranges(sat, colors)} °/s", transform=ax.transAxes,
                va="top", fontsize=7, color="tab:red", bbox=dict(facecolor="white", edgecolor="none", alpha=0.8,
                                                                 pad=1.0))


def plot_fig3(an: StretchAnalysis, path: Path, *, models: Sequence[str] = FIG3_MODELS,
              gains: Sequence[float] = (1.0, 2.0, 3.0), time_gain: float = 3.0,
              dpi: int = DPI, series: _Series | None = None) -> Path:
    """The paper's Fig. 3: rows = length / velocity / force models; columns = reflex torque ``T_s`` vs
    angle at G = 1, 2, 3 (the stretch movement) and ``T_s`` vs time at G = 3; lines = velocities."""
    series = series or _Series(an)
    colors = velocity_colors([m.velocity_deg_s for m in an.metrics])
    ncol = len(gains) + 1
    legend_ncol = min(9, len(colors))
    fig = Figure(figsize=(3.6 * ncol, 2.8 * len(models) + 0.7))
    axes = _panel_grid(fig, len(models), ncol, legend_rows=-(-len(colors) // legend_ncol), left=0.7, wspace=0.5)
    letters = iter("abcdefghijklmnop")
    for i, model in enumerate(models):
        for j, g in enumerate([*gains, time_gain]):
            ax = axes[i, j]
            idx = _sweep_trials(an, model, g)
            vs_time = j == len(gains)
            for b in idx:
                c = colors[an.metrics[b].velocity_deg_s]
                if vs_time:
                    n = int(series.n_steps[b])
                    ax.plot(series.time_s[b, :n], an.reflex_torque_nm[b, :n], color=c, lw=1.0)
                else:
                    a, ts = series.stretch(b)
                    ax.plot(a, ts, color=c, lw=1.1)
            if not idx:
                ax.text(0.5, 0.5, "not simulated", ha="center", va="center", transform=ax.transAxes, color="0.5")
            _flag_saturated(ax, an, idx, colors)
            ax.axhline(0.0, color="0.7", lw=0.6, zorder=0)
            ax.grid(alpha=0.3)
            _title(ax, f"({next(letters)}) {model}, G = {g:g}" + (" vs time" if vs_time else ""), fontsize=9)
            if j == 0:
                ax.set_ylabel("reflex torque $T_s$ [N·m]", fontsize=8)
            if i == len(models) - 1:
                ax.set_xlabel("time [s]" if vs_time else "elbow angle θ [deg] (180 = extended)", fontsize=8)
    _ramp_xlim([axes[i, j] for i in range(len(models)) for j in range(len(gains))], an)
    handles, labels = _velocity_legend(axes, colors, an, baseline=False)
    _bottom_legend(fig, handles, labels, legend_ncol)
    _suptitle(fig, "Fig. 3 — reflex torque of the length-, velocity- and force-dependent models" + _profile_title(an))
    return _save(fig, path, dpi)


def plot_fig4(an: StretchAnalysis, path: Path, *, muscle: str = "BIClong", velocity_deg_s: float = 90.0,
              gains: Sequence[float] = (2.0, 3.0), models: Sequence[str] = FIG3_MODELS,
              dpi: int = DPI, series: _Series | None = None) -> Path:
    """The paper's Fig. 4: excitation (solid) and activation (dotted) of ``muscle`` vs time at one
    velocity, one panel per gain G, lines = models."""
    series = series or _Series(an)
    k = an.result.muscle_names.index(muscle)
    fig = Figure(figsize=(6.0 * len(gains), 4.1))
    axes = _panel_grid(fig, 1, len(gains), legend_rows=1).ravel()
    for ax, g in zip(axes, gains):
        ramp_end = an.result.ramp_start_s
        for model in models:
            idx = [b for b in _sweep_trials(an, model, g)
                   if math.isclose(an.metrics[b].velocity_deg_s, velocity_deg_s, abs_tol=1e-9)]
            if not idx:
                continue
            s = series.trial(idx[0])
            c = MODEL_COLORS.get(model, None)
            ax.plot(s["t"], s["excitation"][:, k], color=c, lw=1.1)
            ax.plot(s["t"], s["activation"][:, k], color=c, lw=0.9, ls=":")
            ramp_end = float(an.result.ramp_end_s[idx[0]])
        ax.axvspan(an.result.ramp_start_s, ramp_end, color="0.92", zorder=0)
        ax.set_ylim(-0.03, 1.05)
        _title(ax, f"{muscle}, {velocity_deg_s:g} °/s, G = {g:g}", fontsize=10)
        ax.set_xlabel("time [s]", fontsize=9)
        ax.set_ylabel("excitation / activation [0–1]", fontsize=9)
        ax.grid(alpha=0.3)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], color=MODEL_COLORS[m], lw=1.5) for m in models]
    labels = list(models)
    handles += [Line2D([], [], color="k", lw=1.1), Line2D([], [], color="k", lw=0.9, ls=":"), Patch(color="0.92")]
    labels += ["excitation", "activation", "stretch"]
    _bottom_legend(fig, handles, labels, len(labels))
    _suptitle(fig, f"Fig. 4 — {muscle} excitation at {velocity_deg_s:g} °/s" + _profile_title(an))
    return _save(fig, path, dpi)


def plot_fig5(an: StretchAnalysis, path: Path, *, velocity_deg_s: float = 90.0,
              variants: Sequence[tuple[float, float]] = FIG5_VARIANTS, reference=None,
              reference_label: str = "McPherson et al. 2019 (patient)",
              dpi: int = DPI, series: _Series | None = None) -> tuple[Path, list[dict[str, object]]]:
    """The paper's Fig. 5: reflex torque ``T_s`` vs angle of the hybrid variants (G, λ) at
    ``velocity_deg_s`` against a reference curve, each variant's RMSE at the reference angles in the
    legend (:func:`~torchelbow.experiment.analysis.reference_rmse`). Returns the path and, per variant
    drawn, ``{"gain", "threshold", "trial", "rmse_nm", "points"}``."""
    series = series or _Series(an)
    ref_a, ref_t = load_mcpherson_reference() if reference is None else reference
    fig = Figure(figsize=(7.2, 4.8), layout="constrained")
    ax = fig.subplots()
    ax.plot(ref_a, ref_t, "o-", color="k", ms=3.5, lw=0.8, label=reference_label)
    cmap = colormaps["plasma"]
    rows = []
    for i, (g, lam) in enumerate(variants):
        idx = an.find(model="hybrid", gain=g, threshold=lam, velocity_deg_s=velocity_deg_s)
        if not idx:
            continue
        b = idx[0]
        a, ts = series.stretch(b)
        rmse, n = reference_rmse(a, ts, ref_a, ref_t)
        rows.append({"gain": g, "threshold": lam, "trial": b, "rmse_nm": rmse, "points": n})
        ax.plot(a, ts, color=cmap(0.1 + 0.75 * i / max(1, len(variants) - 1)), lw=1.6,
                label=f"hybrid G = {g:g}, λ = {lam:g}: RMSE {rmse:.2f} N·m ({n} points)")
    ax.axhline(0.0, color="0.7", lw=0.6, zorder=0)
    ax.set_xlabel("elbow angle θ [deg] (180 = extended)")
    ax.set_ylabel("reflex torque $T_s$ [N·m]")
    _title(ax, f"Fig. 5 — hybrid model at {velocity_deg_s:g} °/s vs patient data" + _profile_title(an),
           fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path, dpi), rows


def paper_figures(an: StretchAnalysis, out_dir: Path, *, on_figure: Callable[[str], None] | None = None,
                  mcpherson_velocity_deg_s: float = 90.0, dpi: int = DPI) -> dict[str, object]:
    """The paper's figures into ``out_dir``: ``fig3_reflex_torque.png``, ``fig4_excitation_<muscle>_<v>.png``,
    ``fig5_hybrid_vs_mcpherson.png`` and ``robot_torque_angle.png`` (the robot torque of all
    four models, with the elastic baseline). Returns ``{"files": [paths], "rmse_nm": float | None,
    "rmse_points": int, "hybrid_trial": int | None, "variants": [...], "rmse_skipped": str | None}``
    (``rmse_nm``: the hybrid G = 2, λ = 0.35 case). The McPherson comparison is made at
    ``mcpherson_velocity_deg_s`` only (the patient data's velocity); without that velocity it is skipped
    and ``rmse_skipped`` says why. Fig. 4 uses the fastest velocity when 90 °/s was not run (named in
    the file). ``on_figure(name)`` is called after each figure (progress)."""
    out_dir = Path(out_dir)
    done = on_figure or (lambda name: None)
    files = []
    series = _Series(an)

    def add(path):
        files.append(path)
        done(Path(path).name)

    add(plot_fig3(an, out_dir / "fig3_reflex_torque.png", dpi=dpi, series=series))
    vs = sorted({m.velocity_deg_s for m in an.metrics})
    v_fig = 90.0 if 90.0 in vs else vs[-1]
    muscle = "BIClong" if "BIClong" in an.result.muscle_names else an.result.muscle_names[0]
    add(plot_fig4(an, out_dir / f"fig4_excitation_{muscle}_{v_fig:g}.png", muscle=muscle, velocity_deg_s=v_fig,
                  dpi=dpi, series=series))
    out: dict[str, object] = {"rmse_nm": None, "rmse_points": 0, "hybrid_trial": None, "variants": [],
                              "rmse_skipped": None}
    if mcpherson_velocity_deg_s not in vs:
        out["rmse_skipped"] = (f"McPherson et al. 2019 measured at {mcpherson_velocity_deg_s:g} deg/s, "
                               "which was not simulated")
    else:
        p, rows = plot_fig5(an, out_dir / "fig5_hybrid_vs_mcpherson.png", velocity_deg_s=mcpherson_velocity_deg_s,
                            dpi=dpi, series=series)
        add(p)
        out["variants"] = rows
        best = [r for r in rows if (r["gain"], r["threshold"]) == (2.0, 0.35)]
        if best:
            out.update(rmse_nm=best[0]["rmse_nm"], rmse_points=best[0]["points"], hybrid_trial=best[0]["trial"])
        else:
            out["rmse_skipped"] = "no hybrid G = 2, lambda = 0.35 trial"
    add(plot_torque_angle_grid(an, out_dir / "robot_torque_angle.png", quantity="total", dpi=dpi,
                               series=series))
    out["files"] = files
    return out


def stretch_figures(an: StretchAnalysis, out_dir: Path, trials: Sequence[int] | None = None, *,
                    on_figure: Callable[[str], None] | None = None, dpi: int = DPI) -> list[Path]:
    """Figures of one parameter set over velocities (``trials``: indices to draw, default all
    trials with a reflex, or all if none has): ``torque_angle.png`` (resistance torque with the
    elastic baseline, and reflex torque), ``torque_time.png``, ``excitation.png`` (reflex muscles)."""
    out_dir = Path(out_dir)
    done = on_figure or (lambda name: None)
    if trials is None:
        trials = [m.trial for m in an.metrics if not m.reflex_off] or [m.trial for m in an.metrics]
    trials = sorted(trials, key=lambda i: an.metrics[i].velocity_deg_s)
    colors = velocity_colors([an.metrics[b].velocity_deg_s for b in trials])
    m0 = an.metrics[trials[0]]
    title = (f"{m0.model}: G_l={_fmt(m0.gain_length)}, G_v={_fmt(m0.gain_velocity)}, G_f={_fmt(m0.gain_force)}, "
             f"λ_l={_fmt(m0.threshold_length)}, λ_v={_fmt(m0.threshold_velocity)}, λ_f={_fmt(m0.threshold_force)}"
             + _profile_title(an))
    files = []

    fig = Figure(figsize=(11.0, 4.3))
    ax1, ax2 = _panel_grid(fig, 1, 2, wspace=0.9, sharex=True).ravel()
    series = _Series(an)
    _torque_angle_panel(ax1, an, trials, "total", colors, baseline=True, series=series)
    _torque_angle_panel(ax2, an, trials, "reflex", colors, baseline=False, series=series)
    ax1.set_ylabel(_total_label(an))
    ax2.set_ylabel("reflex torque $T_s$ [N·m]")
    for ax in (ax1, ax2):
        ax.set_xlabel("elbow angle θ [deg] (180 = extended)")
    for b in trials:
        m = an.metrics[b]
        if math.isfinite(m.onset_angle_deg):
            ts = an.ramp_reflex_torque_nm[b]
            k = int(np.argmax(ts >= an.settings["onset_fraction"] * m.peak_reflex_torque_nm))
            ax2.plot(an.ramp_angle_deg[b][k], ts[k], "v", color=colors[m.velocity_deg_s], ms=6)
    ax1.legend(fontsize=7)
    _title(ax2, "reflex torque $T_s$ (▼ onset)", fontsize=9)
    _title(ax1, "robot torque during the stretch", fontsize=9)
    _suptitle(fig, title, fontsize=10)
    files.append(_save(fig, out_dir / "torque_angle.png", dpi))
    done(files[-1].name)

    fig = Figure(figsize=(8.0, 4.3), layout="constrained")
    ax = fig.subplots()
    for b in trials:
        s = series.trial(b)
        ax.plot(s["t"], s["torque"], color=colors[an.metrics[b].velocity_deg_s], lw=1.0,
                label=_vlabel(an.metrics[b].velocity_deg_s))
    lim = an.result.torque_limit_nm
    ax.axhline(lim, color="tab:red", ls=":", lw=0.8, label=f"robot limit ±{lim:g} N·m")
    ax.axhline(-lim, color="tab:red", ls=":", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(_total_label(an))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    _title(ax, title, fontsize=9)
    files.append(_save(fig, out_dir / "torque_time.png", dpi))
    done(files[-1].name)

    reflex = list(an.result.reflex_muscles)
    fig = Figure(figsize=(4.2 * len(reflex), 3.8))
    axes = _panel_grid(fig, 1, len(reflex), wspace=0.9).ravel()
    for ax, name in zip(axes, reflex):
        k = an.result.muscle_names.index(name)
        for b in trials:
            s = series.trial(b)
            ax.plot(s["t"], s["excitation"][:, k], color=colors[an.metrics[b].velocity_deg_s], lw=1.0,
                    label=_vlabel(an.metrics[b].velocity_deg_s))
        ax.set_ylim(-0.03, 1.05)
        _title(ax, f"{name} excitation", fontsize=10)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("excitation [0–1]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    _suptitle(fig, title, fontsize=10)
    files.append(_save(fig, out_dir / "excitation.png", dpi))
    done(files[-1].name)
    return files


def _fmt(v) -> str:
    if isinstance(v, tuple):
        return "/".join(f"{x:g}" for x in v)
    return f"{v:g}"


def plot_fit(curves, fitted, initial, result, path: Path, dpi: int = DPI, profile: str = "custom") -> Path:
    """Fitted (and initial) simulated reflex torque ``T_s`` vs angle against the reference curves.

    ``fitted``/``initial``: per reference curve, ``(angle_deg, T_s)`` arrays of the best parameter set
    and of the starting point (from :meth:`torchelbow.experiment.fitting.StretchLoss.reflex_curves`)."""
    fig = Figure(figsize=(7.0, 4.6), constrained_layout=True)
    ax = fig.subplots()
    colors = velocity_colors([c.velocity_deg_s for c in curves])
    for c, (a_fit, t_fit), (a_init, t_init) in zip(curves, fitted, initial):
        col = colors[c.velocity_deg_s]
        ax.plot(c.angle_deg, c.torque_nm, "o", color=col, ms=4, label=f"reference {_vlabel(c.velocity_deg_s)}")
        ax.plot(a_fit, t_fit, "-", color=col, lw=2, label=f"fitted {_vlabel(c.velocity_deg_s)}")
        ax.plot(a_init, t_init, ":", color=col, lw=1.2, label=f"initial {_vlabel(c.velocity_deg_s)}")
    params = ", ".join(f"{k} = {v:.3g}" for k, v in result.params.items())
    _title(ax, f"fit ({profile} profile): {params}\n"
               f"RMSE = {result.rmse_nm:.2f} N·m (initial {result.initial_rmse_nm:.2f} N·m)",
           fontsize=9)
    ax.set_xlabel("elbow angle [deg] (180 = extended)")
    ax.set_ylabel("reflex torque $T_s$ [N·m] (+ opposes extension)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, path, dpi)
