"""lapsim.learn.load: any model file back as its fitted estimator."""

from __future__ import annotations

import numpy as np
import pytest

import lapsim.learn as learn
from lapsim.errors import LapsimError
from lapsim.learn._persist import save_model


def test_load_refuses_unknown_kind_naming_the_field(tmp_path):
    path = save_model(tmp_path / "m.npz", "nonsense", {"a": np.zeros(2)}, {})
    with pytest.raises(LapsimError, match="field 'kind'"):
        learn.load(path)


def test_load_refuses_a_non_model(tmp_path):
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(LapsimError, match="not a lapsim model"):
        learn.load(tmp_path / "x.npz")
