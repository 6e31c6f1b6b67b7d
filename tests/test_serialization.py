"""``save_expert`` / ``load_expert`` (apekit.serialization): a tiny MTR round-trips to identical
predictions; files that are not expert checkpoints raise a CheckpointError naming the file; a
write that fails half-way leaves neither a partial target nor a temporary file behind."""

from __future__ import annotations

import argparse

import pytest
import torch

import apekit
from apekit.errors import CheckpointError
from apekit.serialization import EXPERT_FORMAT, load_expert, save_expert
from apekit.testing import random_batch

F = 12
TINY_MTR = dict(variant="small", d_model=32, num_encoder_layers=1, num_decoder_layers=1, num_intention_points=16,
                future_len=F, num_input_attr_agent=18 + 11)


def _tiny_mtr(seed: int):
    torch.manual_seed(seed)
    return apekit.create_expert("mtr", **TINY_MTR).eval()


@pytest.fixture(scope="module")
def batch():
    return random_batch(4, past_len=11, future_len=F, seed=0)


def _same_prediction(a, b) -> bool:
    return (torch.equal(a.trajectories, b.trajectories) and torch.equal(a.probabilities, b.probabilities)
            and torch.equal(a.gmm, b.gmm))


def test_mtr_round_trip_predicts_identically(tmp_path, batch):
    """Saved and loaded, the expert is an MTR with the same configuration (non-default
    intention points included) and weights, and predicts bit-identically in eval mode; a fresh
    MTR of another seed does not (the weights really come from the file)."""
    torch.set_num_threads(1)
    mtr = _tiny_mtr(0)
    points = torch.linspace(-5, 40, 32).reshape(16, 2)
    mtr.set_intention_points(points.numpy())
    before = mtr.predict(batch)
    path = save_expert(mtr, tmp_path / "mtr.pt")
    assert path == tmp_path / "mtr.pt" and path.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mtr.pt"]
    loaded = load_expert(path).eval()
    assert type(loaded) is type(mtr) and loaded.name == "mtr"
    assert loaded.get_config() == mtr.get_config()
    assert torch.equal(loaded.intention_points, points)
    ours, theirs = mtr.state_dict(), loaded.state_dict()
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
    assert _same_prediction(loaded.predict(batch), before)
    assert not _same_prediction(_tiny_mtr(1).predict(batch), before)


def _raises_naming(path, *words):
    with pytest.raises(CheckpointError) as exc:
        load_expert(path)
    msg = str(exc.value)
    assert str(path) in msg, msg
    for w in words:
        assert w in msg, msg
    return exc.value


def test_missing_file_is_a_checkpoint_error_naming_it(tmp_path):
    """A path that does not exist."""
    _raises_naming(tmp_path / "nothing.pt", "does not exist")


def test_text_file_is_a_checkpoint_error_naming_it(tmp_path):
    """A text file is not a torch checkpoint: a typed error naming the file, not torch's own."""
    p = tmp_path / "notes.pt"
    p.write_text("this is not a checkpoint\n")
    _raises_naming(p, "cannot load")


def test_other_torch_file_is_refused_naming_the_expected_format(tmp_path):
    """A torch file holding something else (a bare state dict) is refused naming the file and
    the expert format it lacks."""
    p = tmp_path / "weights.pt"
    torch.save(_tiny_mtr(0).state_dict(), p)
    _raises_naming(p, "not an apekit expert checkpoint", EXPERT_FORMAT)


def test_unsafe_pickle_is_refused_naming_the_file(tmp_path):
    """A checkpoint holding an arbitrary Python object is refused by the weights-only loader."""
    p = tmp_path / "object.pt"
    torch.save({"format": EXPERT_FORMAT, "name": "mtr", "config": argparse.Namespace(x=1), "state_dict": {}}, p)
    _raises_naming(p, "safely")


@pytest.mark.parametrize("drop", ["name", "config", "state_dict"])
def test_expert_checkpoint_with_a_missing_field_names_file_and_field(tmp_path, drop):
    """A payload tagged ``apekit-expert/1`` but lacking a field is a CheckpointError naming the
    file and the field, not a bare KeyError."""
    mtr = _tiny_mtr(0)
    payload = {"format": EXPERT_FORMAT, "name": "mtr", "config": dict(mtr.get_config()), "state_dict": mtr.state_dict()}
    del payload[drop]
    p = tmp_path / "partial.pt"
    torch.save(payload, p)
    _raises_naming(p, drop)


def test_expert_checkpoint_of_an_unregistered_expert_names_file_and_expert(tmp_path):
    """An expert checkpoint whose expert is not registered here (its plugin is not installed) is
    a CheckpointError naming the file and the expert, like ``load_ape``'s."""
    p = tmp_path / "other.pt"
    torch.save({"format": EXPERT_FORMAT, "name": "not_installed_expert", "config": {}, "state_dict": {}}, p)
    _raises_naming(p, "not_installed_expert")


def test_weights_of_another_architecture_are_refused(tmp_path):
    """An expert checkpoint whose weights do not fit the stored configuration names the file."""
    mtr = _tiny_mtr(0)
    payload = {"format": EXPERT_FORMAT, "name": "mtr", "config": dict(mtr.get_config(), d_model=64),
               "state_dict": mtr.state_dict()}
    p = tmp_path / "mismatch.pt"
    torch.save(payload, p)
    _raises_naming(p, "do not match")


@pytest.mark.parametrize("error", [OSError("disk full"), KeyboardInterrupt()], ids=["OSError", "KeyboardInterrupt"])
def test_failed_write_leaves_no_partial_file(tmp_path, monkeypatch, error):
    """``torch.save`` writes half a file then raises: the error propagates, the target does not
    exist, and no temporary file is left in the directory."""
    mtr = _tiny_mtr(0)
    real_save = torch.save

    def half_then_fail(obj, f, *a, **k):
        real_save({"half": torch.zeros(1000)}, f)
        raise error

    monkeypatch.setattr(torch, "save", half_then_fail)
    target = tmp_path / "ckpt" / "mtr.pt"
    with pytest.raises(type(error)):
        save_expert(mtr, target)
    assert not target.exists()
    assert list(target.parent.iterdir()) == []


def test_failed_overwrite_keeps_the_previous_checkpoint(tmp_path, monkeypatch, batch):
    """Overwriting an existing checkpoint fails half-way: the old file is byte-identical and
    still loads to the old expert; no temporary file remains."""
    old = _tiny_mtr(0)
    target = save_expert(old, tmp_path / "mtr.pt")
    before = target.read_bytes()

    def fail(obj, f, *a, **k):
        f.write(b"\x00" * 4096)
        raise OSError("simulated crash")

    monkeypatch.setattr(torch, "save", fail)
    with pytest.raises(OSError, match="simulated crash"):
        save_expert(_tiny_mtr(1), target)
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mtr.pt"]
    assert _same_prediction(load_expert(target).predict(batch), old.predict(batch))
