"""do-mpc, the benchmark's outside reference, states the same optimal control problem as lapd.

Needs the benchmark extra (``requirements-bench.txt``, installed by ``scripts/bench.sh``);
skipped without it.
"""

import warnings

import pytest
from numpy.testing import assert_allclose
from test_nmpc import CASES, sine_reference

from lapd_model.parameters import load_model_parameters
from lapd_nmpc.config import NmpcConfig
from lapd_nmpc.nominal_mpc import NominalMPC

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # do-mpc warns about its optional features at import
    pytest.importorskip("do_mpc")

from lapd_sim.do_mpc_reference import DoMpcPlanner


@pytest.mark.parametrize("case", CASES)
def test_do_mpc_finds_lapds_optimum(case):
    """Same model, costs (17)-(18), V and Delta V: do-mpc's plan is lapd ipopt's, to ipopt's tolerance."""
    params = load_model_parameters()
    config = NmpcConfig(tolerance=1e-10)
    ours = NominalMPC(params, NmpcConfig(solver="sqp-condensed", tolerance=1e-10)).plan(*case, sine_reference)
    theirs = DoMpcPlanner(params, config).plan(*case, sine_reference)
    assert ours.solved and theirs.solved
    assert_allclose(theirs.inputs, ours.inputs, atol=1e-6)
    assert_allclose(theirs.errors, ours.errors, atol=1e-7)
