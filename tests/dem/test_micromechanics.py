"""Micromechanics of stored packings against closed forms, and the study figures.

References: hand-built contact networks whose Gamma (Eq. 11) and Sigma (Eq. 12) follow by
hand; a slightly compressed simple cubic lattice, whose stress is sum r F / (3V) with one
bond per particle and axis, whose contact number is 6 for every particle and whose g(r)
first peaks at the lattice spacing. No engine runs here: the run files are written by hand.
"""

import json
import math

import h5py
import numpy as np
import pytest

from dem import measure
from dem.analysis import figures
from dem.analysis.micromechanics import (
    contact_number_statistics,
    floater_fraction,
    force_statistics,
    load_packing,
    micromechanics,
    plasticity_statistics,
    radial_distribution_peaks,
)
from dem.io import PackingFileError

SPACING = 1e-4  # m, lattice constant a
COMPRESSION = 0.01  # D = a (1 + 1 %): each bond overlaps by xi = a / 200
AXIS_FORCE_N = (1e-3, 2e-3, 3e-3)  # F_n on bonds along x, y, z
FRICTION = 0.5


def network(pairs, normal_force, tangential_force=None, n_particles=None):
    """A contact network from pairs alone; geometry is irrelevant to Gamma, Sigma and z."""
    i, j = np.array(pairs, np.int64).T
    m = i.size
    branch = np.tile([1e-4, 0.0, 0.0], (m, 1))
    ft = np.zeros((m, 3)) if tangential_force is None else np.asarray(tangential_force, float)
    return measure.ContactNetwork(
        i,
        j,
        branch,
        np.full(m, 1e-6),
        np.full(m, 5e-5),
        np.asarray(normal_force, float),
        ft,
        n_particles=n_particles or int(max(i.max(), j.max())) + 1,
    )


def chain(m):
    return [(k, k + 1) for k in range(m)]


def test_participation_number_is_one_for_equal_forces():
    """Gamma = 1 when every contact carries the same force (Eq. 11: q_i = 1/M)."""
    assert measure.participation_number(network(chain(10), np.full(10, 3e-3))) == pytest.approx(1)


def test_participation_number_is_one_over_m_for_one_loaded_contact():
    """Gamma = 1/M when a single contact of M carries all the force (q = (1, 0, ..., 0))."""
    f = np.zeros(10)
    f[4] = 3e-3
    assert measure.participation_number(network(chain(10), f)) == pytest.approx(1 / 10)


def test_plasticity_fraction_on_a_known_network():
    """Sigma = |F_t| / (mu F_n) = (1, 1, 0.5, 0.2) by construction: half on the cone.

    The second contact sits on the cone only up to rounding (as a Coulomb-capped spring
    does); it must count as Sigma = 1 and land in the last bin of P(Sigma)."""
    fn = np.array([1.0, 2.0, 1.0, 4.0])
    ft_magnitude = FRICTION * fn * np.array([1.0, 1.0 + 1e-14, 0.5, 0.2])
    ft = np.zeros((4, 3))
    ft[:, 1] = ft_magnitude
    d = plasticity_statistics(network(chain(4), fn, ft), FRICTION, bins=10)
    assert d["fraction_at_one"] == pytest.approx(0.5)
    assert d["fraction_near_one"] == pytest.approx(0.5)
    # a contact left just inside the cone by the relaxation counts within 1 %, not at 1
    inside = ft.copy()
    inside[2, 1] = FRICTION * fn[2] * 0.995
    near = plasticity_statistics(network(chain(4), fn, inside), FRICTION, bins=10)
    assert near["fraction_at_one"] == pytest.approx(0.5)
    assert near["fraction_near_one"] == pytest.approx(0.75)
    assert d["n_contacts"] == 4
    width = d["x"][1] - d["x"][0]
    assert np.sum(d["p"]) * width == pytest.approx(1.0)
    assert d["p"][-1] * width == pytest.approx(0.5)
    assert plasticity_statistics(network(chain(4), fn, ft), 0.0) is None
    assert plasticity_statistics(network(chain(4), fn, ft), math.inf) is None


