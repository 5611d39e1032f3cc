"""The needle model's geometry table: every row exactly what the per-depth computation gives.

The table replaced a per-depth computation in the estimator's and the MPC's hot path; the study's
figures stand only if it changed nothing, so the comparison is bit for bit, at every grid step.
"""

from __future__ import annotations

import numpy as np
import pytest

from device.config import NeedleModelConfig
from device.needle_model import _GEOMETRY_GRID_M, NeedleModel

FIELDS = ("gram", "gram_inv", "advect", "phi_bar", "phi_bar1", "phi_g", "x_g", "k_no_axial")


@pytest.mark.parametrize("cfg", [NeedleModelConfig(), NeedleModelConfig(modes=3, length_m=0.15, guide_distance_m=0.03)],
                         ids=["default", "3-modes-150mm"])
def test_every_row_of_the_table_is_the_per_depth_computation_to_the_bit(cfg: NeedleModelConfig) -> None:
    model = NeedleModel(cfg)
    keys = round(cfg.length_m / _GEOMETRY_GRID_M) + 1
    mismatched: dict[str, list[int]] = {}
    for key in range(keys):
        for name, got, want in zip(FIELDS, model._geometry(key * _GEOMETRY_GRID_M), model.geometry_at(key),
                                   strict=True):
            if not np.array_equal(got, want):
                mismatched.setdefault(name, []).append(key)
    assert not mismatched, {name: (len(k), k[:5]) for name, k in mismatched.items()}
    # the guide leaves the needle at some depth: both sides of that edge are in the table
    x_g = np.array([float(model._geometry(k * _GEOMETRY_GRID_M)[6]) for k in range(0, keys, 100)])
    assert (x_g > 0).any() and (x_g == 0).any()


def test_depths_outside_the_table_match_the_per_depth_computation() -> None:
    model = NeedleModel(NeedleModelConfig())
    for s_m in (-0.003, 0.0, 0.2 + 3e-5, 0.25):
        key = round(s_m / _GEOMETRY_GRID_M)
        want = model.geometry_at(key)
        for name, got, ref in zip(FIELDS, model._geometry(s_m), want, strict=True):
            assert np.array_equal(got, ref), (s_m, name)
    st = model.statics(0.0605, 1.3)
    assert st.s_m == 0.0605 and np.isfinite(st.q_m).all()


def test_models_of_one_needle_share_one_table() -> None:
    a, b = NeedleModel(NeedleModelConfig()), NeedleModel(NeedleModelConfig())
    assert np.shares_memory(a._geometry(0.05)[0], b._geometry(0.05)[0])
    other = NeedleModel(NeedleModelConfig(tissue_stiffness_n_per_m2=2.0e4))
    assert not np.shares_memory(a._geometry(0.05)[0], other._geometry(0.05)[0])
