"""The law file (docs/law_file.md): round trip, derived fields, validation, Eq. 8."""

import json
import math
import os

import pytest

from emulsion_fit import StackError
from emulsion_fit.lawfile import (
    derived_force_parameters,
    force_N,
    law_from_fit,
    read_law,
    validate_law,
    write_law,
)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PAPER = os.path.join(ROOT, "fixtures", "laws", "zhang_makse_2005_eq8.json")


def _law(a=2.67, b=0.78):
    return law_from_fit(
        a,
        b,
        123,
        (a * 0.9, a * 1.1),
        (b - 0.02, b + 0.02),
        0.95,
        dict(input_file="x.h5", input_sha256="0" * 64, options={"n_sweeps": 3}),
    )


def test_round_trip_keeps_every_field(tmp_path):
    law = _law()
    p = tmp_path / "law.json"
    write_law(str(p), law)
    back = read_law(str(p))
    assert back == json.loads(json.dumps(law))
    assert back["provenance"]["version"]
    assert back["length_unit_m"] == 1e-6


@pytest.mark.parametrize("a,b", [(2.67, 0.78), (2.0, 0.70), (3.5, 0.90), (1.0, 1.0)])
def test_derived_fields_c_n_and_n_minus_1(a, b):
    # c = (pi/a)^(1/b), n = 1/b, radius exponent n - 1 (Eqs. 5-7)
    law = _law(a, b)
    assert law["force_exponent"] == pytest.approx(1 / b, rel=1e-12)
    assert law["radius_exponent"] == pytest.approx(1 / b - 1, rel=1e-12, abs=1e-12)
    assert law["force_prefactor"] == pytest.approx((math.pi / a) ** (1 / b), rel=1e-12)


def test_paper_numbers_give_eq8_and_match_reference_file():
    # independent reference: the paper's Eq. 8, f = 1.23 sigma R^0.28 xi^1.28
    c, n, n1 = derived_force_parameters(2.67, 0.78)
    assert c == pytest.approx(1.23, abs=0.005)
    assert n == pytest.approx(1.28, abs=0.005) and n1 == pytest.approx(0.28, abs=0.005)
    ref = read_law(PAPER)
    assert ref["force_prefactor"] == pytest.approx(c, rel=1e-9)


def test_force_evaluation_matches_princen_combination():
    # f = (sigma/R) A_mea with A_mea = (pi R xi / a)^(1/b) (Eqs. 5-7), in SI with l = 1 um
    law = _law()
    sigma, R, xi = 9.8e-3, 3.4e-6, 0.2e-6
    A_mea_um2 = (math.pi * 3.4 * 0.2 / 2.67) ** (1 / 0.78)
    expected = sigma / R * A_mea_um2 * 1e-12
    assert force_N(law, sigma, R, xi) == pytest.approx(expected, rel=1e-9)
    assert force_N(law, sigma, R, -1e-7) == 0.0


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("force_prefactor", 1.5, "disagrees"),
        ("area_exponent", -0.5, "area_exponent"),
        ("format", "other", "format"),
        ("n_contacts", -3, "n_contacts"),
    ],
)
def test_validation_names_the_field(field, value, match):
    law = _law()
    law[field] = value
    with pytest.raises(StackError, match=match):
        validate_law(law, "test.json")


def test_exponent_outside_dem_range_is_rejected():
    # dem rejects n outside [0.5, 3]: b = 0.2 gives n = 5
    with pytest.raises(StackError, match="force_exponent"):
        _law(2.67, 0.2)


def test_dem_reads_our_law_file_and_agrees_on_the_force(tmp_path):
    # independent reader: dem's own law-file check (dem/laws.py), and its emulsion law's
    # prefactor c sigma l^(2 - 2n) for f = prefactor R^(n-1) xi^n in SI
    laws = pytest.importorskip("dem.laws")
    law = _law(2.4, 0.8)
    p = tmp_path / "law.json"
    write_law(str(p), law)
    data = laws.read_law_file(str(p))
    assert data["force_exponent"] == law["force_exponent"]
    cl = laws.emulsion(data, 9.8e-3, 3.4e-6)
    R, xi = 3.0e-6, 0.15e-6
    n = law["force_exponent"]
    assert cl.prefactor * R ** (n - 1) * xi**n == pytest.approx(
        force_N(law, 9.8e-3, R, xi), rel=1e-9
    )