def cubic_lattice(n_side=4, friction=FRICTION):
    """Simple cubic lattice with one bond per particle and axis (3N contacts, z = 6).

    Bonds along x carry a tangential force mu F_n along y (Sigma = 1); it adds to sigma_xy
    only, so the pressure stays the closed form P = (F_x + F_y + F_z) / (3 a^2)."""
    a = SPACING
    cells = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    position = (cells + 0.5) * a
    index = {tuple(c): k for k, c in enumerate(cells)}
    box = n_side * a
    radius = np.full(len(cells), 0.5 * a * (1 + COMPRESSION))
    rows = []
    for k, c in enumerate(cells):
        for axis in range(3):
            step = np.zeros(3, int)
            step[axis] = 1
            q = index[tuple((c + step) % n_side)]
            i, j = min(k, q), max(k, q)
            branch = position[i] - position[j]
            branch -= box * np.rint(branch / box)
            ft = np.zeros(3)
            if axis == 0 and 0 < friction < math.inf:
                ft[1] = friction * AXIS_FORCE_N[0]
            rows.append((i, j, branch, AXIS_FORCE_N[axis], ft))
    i, j, branch, fn, ft = (np.array(col) for col in zip(*rows))
    overlap = 0.5 * (radius[i] + radius[j] - np.linalg.norm(branch, axis=1))
    return dict(
        position=position,
        radius=radius,
        box_length=box,
        i=i,
        j=j,
        branch=branch,
        overlap=overlap,
        normal_force=fn,
        tangential_force=ft,
    )


def write_run_file(path, lattice, law):
    """The run format of dem.io as any engine could write it (no /state, no /timeseries)."""
    with h5py.File(path, "w") as f:
        f["position"] = lattice["position"]
        f["radius"] = lattice["radius"]
        f.attrs["box_length"] = lattice["box_length"]
        c = f.create_group("contacts")
        c["i"], c["j"] = lattice["i"], lattice["j"]
        c["branch_vector"] = lattice["branch"]
        c["overlap"] = lattice["overlap"]
        c["normal_force"] = lattice["normal_force"]
        c["tangential_force"] = lattice["tangential_force"]
        f.attrs["law_json"] = json.dumps(law)
        f.attrs["summary_json"] = json.dumps({"pressure_Pa": 1.0, "coordination_number": 6.0})
        f.attrs["scene_toml"] = ""
        f.attrs["seed"] = 1
        f.attrs["version"] = "test"
        f.attrs["status"] = "jammed"
    return path


HERTZ = {"law": "hertz_mindlin", "friction": FRICTION}


@pytest.fixture
def lattice_file(tmp_path):
    return write_run_file(tmp_path / "lattice.h5", cubic_lattice(), HERTZ)


def test_load_packing_round_trip_on_a_compressed_cubic_lattice(lattice_file):
    """Stored contacts come back as a network with z = 6 everywhere, R_eff = R, and the
    pressure sum r F / (3V) = (F_x + F_y + F_z) / (3 a^2) computed by hand."""
    lat = cubic_lattice()
    record = load_packing(lattice_file)
    net = record.network
    n = len(lat["radius"])
    assert net.n_particles == n and net.n_contacts == 3 * n
    assert np.all(net.contacts_per_particle == 6)
    np.testing.assert_allclose(net.r_eff, lat["radius"][0])
    np.testing.assert_allclose(net.overlap, 0.5 * SPACING * COMPRESSION)
    np.testing.assert_array_equal(net.tangential_force, lat["tangential_force"])
    assert record.pressure_Pa == pytest.approx(sum(AXIS_FORCE_N) / (3 * SPACING**2))
    sphere = 4 / 3 * math.pi * lat["radius"][0] ** 3
    assert record.phi == pytest.approx(n * sphere / lat["box_length"] ** 3)
    assert record.friction == FRICTION
    assert record.summary["coordination_number"] == 6.0
    assert record.box_length == lat["box_length"]


def test_a_file_without_stored_contacts_is_refused(tmp_path):
    """The analysis never re-runs a law: a packing without /contacts cannot be measured."""
    path = write_run_file(tmp_path / "run.h5", cubic_lattice(), HERTZ)
    with h5py.File(path, "a") as f:
        del f["contacts"]
    with pytest.raises(PackingFileError, match="/contacts"):
        load_packing(path)


@pytest.mark.parametrize(
    "law, friction",
    [
        ({"law": "hertz_mindlin", "friction": "inf"}, math.inf),
        ({"law": "hertz_mindlin", "friction": 0.0}, 0.0),
        ({"law": "emulsion", "force_exponent": 1.28}, 0.0),
    ],
)
def test_friction_is_read_from_the_law(tmp_path, law, friction):
    """law_json writes mu as a number or "inf"; emulsion and linear laws are frictionless."""
    path = write_run_file(tmp_path / "run.h5", cubic_lattice(friction=friction), law)
    assert load_packing(path).friction == friction


