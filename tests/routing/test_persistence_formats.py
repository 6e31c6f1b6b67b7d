"""``load_ape`` reads every checkpoint format it claims to (``READABLE_FORMATS``), each written
here within the test: ``apekit-ape/2`` by ``save_ape``, ``apekit-lightning/1`` by
``apekit.training.fit_ape`` (``last.ckpt``), and the legacy ``apekit-ape/1`` layout built by
hand (per-deep-expert ``{"format": "apekit-expert/1", name, config, state_dict}``, rule experts
``{name, config}``, router ``{name, config, state_dict}``). Each loaded ensemble predicts exactly
as the one saved. Unknown versions and malformed payloads are refused with a CheckpointError
naming the file (and the version)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

import apekit
from apekit.errors import CheckpointError
from apekit.routing.ensemble import APE
from apekit.routing.persistence import (
    APE_FORMAT,
    LEGACY_APE_FORMAT,
    READABLE_FORMATS,
    TRAINING_FORMAT,
    ape_state,
    load_ape,
    plain,
    save_ape,
)
from apekit.testing import random_batch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "training"))
from _resume_script import RandomBatchDataset  # noqa: E402

F = 12
TINY_MTR = dict(variant="small", d_model=32, num_encoder_layers=1, num_decoder_layers=1, num_intention_points=16,
                future_len=F, num_input_attr_agent=18 + 11)


def _tiny_ape(seed: int = 0) -> APE:
    """MTR (tiny) + constant velocity + learned router, every weight perturbed away from its
    initialisation (so an ensemble rebuilt without loading the weights predicts differently)."""
    torch.manual_seed(seed)
    mtr = apekit.create_expert("mtr", **TINY_MTR)
    cv = apekit.create_expert("constvel", future_len=F)
    router = apekit.create_router("learned", embedding_dim=mtr.embedding_dim, future_len=F, num_modes=6,
                                  num_experts=2, width=32, num_traj_points=6)
    ape = APE([mtr, cv], router)
    with torch.no_grad():
        for p in ape.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return ape.eval()


@pytest.fixture(scope="module")
def batch():
    torch.set_num_threads(1)
    return random_batch(6, past_len=11, future_len=F, seed=3)


def _assert_same_predictions(a: APE, b: APE, batch) -> None:
    x, y = a.predict(batch), b.predict(batch)
    assert torch.equal(x.scores, y.scores)
    assert torch.equal(x.choice, y.choice)
    assert torch.equal(x.prediction.trajectories, y.prediction.trajectories)
    assert torch.equal(x.prediction.probabilities, y.prediction.probabilities)


def _legacy_payload(ape: APE) -> dict:
    """The ``apekit-ape/1`` layout, as its writer laid it out."""
    return {
        "format": LEGACY_APE_FORMAT,
        "deep_experts": [{"format": "apekit-expert/1", "name": e.name, "config": plain(dict(e.get_config())),
                          "state_dict": e.state_dict()} for e in ape.deep_experts],
        "rule_experts": [{"name": r.name, "config": plain(dict(r.get_config()))} for r in ape.rule_experts],
        "router": {"name": ape.router.name, "config": plain(ape.router.get_config()),
                   "state_dict": ape.router.state_dict()},
    }


def test_every_readable_format_is_covered():
    """This file writes each format ``load_ape`` claims to read (a new one needs a test here)."""
    assert set(READABLE_FORMATS) == {"apekit-ape/2", "apekit-ape/1", "apekit-lightning/1"}
    assert APE_FORMAT == "apekit-ape/2"


def test_sanity_an_unloaded_rebuild_predicts_differently(batch):
    """The comparison below can fail: the same architecture with other weights differs."""
    a, b = _tiny_ape(0), _tiny_ape(1)
    with pytest.raises(AssertionError):
        _assert_same_predictions(a, b, batch)


def test_ape_v2_written_by_save_ape(tmp_path, batch):
    """``save_ape`` writes format ``apekit-ape/2``; ``load_ape`` gives an eval-mode ensemble with
    the same experts (in order) predicting identically."""
    ape = _tiny_ape()
    path = save_ape(ape, tmp_path / "ape.pt")
    assert torch.load(path, weights_only=True)["format"] == "apekit-ape/2"
    loaded = load_ape(path)
    assert not loaded.training
    assert loaded.expert_names == ape.expert_names == ("mtr", "constvel")
    _assert_same_predictions(ape, loaded, batch)


def test_lightning_v1_last_ckpt_written_by_fit_ape(tmp_path, batch):
    """``fit_ape``'s ``last.ckpt`` (spec in ``checkpoint["apekit"]``, format
    ``apekit-lightning/1``, weights with the ``ape.`` prefix) loads to the trained ensemble."""
    from apekit.training import TrainingConfig, fit_ape

    module = fit_ape(_tiny_ape().train(), RandomBatchDataset(8, seed=0, stop_below_speed=6.0), None,
                     config=TrainingConfig(seed=0, buffer_capacity=16, router_batch_size=4), max_epochs=1,
                     batch_size=8, out_dir=tmp_path, logger=False, resume=False, save_epoch_files=False,
                     accelerator="cpu")
    ck = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert ck["apekit"]["format"] == TRAINING_FORMAT and "format" not in ck
    assert any(k.startswith("ape.") for k in ck["state_dict"])
    loaded = load_ape(tmp_path / "last.ckpt")
    _assert_same_predictions(module.ape.eval(), loaded, batch)
    with pytest.raises(AssertionError):  # training moved the weights: the untrained one differs
        _assert_same_predictions(_tiny_ape(), loaded, batch)


def test_legacy_ape_v1_layout(tmp_path, batch):
    """A hand-built ``apekit-ape/1`` payload (per-expert state dicts) loads to the same ensemble."""
    ape = _tiny_ape()
    path = tmp_path / "legacy.pt"
    torch.save(_legacy_payload(ape), path)
    loaded = load_ape(path)
    assert loaded.expert_names == ape.expert_names
    _assert_same_predictions(ape, loaded, batch)


@pytest.mark.parametrize("where", ["top-level", "training"])
def test_unknown_version_is_refused_naming_it_and_the_file(tmp_path, where):
    """``apekit-ape/99`` (or ``apekit-lightning/99`` in a training checkpoint) is refused with a
    CheckpointError that names that version and the file, and lists the readable ones."""
    ape = _tiny_ape()
    payload = ape_state(ape)
    if where == "top-level":
        payload["format"], version = "apekit-ape/99", "apekit-ape/99"
    else:
        version = "apekit-lightning/99"
        payload = {"apekit": {"format": version, "spec": payload["spec"]},
                   "state_dict": {f"ape.{k}": v for k, v in payload["state_dict"].items()}}
    path = tmp_path / "future.pt"
    torch.save(payload, path)
    with pytest.raises(CheckpointError) as exc:
        load_ape(path)
    msg = str(exc.value)
    assert version in msg and str(path) in msg, msg
    assert all(f in msg for f in READABLE_FORMATS), msg


def test_file_without_format_is_refused(tmp_path):
    """A bare state dict (no format at all) is refused naming the file."""
    path = tmp_path / "weights.pt"
    torch.save(_tiny_ape().state_dict(), path)
    with pytest.raises(CheckpointError, match="not an apekit ensemble checkpoint") as exc:
        load_ape(path)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("fmt,drop", [
    ("apekit-ape/2", "spec"), ("apekit-ape/2", "state_dict"),
    ("apekit-ape/1", "deep_experts"), ("apekit-ape/1", "router"),
    ("apekit-lightning/1", "state_dict"),
])
def test_known_version_with_a_missing_field_is_a_checkpoint_error(tmp_path, fmt, drop):
    """A payload tagged with a readable version but lacking one of its fields is refused with a
    CheckpointError naming the file and the field (not a bare KeyError)."""
    ape = _tiny_ape()
    if fmt == APE_FORMAT:
        payload = ape_state(ape)
    elif fmt == LEGACY_APE_FORMAT:
        payload = _legacy_payload(ape)
    else:
        v2 = ape_state(ape)
        payload = {"apekit": {"format": TRAINING_FORMAT, "spec": v2["spec"]},
                   "state_dict": {f"ape.{k}": v for k, v in v2["state_dict"].items()}}
    del payload[drop]
    path = tmp_path / "broken.pt"
    torch.save(payload, path)
    with pytest.raises(CheckpointError) as exc:
        load_ape(path)
    msg = str(exc.value)
    assert str(path) in msg and drop in msg, msg
