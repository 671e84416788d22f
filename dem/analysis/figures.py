"""Figures of a study in the layout of the paper's (Zhang & Makse 2005, Figs. 4, 5, 7-13).

Every function takes plain data and an output path, writes one PNG and returns its path.
The per-packing entries are the dicts of :func:`dem.analysis.micromechanics.micromechanics`
(optionally with a ``label``); the series are dicts of arrays or a pandas DataFrame with a
``label`` column. Figures are drawn on a bare Agg canvas, so no global matplotlib backend is
set and nothing is shown on screen.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

MARKERS = "osD^vp<>h*"


def _figure(ncols=1, nrows=1, size=(6.0, 4.2)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path):
    import math

    from matplotlib.ticker import NullFormatter

    path = Path(path)
    for ax in fig.axes:
        # matplotlib labels minor ticks on log axes up to about two decades, where they
        # overprint each other: keep them only under one decade, where they are needed
        for axis, scale, limits in (
            (ax.xaxis, ax.get_xscale(), ax.get_xlim()),
            (ax.yaxis, ax.get_yscale(), ax.get_ylim()),
        ):
            lo, hi = sorted(limits)
            if scale == "log" and lo > 0 and math.log10(hi / lo) > 1.0:
                axis.set_minor_formatter(NullFormatter())
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _colour(k):
    return f"C{k % 10}"


def _array(values):
    return np.asarray([np.nan if v is None else v for v in np.ravel(values)], float)


def _label(entry):
    if entry.get("label"):
        return str(entry["label"])
    p = entry.get("pressure_Pa")
    # a series carries an array of pressures, a single packing a number
    return rf"$\sigma$ = {p:.3g} Pa" if isinstance(p, (int, float)) else ""


def _series_list(series):
    """A list of series dicts from a list, a single dict or a DataFrame with ``label``."""
    if hasattr(series, "groupby"):  # a pandas DataFrame
        if "label" not in series.columns:
            return [{k: series[k].to_numpy() for k in series.columns}]
        return [
            {"label": label, **{k: group[k].to_numpy() for k in group.columns if k != "label"}}
            for label, group in series.groupby("label", sort=False)
        ]
    if isinstance(series, dict):
        return [series]
    return list(series)


def _no_data(ax, text="no data"):
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


def _legend(ax, **kwargs):
    if ax.get_legend_handles_labels()[0]:
        ax.legend(frameon=False, fontsize=8, **kwargs)


def _finish(ax, xlabel, ylabel, *, log="", empty="no data", **legend):
    """Log scales (``log`` holds "x" and/or "y") if anything was drawn, else a note; the
    axis labels (with units) and the legend."""
    if ax.lines:
        if "x" in log:
            ax.set_xscale("log")
        if "y" in log:
            ax.set_yscale("log")
    else:
        _no_data(ax, empty)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    _legend(ax, **legend)


def _fit_value(fit, name):
    v = (fit or {}).get(name)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def plot_equation_of_state(series, path):
    """Pressure and coordination number against phi, and their power laws (paper Fig. 4).

    Parameters
    ----------
    series : list of dict, dict or pandas.DataFrame
        One per compression rate or law: ``label``, ``phi`` (N,), ``pressure_Pa`` (N,) in Pa,
        ``Z`` (N,) with rattlers removed, optional ``verdict`` (N,) in {"jammed",
        "unjammed", "undecided"} (all jammed if absent) and optional ``fit``: a dict with
        ``phi_c``, ``alpha``, ``prefactor`` (Pa) for sigma = prefactor (phi - phi_c)^alpha
        (Eq. 13) and ``Z_c``, ``beta``, ``Z_prefactor`` for Z - Z_c = Z_prefactor
        (phi - phi_c)^beta (Eq. 14). Missing fit values leave their lines out.
    path : str or pathlib.Path

    Returns
    -------
    pathlib.Path

    Notes
    -----
    Jammed states are filled markers; unjammed ones (zero pressure, cannot sit on a log
    axis) are open markers along the bottom of the pressure panel; undecided ones crosses.
    """
    series = _series_list(series)
    fig, axes = _figure(2, 2, size=(10.0, 7.5))
    (ax_p, ax_z), (ax_pl, ax_zl) = axes
    positive = [
        _array(s["pressure_Pa"])[_array(s["pressure_Pa"]) > 0] for s in series if len(s["phi"])
    ]
    positive = np.concatenate(positive) if positive else np.zeros(0)
    floor = positive.min() / 3.0 if positive.size else 1.0
    for k, s in enumerate(series):
        colour, marker, label = _colour(k), MARKERS[k % len(MARKERS)], _label(s)
        phi, p, z = _array(s["phi"]), _array(s["pressure_Pa"]), _array(s["Z"])
        verdict = np.asarray(s.get("verdict", ["jammed"] * phi.size), str)
        if verdict.size != phi.size:
            verdict = np.full(phi.size, "jammed")
        jammed, unjammed = verdict == "jammed", verdict == "unjammed"
        undecided = ~(jammed | unjammed)
        on_log = np.where(p > 0, p, floor)
        ax_p.plot(phi[jammed], p[jammed], marker, color=colour, ls="none", label=label)
        ax_p.plot(
            phi[unjammed],
            np.full(unjammed.sum(), floor),
            marker,
            mfc="none",
            color=colour,
            ls="none",
        )
        ax_p.plot(phi[undecided], on_log[undecided], "x", color=colour, ls="none")
        ax_z.plot(phi[jammed], z[jammed], marker, color=colour, ls="none", label=label)
        ax_z.plot(phi[unjammed], z[unjammed], marker, mfc="none", color=colour, ls="none")
        ax_z.plot(phi[undecided], z[undecided], "x", color=colour, ls="none")
        fit = s.get("fit") or {}
        phi_c = _fit_value(fit, "phi_c")
        if phi_c is None:
            continue
        above = jammed & (phi > phi_c)
        dphi = phi[above] - phi_c
        grid = np.geomspace(dphi.min(), dphi.max(), 50) if dphi.size else np.zeros(0)
        alpha, prefactor = _fit_value(fit, "alpha"), _fit_value(fit, "prefactor")
        ax_pl.loglog(dphi, p[above], marker, color=colour, ls="none", label=label)
        if alpha is not None and prefactor is not None and grid.size:
            line = prefactor * grid**alpha
            ax_pl.loglog(grid, line, "-", color=colour, label=rf"$\alpha$ = {alpha:.2f}")
            ax_p.plot(phi_c + grid, line, "-", color=colour)
        z_c, beta, zpref = (_fit_value(fit, k) for k in ("Z_c", "beta", "Z_prefactor"))
        if z_c is not None:
            ax_z.axhline(z_c, color=colour, ls=":", lw=1)
            dz = z[above] - z_c
            ok = dz > 0
            ax_zl.loglog(dphi[ok], dz[ok], marker, color=colour, ls="none", label=label)
            if beta is not None and zpref is not None and grid.size:
                line = zpref * grid**beta
                ax_zl.loglog(grid, line, "-", color=colour, label=rf"$\beta$ = {beta:.2f}")
                ax_z.plot(phi_c + grid, z_c + line, "-", color=colour)
    ax_p.set_yscale("log")
    ax_p.set_xlabel(r"volume fraction $\phi$")
    ax_p.set_ylabel(r"pressure $\sigma$ (Pa)")
    ax_z.set_xlabel(r"volume fraction $\phi$")
    ax_z.set_ylabel(r"coordination number $Z$ (rattlers removed)")
    ax_pl.set_xlabel(r"$\phi - \phi_c$")
    ax_pl.set_ylabel(r"pressure $\sigma$ (Pa)")
    ax_zl.set_xlabel(r"$\phi - \phi_c$")
    ax_zl.set_ylabel(r"$Z - Z_c$")
    for ax in (ax_pl, ax_zl):
        if not ax.lines:
            _no_data(ax, "no power-law fit")
    for ax in axes.flat:
        _legend(ax)
    fig.suptitle("open: unjammed, x: undecided", fontsize=9)
    return _save(fig, path)


def plot_force_distributions(entries, path, component="normal"):
    """P(f / <f>) on a log scale for several pressures, with the fits (paper Figs. 8a, 8b, 9).

    Parameters
    ----------
    entries : list of dict
        Each with ``normal_force`` or ``tangential_force`` (``x``, ``p``, optional ``fit``
        with curve ``x``, ``p`` and ``exponent``), and ``label`` or ``pressure_Pa``.
    path : str or pathlib.Path
    component : {"normal", "tangential"}

    Returns
    -------
    pathlib.Path
    """
    key = f"{component}_force"
    symbol = "F_n" if component == "normal" else "F_t"
    fig, axes = _figure()
    ax = axes[0, 0]
    measured = []
    for k, entry in enumerate(entries):
        d = entry.get(key)
        if not d or not len(d["x"]):
            continue
        x, p = _array(d["x"]), _array(d["p"])
        shown = p > 0  # empty bins cannot sit on the log axis
        measured.append(p[shown])
        colour = _colour(k)
        ax.plot(
            x[shown], p[shown], MARKERS[k % len(MARKERS)], ms=4, color=colour, label=_label(entry)
        )
        fit = d.get("fit")
        if fit and fit.get("x") is not None:
            lam = _fit_value(fit, "exponent")
            ax.plot(
                _array(fit["x"]),
                _array(fit["p"]),
                "-",
                color=colour,
                lw=1,
                label=rf"fit, $\lambda$ = {lam:.2f}" if lam is not None else "fit",
            )
    if not ax.lines:
        _no_data(ax, f"no {component} forces")
    else:
        ax.set_yscale("log")
        measured = np.concatenate(measured)
        if measured.size:
            # the fit's f^lambda runs off to 0 or infinity at f -> 0; frame the histograms
            ax.set_ylim(measured.min() / 5.0, measured.max() * 3.0)
    ax.set_xlabel(rf"$f = {symbol} / \langle {symbol} \rangle$ (dimensionless)")
    ax.set_ylabel(r"$P(f)$ (probability density in $f$)")
    ax.set_title(rf"{component} forces; fit $P = a f^\lambda e^{{-(1+\lambda) f}}$", fontsize=10)
    _legend(ax)
    return _save(fig, path)


def plot_participation(entries, path):
    """Participation number Gamma against pressure, one line per series (Figs. 8c, 10).

    Parameters
    ----------
    entries : list of dict, dict or pandas.DataFrame
        Series with ``label``, ``pressure_Pa`` (Pa) and ``participation_number`` arrays.
    path : str or pathlib.Path

    Returns
    -------
    pathlib.Path
    """
    fig, axes = _figure()
    ax = axes[0, 0]
    for k, s in enumerate(_series_list(entries)):
        p, gamma = _array(s["pressure_Pa"]), _array(s["participation_number"])
        order = np.argsort(p)
        ok = (p[order] > 0) & np.isfinite(gamma[order])
        ax.plot(
            p[order][ok],
            gamma[order][ok],
            "-" + MARKERS[k % len(MARKERS)],
            color=_colour(k),
            label=_label(s),
        )
    _finish(
        ax,
        r"pressure $\sigma$ (Pa)",
        r"participation number $\Gamma$ (Eq. 11; 1 if homogeneous)",
        log="x",
    )
    return _save(fig, path)


def plot_plasticity(entries, path):
    """P(Sigma) of the plasticity index per compression rate (paper Fig. 5).

    Parameters
    ----------
    entries : list of dict
        Each with ``plasticity_index`` (``x``, ``p``, ``fraction_near_one``; None for
        frictionless or mu = inf packings, which are skipped) and ``label`` or
        ``pressure_Pa``.
    path : str or pathlib.Path

    Returns
    -------
    pathlib.Path
    """
    fig, axes = _figure()
    ax = axes[0, 0]
    for k, entry in enumerate(entries):
        d = entry.get("plasticity_index")
        if not d:
            continue
        frac = d.get("fraction_near_one", d.get("fraction_at_one"))
        label = _label(entry) + (
            f": {100 * frac:.0f} % at $\\Sigma \\geq$ 0.99" if frac is not None else ""
        )
        ax.plot(
            _array(d["x"]),
            _array(d["p"]),
            "-" + MARKERS[k % len(MARKERS)],
            ms=4,
            color=_colour(k),
            label=label,
        )
    ax.set_xlim(0.0, 1.0)
    _finish(
        ax,
        r"plasticity index $\Sigma = F_t / (\mu F_n)$ (dimensionless)",
        r"$P(\Sigma)$ (probability density in $\Sigma$)",
        empty=r"no packing with finite friction $\mu$",
        loc="upper left",
    )
    return _save(fig, path)


def plot_radial_distribution(entries, path):
    """g(r) against r / D with lines at r0, sqrt(3) r0 and 2 r0 (paper Fig. 11).

    Parameters
    ----------
    entries : list of dict
        Each with ``radial_distribution`` (``r_over_D``, ``g``, ``r0_over_D``,
        ``sqrt3_r0_over_D``, ``two_r0_over_D``) and ``label`` or ``pressure_Pa``.
    path : str or pathlib.Path

    Returns
    -------
    pathlib.Path
    """
    fig, axes = _figure(size=(7.0, 4.2))
    ax = axes[0, 0]
    styles = (
        ("r0_over_D", "--", "$r_0$"),
        ("sqrt3_r0_over_D", ":", r"$\sqrt{3} r_0$"),
        ("two_r0_over_D", "-.", "$2 r_0$"),
    )
    for k, entry in enumerate(entries):
        d = entry.get("radial_distribution")
        if not d:
            continue
        colour = _colour(k)
        ax.plot(
            _array(d["r_over_D"]), _array(d["g"]), "-", color=colour, lw=1.2, label=_label(entry)
        )
        for name, ls, text in styles:
            at = d.get(name)
            if at is not None and math.isfinite(at):
                # the peak names go in the legend once, from the first entry
                ax.axvline(at, color=colour, ls=ls, lw=0.8, label=text if k == 0 else None)
    _finish(ax, r"$r / D$ (mean diameters)", r"$g(r)$ (dimensionless)")
    return _save(fig, path)


def plot_contact_numbers(entries, path):
    """P(z) with Gaussian fits, floaters excluded (Figs. 12, 13), and floaters vs pressure.

    Parameters
    ----------
    entries : list of dict
        Each with ``contact_numbers`` (``z``, ``p``, optional ``fit`` with curve ``z``,
        ``p``, ``mean``, ``sd``), ``floater_fraction``, and ``label`` or ``pressure_Pa``.
    path : str or pathlib.Path

    Returns
    -------
    pathlib.Path
    """
    fig, axes = _figure(2, 1, size=(10.0, 4.2))
    ax, ax_f = axes[0]
    pressures, floaters = [], []
    for k, entry in enumerate(entries):
        d = entry.get("contact_numbers")
        if d and len(d["z"]):
            colour = _colour(k)
            z, p = _array(d["z"]), _array(d["p"])
            shown = z > 0  # floaters are excluded: p[0] = 0 by construction
            ax.plot(
                z[shown], p[shown], MARKERS[k % len(MARKERS)], color=colour, label=_label(entry)
            )
            fit = d.get("fit")
            if fit and fit.get("z") is not None:
                ax.plot(
                    _array(fit["z"]),
                    _array(fit["p"]),
                    "-",
                    color=colour,
                    lw=1,
                    label=f"Gaussian, mean {fit['mean']:.2f}, sd {fit['sd']:.2f}",
                )
        if entry.get("pressure_Pa") is not None and entry.get("floater_fraction") is not None:
            pressures.append(entry["pressure_Pa"])
            floaters.append(entry["floater_fraction"])
    _finish(ax, "contacts per particle $z$", "$P(z)$ (fraction of non-floaters)")
    p, f = np.asarray(pressures, float), np.asarray(floaters, float)
    order = np.argsort(p)
    ok = p[order] > 0
    if ok.any():
        ax_f.plot(p[order][ok], 100 * f[order][ok], "-o", color="0.2")
        ax_f.set_xscale("log")
    else:
        _no_data(ax_f)
    ax_f.set_xlabel(r"pressure $\sigma$ (Pa)")
    ax_f.set_ylabel("floaters, no contact (% of particles)")
    return _save(fig, path)


def plot_stress_vs_z(entries, path, z_c=None):
    """Pressure against Z - Z_c on log-log axes, mu = inf packings (paper Fig. 7, Eq. 19).

    Parameters
    ----------
    entries : list of dict, dict or pandas.DataFrame
        Series with ``label``, ``Z`` (rattlers removed) and ``pressure_Pa`` (Pa) arrays,
        optional ``verdict`` (only "jammed" states are drawn) and optional ``fit`` with
        ``Z_c``, and ``exponent`` and ``prefactor`` (Pa) for sigma = prefactor (Z - Z_c)^exponent.
    path : str or pathlib.Path
    z_c : float, optional
        Z_c for series without a fitted one; defaults to 4, the isostatic value of
        perfectly rough spheres in 3D (paper Sec. IV A; Eq. 19 finds 3.98).

    Returns
    -------
    pathlib.Path
    """
    fig, axes = _figure()
    ax = axes[0, 0]
    default = 4.0 if z_c is None else float(z_c)
    used = set()
    for k, s in enumerate(_series_list(entries)):
        colour, marker = _colour(k), MARKERS[k % len(MARKERS)]
        fit = s.get("fit") or {}
        zc = _fit_value(fit, "Z_c")
        zc = default if zc is None else zc
        used.add(round(zc, 3))
        z, p = _array(s["Z"]), _array(s["pressure_Pa"])
        verdict = np.asarray(s.get("verdict", ["jammed"] * z.size), str)
        keep = (z > zc) & (p > 0) & ((verdict == "jammed") if verdict.size == z.size else True)
        dz = z[keep] - zc
        ax.plot(dz, p[keep], marker, color=colour, ls="none", label=_label(s))
        exponent, prefactor = _fit_value(fit, "exponent"), _fit_value(fit, "prefactor")
        if exponent is not None and prefactor is not None and dz.size:
            grid = np.geomspace(dz.min(), dz.max(), 50)
            ax.plot(
                grid,
                prefactor * grid**exponent,
                "-",
                color=colour,
                label=rf"$\sigma \propto (Z - {zc:.2f})^{{{exponent:.2f}}}$",
            )
    if any(len(line.get_xdata()) for line in ax.lines):
        ax.set_xscale("log")
        ax.set_yscale("log")
    else:
        _no_data(ax, "no jammed state with Z > Z_c")
    zc_text = ", ".join(f"{v:g}" for v in sorted(used)) if used else f"{default:g}"
    ax.set_xlabel(rf"$Z - Z_c$ ($Z_c$ = {zc_text}; rattlers removed)")
    ax.set_ylabel(r"pressure $\sigma$ (Pa)")
    ax.set_title(r"$\mu = \infty$", fontsize=10)
    _legend(ax)
    return _save(fig, path)


def plot_pressure_evolution(entries, path):
    """Pressure against time during the relaxation, either side of phi_c (paper Fig. 3).

    Parameters
    ----------
    entries : list of dict
        Each with ``label``, ``step`` (steps since the relaxation began) and
        ``pressure_Pa`` (Pa) arrays, and optional ``phi``; zero pressures are drawn at the
        bottom of the log axis, as the paper's falling curve.
    path : str or pathlib.Path

    Returns
    -------
    pathlib.Path
    """
    fig, axes = _figure()
    ax = axes[0, 0]
    positive = np.concatenate(
        [_array(e["pressure_Pa"])[_array(e["pressure_Pa"]) > 0] for e in entries] or [[]]
    )
    floor = positive.min() / 10 if positive.size else 1e-12
    for k, entry in enumerate(entries):
        p = _array(entry["pressure_Pa"])
        ax.plot(
            _array(entry["step"]),
            np.where(p > 0, p, floor),
            "-" if k % 2 == 0 else "o",
            ms=3,
            color=_colour(k),
            label=_label(entry),
        )
    _finish(ax, "MD steps since the compression stopped", r"pressure $\sigma$ (Pa)", log="y")
    return _save(fig, path)


def pareto_front(cost, error):
    """Indices of the points no other point beats on both cost and error, cheapest first.

    Parameters
    ----------
    cost, error : array_like (n,)
        Wall time (s) and error of each point; points with a non-finite value are left out.

    Returns
    -------
    list of int
    """
    cost, error = _array(cost), _array(error)
    ok = np.flatnonzero(np.isfinite(cost) & np.isfinite(error))
    front, best = [], math.inf
    # cheapest first (ties: the smaller error first), then keep each point that improves
    for k in sorted(ok, key=lambda k: (cost[k], error[k])):
        if error[k] < best:
            front.append(int(k))
            best = error[k]
    return front


def _whole_decades(ax, x, y, forecasts=()):
    """Log limits on whole decades around the data: the major ticks are then labelled and
    the minor ones, which overprint each other, need not be."""
    from matplotlib.ticker import NullFormatter

    x = np.concatenate([x, [w for f in forecasts for w in f[1:]]]) if len(forecasts) else x
    for values, setter, axis in ((x, ax.set_xlim, ax.xaxis), (y, ax.set_ylim, ax.yaxis)):
        values = values[values > 0]
        if values.size:
            setter(
                10 ** math.floor(math.log10(values.min())),
                10 ** math.ceil(math.log10(values.max()) + 1e-9),
            )
        axis.set_minor_formatter(NullFormatter())


def plot_pareto(
    points, metrics, path, title="", forecasts=(), cost_label="CPU time of one worker (s)"
):
    """Error against cost (a time) on log axes, one panel per error metric, the Pareto
    front drawn through the points no other beats on both.

    Parameters
    ----------
    points : list of dict
        Each with ``label``, ``cost_s`` (s), optional ``cost_s_low``/``cost_s_high`` (s, the
        spread over seeds), ``kind`` (``grid``, ``reference`` or ``preset``) and, for each
        metric, ``errors[metric] = (value, low, high)``: the absolute error and its spread
        over seeds (nan where it could not be measured).
    metrics : list of (str, str)
        (key in ``errors``, axis label with its unit).
    path : str or pathlib.Path
    title : str
        Printed above the panels (what was run, where, by which version).
    forecasts : list of (str, float, float)
        (label, lowest and highest forecast time in s) of configurations not run: a band
        each, with no error, since none was measured.
    cost_label : str
        The x axis' label, with its unit.

    Returns
    -------
    pathlib.Path
    """
    ncols = min(3, len(metrics))
    nrows = math.ceil(len(metrics) / ncols)
    fig, axes = _figure(ncols, nrows, size=(4.6 * ncols, 3.9 * nrows))
    style = {"grid": ("o", "C0"), "reference": ("*", "C3"), "preset": ("D", "C2")}
    for ax, (key, ylabel) in zip(axes.flat, metrics):
        cost = _array([p["cost_s"] for p in points])
        err = _array([p["errors"].get(key, (math.nan,) * 3)[0] for p in points])
        # log axes: an error of zero (the reference against itself with one seed; 1e-12 is
        # round-off of its mean) has no place: such a point is a vertical line instead
        zero = np.isfinite(err) & (err <= 1e-12)
        err = np.where(err > 1e-12, err, np.nan)
        for p, c in zip([p for p, z in zip(points, zero) if z], cost[zero]):
            ax.axvline(c, color="C3", ls=":", lw=0.8)
            ax.annotate(
                f"{p['label']}: error 0",
                (c, 0.98),
                rotation=90,
                va="top",
                xycoords=("data", "axes fraction"),
                fontsize=6,
                color="C3",
            )
        for p, c, e in zip(points, cost, err):
            if not (np.isfinite(c) and np.isfinite(e)):
                continue
            marker, colour = style.get(p.get("kind", "grid"), style["grid"])
            lo, hi = (p["errors"][key][1], p["errors"][key][2])
            yerr = [[max(e - lo, 0.0)], [max(hi - e, 0.0)]] if np.isfinite([lo, hi]).all() else None
            xlo, xhi = p.get("cost_s_low", c), p.get("cost_s_high", c)
            ax.errorbar(
                [c],
                [e],
                yerr=yerr,
                xerr=[[c - xlo], [xhi - c]],
                fmt=marker,
                color=colour,
                ms=7 if marker == "*" else 5,
                capsize=2,
                lw=0.8,
            )
            ax.annotate(p["label"], (c, e), fontsize=6, xytext=(3, 3), textcoords="offset points")
        front = pareto_front(cost, err)
        if len(front) > 1:
            ax.step(cost[front], err[front], where="post", color="0.5", lw=0.8, zorder=0)
        for label, low, high in forecasts:
            ax.axvspan(low, high * 1.02, color="C2", alpha=0.25, lw=0)
            ax.annotate(
                f"{label}: forecast, error not measured",
                (low, 0.02),
                rotation=90,
                xycoords=("data", "axes fraction"),
                fontsize=6,
                color="C2",
            )
        _finish(ax, cost_label, ylabel, log="xy", empty="no error measured")
        ax.set_xscale("log")  # forecasts are bands, not lines: the axis is log without them
        _whole_decades(ax, cost[np.isfinite(cost)], err[np.isfinite(err)], forecasts)
    for ax in list(axes.flat)[len(metrics) :]:
        ax.set_visible(False)
    if title:
        import textwrap

        fig.suptitle("\n".join(textwrap.wrap(title, 60 * ncols)), fontsize=8)
    return _save(fig, path)