def test_g_of_r_first_peak_at_the_lattice_spacing(lattice_file):
    """The first shell of a simple cubic lattice is at a, though g(sqrt 2 a) is as high."""
    record = load_packing(lattice_file)
    d = radial_distribution_peaks(record.position, record.radius, record.box_length, bins=200)
    diameter = 2 * record.radius[0]
    width = d["r_over_D"][1] - d["r_over_D"][0]
    assert abs(d["r0_over_D"] - SPACING / diameter) <= width
    assert d["sqrt3_r0_over_D"] == pytest.approx(math.sqrt(3) * d["r0_over_D"])
    assert d["two_r0_over_D"] == pytest.approx(2 * d["r0_over_D"])
    assert d["r_over_D"][-1] * diameter < record.box_length / 2  # the minimum image's reach


def test_floater_fraction_counts_particles_without_contact():
    """Particles 4..9 of 10 touch nothing: 60 % floaters (paper Sec. IV B 2)."""
    net = network(chain(3), np.ones(3), n_particles=10)
    assert floater_fraction(net) == pytest.approx(0.6)


def test_contact_number_gaussian_fit_excludes_floaters():
    """A star (centre z = 5, five leaves z = 1), a triangle (z = 2) and four floaters: P(z)
    and the Gaussian fit run over the 9 non-floaters only, mean z = 16 / 9."""
    pairs = [(0, k) for k in range(1, 6)] + [(6, 7), (7, 8), (6, 8)]
    net = network(pairs, np.ones(len(pairs)), n_particles=13)
    d = contact_number_statistics(net)
    np.testing.assert_allclose(d["p"], [0, 5 / 9, 3 / 9, 0, 0, 1 / 9])
    assert d["mean"] == pytest.approx(16 / 9)
    assert d["fit"]["mean"] == pytest.approx(16 / 9)
    assert d["fit"]["n"] == 9


def test_micromechanics_of_the_lattice(lattice_file):
    """The assembled dict: Z = 6, no floaters, P(z = 6) = 1, one third of contacts (the x
    bonds) on the Coulomb cone, pressure from the contacts, strict JSON."""
    out = micromechanics(lattice_file)
    json.dumps(out, allow_nan=False)
    assert out["coordination_number"] == 6.0
    assert out["coordination_number_rattlers_removed"] == 6.0
    assert out["floater_fraction"] == 0.0
    assert out["contact_numbers"]["p"][6] == 1.0
    assert out["plasticity_index"]["fraction_at_one"] == pytest.approx(1 / 3)
    assert out["pressure_Pa"] == pytest.approx(sum(AXIS_FORCE_N) / (3 * SPACING**2))
    assert out["normal_force"]["n_forces"] == out["n_contacts"] == 192
    assert out["tangential_force"] is not None
    # |F| per bond along x, y, z, one bond per particle and axis:
    # Gamma = (sum f)^2 / (M sum f^2) = (f_x + f_y + f_z)^2 / (3 (f_x^2 + f_y^2 + f_z^2))
    f = np.array(AXIS_FORCE_N) * [math.hypot(1, FRICTION), 1, 1]
    assert out["participation_number"] == pytest.approx(f.sum() ** 2 / (3 * np.sum(f**2)))


def test_force_fit_recovers_lambda_and_shares_the_histogram_units():
    """Forces drawn from P(f) = a f exp(-2 f) (lambda = 1, a Gamma density of shape 2) give
    back lambda = 1; with half the tangential forces zero (fresh contacts) the curve, in
    units of the mean of all forces, carries the weight 1/2 of the positive ones."""
    m = 4000
    f = np.random.default_rng(0).gamma(2.0, 1e-3, m)
    ft = np.zeros((m, 3))
    ft[::2, 2] = f[::2]
    net = network(chain(m), f, ft)
    normal = force_statistics(net, "normal")
    lo, hi = normal["fit"]["exponent_interval"]
    assert lo < 1.0 < hi
    tangential = force_statistics(net, "tangential")
    x, p = tangential["fit"]["x"], tangential["fit"]["p"]
    assert np.sum(0.5 * (p[1:] + p[:-1]) * np.diff(x)) == pytest.approx(0.5, abs=0.01)


def _distribution(x0=0.1, n=8):
    x = np.linspace(x0, 3.0, n)
    return {"x": x, "p": np.exp(-x)}


