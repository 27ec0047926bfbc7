"""The wide camera's cases of test_uncertainty_mc.py (rational, fisheye, decentred fisheye), in a
file of their own so that the two files run side by side on two cores."""

from __future__ import annotations

import pytest
from test_uncertainty_mc import check_case, params


@pytest.mark.parametrize("case", params("wide"))
def test_reported_uncertainty_is_a_one_sigma(case: str) -> None:
    check_case(case)
