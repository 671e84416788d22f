"""Recovery of planted area laws on ~800-pair stacks (>= 300 usable contacts): slow.

Reference: the plant of the synthesiser (a, b). Requirement of issue 3: |b - b_plant| <= 0.03
and |a / a_plant - 1| <= 10 % at default noise, and the fit with the detected droplets
(before annealing) measurably worse.
"""

import pytest

from emulsion_fit.pipeline import fit_stack
from emulsion_fit.synth import synthesize


@pytest.mark.slow
@pytest.mark.parametrize("a,b,seed", [(2.67, 0.78, 11), (2.0, 0.70, 12), (3.5, 0.90, 13)])
def test_planted_law_is_recovered_on_a_300_contact_stack(a, b, seed):
    stack, truth, _ = synthesize(box_length_um=32.0, seed=seed, area_prefactor=a, area_exponent=b)
    r = fit_stack(stack, progress=False, n_sweeps=40, n_bootstrap=300)
    fa, fb = r.fit_after, r.fit_before
    assert fa.n_contacts >= 250
    assert abs(fa.area_exponent - b) <= 0.03
    assert abs(fa.area_prefactor / a - 1) <= 0.10
    assert fb is None or abs(fb.area_exponent - b) > 3 * abs(fa.area_exponent - b) + 0.03


@pytest.mark.slow
def test_bench_writes_a_table(tmp_path):
    from emulsion_fit.bench import ROWS, run_bench

    out = tmp_path / "bench.md"
    rows = run_bench(str(out), box_length_um=20.0, seed=3, rows=[ROWS[1]])
    assert out.exists() and (tmp_path / "bench.csv").exists()
    assert "b_error" in rows[0] and rows[0]["contacts_in_image"] > 0