def _entry(pressure_Pa, fits=True):
    x = np.linspace(0.05, 3.0, 20)
    curve = {"exponent": 0.3, "prefactor": 1.2, "x": x, "p": 1.2 * x**0.3 * np.exp(-1.3 * x)}
    gauss = {"mean": 6.2, "sd": 1.1, "n": 50, "z": np.linspace(2, 10, 40)}
    gauss["p"] = np.exp(-0.5 * ((gauss["z"] - 6.2) / 1.1) ** 2) / (1.1 * math.sqrt(2 * math.pi))
    r = np.linspace(0.01, 3.2, 100)
    return {
        "pressure_Pa": pressure_Pa,
        "floater_fraction": 0.05,
        "normal_force": {**_distribution(), "fit": curve if fits else None},
        "tangential_force": {**_distribution(0.0), "fit": None},
        "plasticity_index": {
            "x": np.linspace(0.05, 0.95, 10),
            "p": np.ones(10),
            "fraction_at_one": 0.2,
        },
        "contact_numbers": {
            "z": np.arange(9),
            "p": [0, 0, 0, 0.1, 0.2, 0.4, 0.2, 0.1, 0],
            "fit": gauss if fits else None,
        },
        "radial_distribution": {
            "r_over_D": r,
            "g": 1 + np.exp(-((r - 1) ** 2) / 0.01),
            "r0_over_D": 1.0,
            "sqrt3_r0_over_D": math.sqrt(3),
            "two_r0_over_D": 2.0,
        },
    }


def _series(fit):
    phi = np.array([0.62, 0.64, 0.65, 0.66, 0.68])
    return {
        "label": "1.5e-3 m/s",
        "phi": phi,
        "pressure_Pa": np.array([0.0, 0.0, 2.0, 10.0, 40.0]),
        "Z": np.array([0.0, 5.0, 6.3, 6.8, 7.4]),
        "participation_number": np.array([0.2, 0.25, 0.3, 0.5, 0.7]),
        "verdict": ["unjammed", "undecided", "jammed", "jammed", "jammed"],
        "fit": fit,
    }


EOS_FIT = {
    "phi_c": 0.645,
    "alpha": 1.25,
    "prefactor": 1e3,
    "Z_c": 6.0,
    "beta": 0.5,
    "Z_prefactor": 8.0,
    "exponent": 3.7,
}
FIGURES = [
    ("plot_equation_of_state", "series"),
    ("plot_force_distributions", "entries"),
    ("plot_participation", "series"),
    ("plot_plasticity", "entries"),
    ("plot_radial_distribution", "entries"),
    ("plot_contact_numbers", "entries"),
    ("plot_stress_vs_z", "series"),
]


@pytest.mark.parametrize("name, kind", FIGURES)
@pytest.mark.parametrize("with_fits", [False, True], ids=["no-fits", "fits"])
def test_figure_writes_a_png(tmp_path, name, kind, with_fits):
    """Each figure draws from plain data: one entry without fits, or two with fits."""
    if kind == "series":
        data = [_series(EOS_FIT if with_fits else None)]
        if with_fits:
            data.append({**_series({"phi_c": 0.6, "Z_c": 4.0}), "label": "other"})
    else:
        data = [_entry(5.0, with_fits)] + ([_entry(50.0)] if with_fits else [])
    path = getattr(figures, name)(data, tmp_path / f"{name}.png")
    assert path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tangential_force_figure_and_dataframe_series(tmp_path):
    """The tangential panel of Fig. 8b, and series given as a pandas DataFrame."""
    import pandas as pd

    path = figures.plot_force_distributions([_entry(5.0)], tmp_path / "t.png", "tangential")
    assert path.stat().st_size > 1000
    s = _series(None)
    frame = pd.DataFrame(
        {k: s[k] for k in ("phi", "pressure_Pa", "Z", "verdict", "participation_number")}
    ).assign(label="a")
    assert figures.plot_equation_of_state(frame, tmp_path / "eos.png").stat().st_size > 1000
    assert figures.plot_participation(frame, tmp_path / "gamma.png").stat().st_size > 1000


def test_pressure_evolution_figure_draws_a_decay_to_zero(tmp_path):
    """Fig. 3: a jammed packing's pressure levels off, an unjammed one's falls to zero
    (drawn at the floor of the log axis)."""
    step = np.arange(0, 20001, 500)
    entries = [
        {"label": "jammed", "step": step, "pressure_Pa": 10.0 + 5.0 * np.exp(-step / 3e3)},
        {"label": "unjammed", "step": step, "pressure_Pa": np.where(step < 1e4, 1.0, 0.0)},
    ]
    path = figures.plot_pressure_evolution(entries, tmp_path / "fig3.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
