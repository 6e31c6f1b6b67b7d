"""Every registered router (``apekit.list_routers()``) passes apekit.testing.router_checks and
survives the save/load path ``load_ape`` uses; each check catches the defect it is about (a
deliberately broken router fails it)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import apekit
from apekit.routing.base import Router
from apekit.routing.ensemble import APE
from apekit.routing.persistence import load_ape, save_ape
from apekit.testing.batches import random_batch
from apekit.testing.checks import not_applicable
from apekit.testing.router_checks import ROUTER_CHECKS, check_router, default_context
from apekit_plugins.bootstrap_router import BootstrapRouter

F = 12
TINY_MTR = dict(variant="small", d_model=32, num_encoder_layers=1, num_decoder_layers=1, num_intention_points=16,
                future_len=F, num_input_attr_agent=18 + 11)
#: Construction keywords of the built-in routers at test size; a third-party router is built
#: with ``apekit.create_router(name)`` and must work without keywords.
ROUTER_KWARGS = {
    "learned": dict(embedding_dim=16, future_len=F, num_modes=6, num_experts=3, width=32, num_traj_points=6),
    "bootstrap": dict(expert="mtr", n=3, **TINY_MTR),
}


def _make(name: str) -> Router:
    torch.manual_seed(0)
    router = apekit.create_router(name, **ROUTER_KWARGS.get(name, {}))
    if isinstance(router, BootstrapRouter):
        router.fit_threshold([random_batch(8, past_len=11, future_len=F, seed=s) for s in (100, 101)])
    return router


@pytest.fixture(scope="module")
def routers():
    torch.set_num_threads(1)
    return {}


def _get(routers, name):
    if name not in routers:
        routers[name] = _make(name)
    return routers[name]


@pytest.mark.parametrize("check", list(ROUTER_CHECKS))
@pytest.mark.parametrize("name", apekit.list_routers())
def test_router_conformance(name, check, routers):
    router = _get(routers, name)
    reason = not_applicable(ROUTER_CHECKS[check], router)
    if reason:
        pytest.skip(reason)
    ROUTER_CHECKS[check](router, default_context(router))


@pytest.mark.parametrize("name", apekit.list_routers())
def test_router_round_trips_through_load_ape(name, tmp_path):
    """An APE with this router, saved by ``save_ape`` and rebuilt by ``load_ape`` (registry names,
    configurations, ``weights_only``), routes every sample as before."""
    if name == "bootstrap":
        pytest.skip("not applicable: the bootstrap router's members are models, saved with save_expert, not by spec")
    torch.manual_seed(0)
    mtr = apekit.create_expert("mtr", **TINY_MTR)
    cv = apekit.create_expert("constvel", future_len=F)
    kwargs = dict(ROUTER_KWARGS.get(name, {}))
    if name == "learned":
        kwargs.update(embedding_dim=mtr.embedding_dim, num_experts=2)
    ape = APE([mtr, cv], apekit.create_router(name, **kwargs)).eval()
    batch = random_batch(6, past_len=11, future_len=F, seed=3)
    before = ape.predict(batch)
    again = load_ape(save_ape(ape, tmp_path / "ape.pt")).predict(batch)
    assert torch.equal(before.choice, again.choice) and torch.equal(before.scores, again.scores)


def test_check_router_runs_every_check_that_applies(routers):
    ran = check_router(_get(routers, "oracle"))  # not trainable, reads the ground truth by design
    assert ran == [c for c in ROUTER_CHECKS if c not in ("loss_and_gradients", "does_not_read_the_future")]
    assert check_router(_get(routers, "learned")) == list(ROUTER_CHECKS)


# ------------------------------------------------------------------ broken routers
class _Base(Router):
    name = "broken"

    def __init__(self, future_len: int = F) -> None:
        super().__init__()
        self.config = {"future_len": future_len}

    def _pref(self, batch):  # a legitimate per-sample score from the history only
        return batch["input_dict"]["obj_trajs"][:, :, -1, 0:2].sum(dim=(1, 2)) / 10.0

    def score(self, features, batch, candidates):
        B, E = candidates.probabilities.shape[:2]
        s = torch.zeros(B, E)
        s[:, -1] = self._pref(batch)
        return s


class WrongShape(_Base):
    def score(self, features, batch, candidates):
        return super().score(features, batch, candidates)[:, :1]


class NonFinite(_Base):
    def score(self, features, batch, candidates):
        s = super().score(features, batch, candidates)
        s[0, 0] = float("nan")
        return s


class Argmin(_Base):
    def select(self, features, batch, candidates):
        dec = super().select(features, batch, candidates)
        dec.choice = dec.scores.argmin(dim=1)
        dec.prediction = candidates.take(dec.choice)
        return dec


class BatchDependent(_Base):
    def score(self, features, batch, candidates):
        s = super().score(features, batch, candidates)
        return s - s.mean()


class NaNWhenMasked(_Base):
    def score(self, features, batch, candidates):
        s = super().score(features, batch, candidates)
        n_valid = batch["input_dict"]["map_polylines_mask"].sum(dim=(1, 2)).float()
        return s + (n_valid / n_valid)[:, None]


class ReadsTheFuture(_Base):
    def score(self, features, batch, candidates):
        s = super().score(features, batch, candidates)
        s[:, -1] += batch["input_dict"]["center_gt_trajs"][:, -1, 0]
        return s


class Untrainable(_Base):
    trainable = True

    def __init__(self, **config) -> None:
        super().__init__(**config)
        self.used = nn.Linear(1, 1)
        self.unused = nn.Linear(1, 1)

    def loss(self, center, trajectories, probabilities, min_ade):
        return self.used(min_ade[:, :1]).mean()


class ForgetsItsState(_Base):
    """Keeps a fitted value in a plain attribute, outside the state dict."""

    def __init__(self, **config) -> None:
        super().__init__(**config)
        self.bias = nn.Parameter(torch.tensor(0.5))
        self.offset = 0.0

    def score(self, features, batch, candidates):
        s = super().score(features, batch, candidates) + self.bias
        s[:, -1] += self.offset
        return s


class Opaque:
    """Picklable, but not something torch.load(weights_only=True) accepts."""


class UnsafeConfig(_Base):
    def __init__(self, future_len=F, thing=None) -> None:
        super().__init__(future_len)
        self.config = {"future_len": future_len, "thing": Opaque() if thing is None else thing}


class LambdaConfig(_Base):
    def __init__(self) -> None:
        super().__init__()
        self.config = {"future_len": F, "fn": lambda x: x}


@pytest.mark.parametrize("broken, check, reason", [
    (WrongShape, "scores_shape", r"expected \[3, 2\]"),
    (NonFinite, "scores_shape", "not finite"),
    (Argmin, "select_is_argmax", "not an argmax"),
    (BatchDependent, "batch_size_invariance", "differ by"),
    (NaNWhenMasked, "no_nan_on_masked_inputs", "non-finite scores"),
    (ReadsTheFuture, "does_not_read_the_future", "ground-truth key"),
    (Untrainable, "loss_and_gradients", r"no gradient for \['unused.weight'"),
    (ForgetsItsState, "save_load_round_trip", "scores differently"),
    (UnsafeConfig, "save_load_round_trip", "weights_only=True"),
    (LambdaConfig, "save_load_round_trip", "torch.save failed"),
])
def test_each_check_catches_its_defect(broken, check, reason):
    base = _Base()
    for fn in ROUTER_CHECKS.values():  # the undamaged router passes everything
        fn(base, default_context(base))
    router = broken()
    if isinstance(router, ForgetsItsState):
        router.offset = 3.0  # "fitted"
    with pytest.raises(AssertionError, match=f"failed {check}: .*{reason}"):
        ROUTER_CHECKS[check](router, default_context(router))


def test_bootstrap_round_trip_fails_if_the_threshold_were_not_saved(routers):
    """The round-trip check sees a threshold left out of the state dict."""
    router = routers["bootstrap"]

    class NoThreshold(BootstrapRouter):
        def state_dict(self, *args, **kwargs):
            sd = super().state_dict(*args, **kwargs)
            sd.pop("calibrated_threshold")
            return sd

        def load_state_dict(self, state_dict, strict=True, **kwargs):
            return super().load_state_dict(state_dict, strict=False, **kwargs)

    leaky = NoThreshold(list(router.members)).set_threshold(router.threshold_)
    with pytest.raises(AssertionError, match="save_load_round_trip: the reloaded router cannot score: NotFittedError"):
        ROUTER_CHECKS["save_load_round_trip"](leaky, default_context(leaky))
