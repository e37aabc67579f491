"""The one estimator contract of lapsim.learn: declared parameters checked at fit time, sklearn clone,
one fitted check, and save/load through lapsim.learn.load giving the same predictions."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from sklearn.base import clone

import lapsim.learn as learn
from lapsim.errors import LapsimError
from lapsim.learn.averaging import CurveAverager
from lapsim.learn.base import Estimator
from lapsim.learn.gmr import GMRModel
from lapsim.learn.keypoints import KeypointModel
from lapsim.learn.recognition import CompletionRecognizer
from lapsim.learn.tpgmm import TPGMMModel

ESTIMATORS = (GMRModel, KeypointModel, CompletionRecognizer, CurveAverager, TPGMMModel)


def _curves(m=3, T=60, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(m):
        s = np.linspace(0.0, 1.0, T + 5 * k)
        out.append(np.stack([np.sin(3 * s), np.cos(2 * s), s ** 2], axis=1) + rng.normal(0, 0.01, (s.size, 3)))
    return out


def _pairs(n=3, seed=1):
    rng = np.random.default_rng(seed)
    manual = [rng.normal(0.0, 1.0, (30 + 3 * k, 4)) for k in range(n)]
    automated = [rng.normal(3.0, 1.0, (25 + 2 * k, 4)) for k in range(n)]
    return manual, automated


def _frames(curves, seed=2):
    """Two frames per curve: a rotation about the third axis and a shift; a scaling with a shift."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in curves:
        a = rng.uniform(-1, 1)
        c, s = np.cos(a), np.sin(a)
        out.append(([np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.diag(rng.uniform(0.5, 2.0, 3))],
                    [rng.normal(0, 0.1, 3), rng.normal(0, 0.1, 3)]))
    return out


def _fitted(cls):
    if cls is GMRModel:
        return GMRModel(primitives="kmeans", n_components=3).fit(_curves(), rate=10.0)
    if cls is KeypointModel:
        return KeypointModel(n_keypoint_clusters=4, n_symbols=8, rate=20.0).fit(_curves(T=80))
    if cls is CompletionRecognizer:
        return CompletionRecognizer(n_states_manual=2, n_states_auto=2, n_iter=2, rate=20.0).fit(*_pairs())
    if cls is TPGMMModel:
        return TPGMMModel(n_components=3).fit(_curves(), _frames(_curves()), frame_names=["a", "b"])
    return CurveAverager(rate=20.0).fit(_curves())


def _predictions(model):
    if isinstance(model, GMRModel):
        return model.predict()
    if isinstance(model, KeypointModel):
        return model.generalized_trajectory_, model.symbols(_curves(1, T=70, seed=5)[0])
    if isinstance(model, TPGMMModel):
        return model.predict(_frames([0], seed=9)[0])
    if isinstance(model, CompletionRecognizer):
        return (model.theta(np.concatenate(_pairs(1, seed=7)[0] + _pairs(1, seed=7)[1])),)
    return (model.execute(np.array([0.1, 0.2, 0.3])),)


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_every_parameter_is_declared_once(cls):
    assert issubclass(cls, Estimator)
    init = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    assert sorted(cls._parameters) == sorted(init)
    assert set(cls().get_params()) == set(init)


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_clone_unfitted_and_fitted(cls):
    for model in (cls(), _fitted(cls)):
        twin = clone(model)
        assert type(twin) is cls and twin.get_params(deep=True) == model.get_params(deep=True)
        with pytest.raises(LapsimError, match=f"{cls.__name__} is not fitted; call fit first"):
            twin.save("never-written.npz")


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_save_load_round_trip_through_learn_load(cls, tmp_path):
    model = _fitted(cls)
    path = model.save(tmp_path / "model.npz")
    back = learn.load(path)
    assert type(back) is cls and back.model_kind == cls.model_kind
    assert back.get_params() == model.get_params()
    assert back.n_features_in_ == model.n_features_in_
    assert back.meta_["params"] == cls.load(path).meta_["params"]
    for a, b in zip(_predictions(model), _predictions(back)):
        np.testing.assert_array_equal(a, b)
    # saved again, the same bytes
    assert back.save(tmp_path / "again.npz").read_bytes() == path.read_bytes()


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_two_fits_with_the_same_seed_save_the_same_bytes(cls, tmp_path):
    """A model file depends on the data, the parameters and the seed only (no timings, no clock)."""
    a = _fitted(cls).save(tmp_path / "a.npz").read_bytes()
    b = _fitted(cls).save(tmp_path / "b.npz").read_bytes()
    assert a == b


BAD = {
    GMRModel: ("variance", 1.5),
    KeypointModel: ("n_symbols", 1),
    CompletionRecognizer: ("beta", 1.0),
    CurveAverager: ("max_iter", 0),
    TPGMMModel: ("n_components", 0),
}


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_bad_parameter_is_refused_at_fit_naming_it(cls):
    name, value = BAD[cls]
    model = cls(**{name: value})  # __init__ only stores
    assert getattr(model, name) == value
    good = _fitted(cls)
    with pytest.raises(LapsimError, match=f"{cls.__name__}: parameter {name} must be"):
        if cls is GMRModel:
            model.fit(_curves(), rate=10.0)
        elif cls is KeypointModel:
            model.fit(_curves(T=80))
        elif cls is CompletionRecognizer:
            model.set_params(rate=20.0).fit(*_pairs())
        elif cls is TPGMMModel:
            model.fit(_curves(), _frames(_curves()))
        else:
            model.fit(_curves())
    assert good.__sklearn_is_fitted__()


def test_set_params_refuses_an_unknown_name():
    with pytest.raises(LapsimError, match="unknown parameter 'bogus'"):
        CurveAverager().set_params(bogus=1)
    assert CurveAverager().set_params(tol=0.5).tol == 0.5


def test_a_demonstration_set_goes_through_fit_demoset():
    class _Set:
        demos = []
        rate = 10.0

    with pytest.raises(LapsimError, match="fit_demoset"):
        GMRModel().fit(_Set(), rate=10.0)
