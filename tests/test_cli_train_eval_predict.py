"""``apekit train`` → ``apekit eval`` → ``apekit predict`` through the CLI (``apekit.cli.main``)
on a tiny synthetic domain: a run trained one epoch and resumed for a second one (continued,
not restarted), a run killed mid-training and resumed to the uninterrupted run's weights, the bench's table and files from the checkpoint, the predictions file's
documented columns and one row per sample; and the one-line errors (missing file, bad config
key, incompatible checkpoint)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from apekit import cli
from apekit.commands.config_file import KEYS, RunConfig, key_table_markdown

ROOT = Path(__file__).resolve().parents[1]
URBAN = "synthetic:urban?n=6&seed=0"
HIGHWAY = "synthetic:highway?n=4&seed=0"
CONFIG = f"""\
train_data_path: "{URBAN}"
experts: [mtr, constvel]
router: learned
max_epochs: 1
train_batch_size: 16
learning_rate: 1e-3          # YAML 1.1 reads this as a string: accepted as a number
expert_config:
  mtr: {{d_model: 32, num_encoder_layers: 1, num_decoder_layers: 1, num_intention_points: 16, num_attn_neighbors: 8}}
build_workers: 1
max_train_batches: 2
support: [cons]
"""


def _apekit(capsys, *argv):
    """``(exit status, stdout, stderr)`` of ``apekit <argv>``."""
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line_error(rc, err):
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("apekit: error:")]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _state(path: Path) -> dict:
    return torch.load(path, weights_only=True)["apekit"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run trained 1 epoch, then resumed with ``--set max_epochs=2 --resume``; what the
    first invocation left behind is recorded before the second."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("cli-run")
    mp = pytest.MonkeyPatch()
    mp.setenv("APEKIT_CACHE", str(root / "cache"))
    cfg = root / "ape.yaml"
    cfg.write_text(CONFIG)
    out = root / "run"
    try:
        assert cli.main(["train", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
        first = {"state": _state(out / "last.ckpt"), "epoch0": (out / "epoch=000.ckpt").stat(),
                 "config": (out / "config.yaml").read_text()}
        assert cli.main(["train", "--config", str(cfg), "--out", str(out), "--no-progress",
                         "--set", "max_epochs=2", "--resume"]) == 0
        yield {"root": root, "config": cfg, "out": out, "first": first}
    finally:
        mp.undo()


def test_resume_continues_the_interrupted_run(run):
    out, first = run["out"], run["first"]
    assert [h["epoch"] for h in first["state"]["history"]] == [0]
    assert "max_epochs: 1" in first["config"]
    state = _state(out / "last.ckpt")
    assert [h["epoch"] for h in state["history"]] == [0, 1]
    assert state["steps_done"] == 2 * first["state"]["steps_done"] > 0
    assert state["history"][0] == first["state"]["history"][0]
    # continued, not restarted: epoch 0's checkpoint is the first run's file, untouched, and the
    # resumed run's log (a new CSV version) holds epoch 1 only
    again = (out / "epoch=000.ckpt").stat()
    assert (again.st_ino, again.st_mtime_ns) == (first["epoch0"].st_ino, first["epoch0"].st_mtime_ns)
    assert (out / "epoch=001.ckpt").is_file()
    metrics = (out / "logs" / "version_1" / "metrics.csv").read_text().splitlines()
    epochs = {line.split(",")[0] for line in metrics[1:]}
    assert epochs == {"1"}, metrics
    assert "max_epochs: 2" in (out / "config.yaml").read_text()
    # validation ran after each epoch, on the held-out validation split
    assert [v["epoch"] for v in state["val_history"]] == [0, 1]


def _train_process(cfg: Path, out: Path, cache: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "APEKIT_CACHE": str(cache), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "apekit.cli", "train", "--config", str(cfg), "--out", str(out),
                             "--no-progress", "--set", "max_epochs=3", *extra],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_a_killed_train_resumes_to_the_uninterrupted_result(run, tmp_path):
    """``apekit train`` killed (SIGKILL) after its first epoch's checkpoint, then ``--resume``:
    the final checkpoint equals an uninterrupted run's, weight for weight."""
    cache = run["root"] / "cache"
    ref = _train_process(run["config"], tmp_path / "ref", cache)
    assert ref.wait(timeout=600) == 0, ref.stderr.read()
    out = tmp_path / "killed"
    proc = _train_process(run["config"], out, cache)
    deadline = time.monotonic() + 600
    while not (out / "epoch=000.ckpt").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.kill()
    proc.wait(timeout=60)
    assert (out / "last.ckpt").exists() and not (out / "epoch=002.ckpt").exists()  # really cut short
    resumed = _train_process(run["config"], out, cache, "--resume")
    assert resumed.wait(timeout=600) == 0, resumed.stderr.read()
    a = torch.load(tmp_path / "ref" / "last.ckpt", weights_only=True)
    b = torch.load(out / "last.ckpt", weights_only=True)
    assert [h["epoch"] for h in b["apekit"]["history"]] == list(range(3))
    assert b["apekit"]["steps_done"] == a["apekit"]["steps_done"]
    differ = [k for k in a["state_dict"] if not torch.equal(a["state_dict"][k], b["state_dict"][k])]
    assert not differ, differ[:5]


def test_eval_writes_the_bench_table_and_files(run, capsys, tmp_path):
    ev = tmp_path / "eval"
    rc, out, err = _apekit(capsys, "eval", "--checkpoint", run["out"] / "last.ckpt", "--data", URBAN, HIGHWAY,
                           "--out", ev, "--format", "json", "--no-progress")
    assert rc == 0, err
    printed = json.loads(out)
    payload = json.loads((ev / "results.json").read_text())
    assert printed["rows"] == payload["rows"]
    rows = payload["rows"]
    expected = {(m, "urban") for m in ("mtr (in-distribution)", "constvel", "APE (mtr)", "APE (mtr, learned+cons)",
                                      "APE (mtr, mix)", "Oracle (mtr)")}
    expected |= {(m, "highway") for m in ("mtr (zero-shot)", "constvel", "APE (mtr)", "APE (mtr, learned+cons)",
                                         "APE (mtr, mix)", "Oracle (mtr)")}
    assert {(r["method"], r["test"]) for r in rows} == expected and len(rows) == len(expected)
    assert all(r["train"] == "urban" and np.isfinite(r["minADE"]) for r in rows)
    # in distribution the held-out test split apekit train made, zero-shot every sample
    samples, scored = payload["meta"]["samples"], payload["meta"]["scored"]
    assert scored == {"urban": samples["urban"]["test"], "highway": samples["highway"]["all"]}
    assert samples["urban"]["test"] < samples["urban"]["all"]
    assert all(r["num_samples"] == scored[r["test"]] for r in rows)
    csv_lines = (ev / "results.csv").read_text().strip().splitlines()
    assert csv_lines[0].startswith("method,test,train,mAP,minADE,minFDE,miss_rate") and len(csv_lines) == 1 + len(rows)
    md = (ev / "results.md").read_text()
    assert md.startswith("# apekit eval") and md.count("| APE (mtr) |") == 2


def test_eval_of_a_checkpoint_without_config_uses_the_experts_geometry(run, capsys, tmp_path):
    import shutil

    bare = tmp_path / "bare.ckpt"
    shutil.copy(run["out"] / "last.ckpt", bare)
    ev = tmp_path / "eval"
    rc, out, err = _apekit(capsys, "eval", "--checkpoint", bare, "--data", HIGHWAY, "--out", ev, "--no-progress")
    assert rc == 0, err
    assert "no config.yaml" in err and "APE (mtr)" in out
    meta = json.loads((ev / "results.json").read_text())["meta"]
    assert meta["builder"]["future_len"] == 80 and meta["builder"]["max_num_roads"] == 128
    assert meta["scored"]["highway"] == meta["samples"]["highway"]["all"]


def test_predict_writes_one_documented_row_per_sample(run, capsys, tmp_path):
    import pyarrow.parquet as pq

    from apekit.commands.predict import BASE_COLUMNS, read_predictions
    from apekit.data.dataset import load_dataset
    from apekit.data.config import builder_config

    path = tmp_path / "preds.parquet"
    rc, out, err = _apekit(capsys, "predict", "--checkpoint", run["out"] / "last.ckpt", "--data", HIGHWAY,
                           "--out", path, "--all-candidates", "--no-progress", "--router", "learned")
    assert rc == 0, err
    table = pq.read_table(path)
    experts = ["mtr", "constvel"]
    assert table.column_names == [*BASE_COLUMNS[:6], "score_mtr", "score_constvel", *BASE_COLUMNS[6:],
                                  "candidate_modes", "candidate_probabilities"]
    ds = load_dataset(HIGHWAY, builder_config("small"), progress=False, workers=1)
    n = len(ds)
    assert table.num_rows == n and f"{n} predictions" in out
    p = read_predictions(path)
    assert p["experts"] == experts and p["metadata"]["apekit.frame"] == "centre-agent"
    assert p["modes"].shape == (n, 6, 80, 2) and p["probabilities"].shape == (n, 6) and p["scores"].shape == (n, 2)
    assert np.allclose(p["probabilities"].sum(axis=1), 1.0, atol=1e-4)
    assert list(p["sample"]) == list(range(n))
    batch = ds.batch(list(range(n)))["input_dict"]
    assert list(p["scenario_id"]) == list(batch["scenario_id"])
    assert list(p["track_id"]) == list(batch["center_objects_id"])
    assert [experts[i] for i in p["expert_index"]] == list(p["expert"])
    # the routed modes are the chosen expert's candidate
    chosen = p["candidate_modes"][np.arange(n), p["expert_index"]]
    assert np.array_equal(p["modes"], chosen)
    assert p["candidate_modes"].shape == (n, 2, 6, 80, 2)


def test_predict_with_the_set_level_router_falls_back_for_the_whole_set_or_not_at_all(run, capsys, tmp_path):
    from apekit.commands.predict import read_predictions

    got = {}
    for router in ("learned+cons", "learned+cons@set", "learned+cons@set-only", "learned"):
        path = tmp_path / f"{router}.parquet"
        rc, out, err = _apekit(capsys, "predict", "--checkpoint", run["out"] / "last.ckpt", "--data", HIGHWAY,
                               "--out", path, "--all-candidates", "--no-progress",
                               *(("--router", router) if router else ()))
        assert rc == 0, err
        got[router] = (read_predictions(path), out)
    base, (at_set, out) = got["learned+cons"][0], got["learned+cons@set"]
    plain, (only, only_out) = got["learned"][0], got["learned+cons@set-only"]
    assert at_set["metadata"]["apekit.router"] == "learned+cons@set" and "outside the support:" in out
    assert only["metadata"]["apekit.router"] == "learned+cons@set-only"
    share = float(out.split("outside the support: ")[1].split("%")[0]) / 100
    assert only_out.split("outside the support: ")[1] == out.split("outside the support: ")[1]  # the same flags
    n = len(at_set["expert_index"])
    if share > 0.45 + 0.005:
        assert (at_set["expert_index"] == 1).all() and (only["expert_index"] == 1).all()
    elif share < 0.45 - 0.005:
        assert np.array_equal(at_set["expert_index"], base["expert_index"])
        assert np.array_equal(only["expert_index"], plain["expert_index"])  # the checkpoint's (learned) router
    chosen = at_set["candidate_modes"][np.arange(n), at_set["expert_index"]]
    assert np.array_equal(at_set["modes"], chosen)


def test_predict_outputs_the_default_ape_composed_modes_or_the_rule_for_the_whole_set(run, capsys, tmp_path):
    """With no --router, a learned checkpoint's predictions are the default APE's
    (``mix+cons@set-only``): the modes composed from every candidate under the learned router's
    scores, or — when more than the set-level share of the set is outside the ``cons`` support —
    the rule expert's own prediction for every sample; ``--router mix`` never falls back."""
    import torch

    from apekit.commands.predict import read_predictions
    from apekit.routing.base import Candidates
    from apekit.routing.mixing import mix_candidates

    got = {}
    for router in (None, "mix", "mix+cons@set-only"):
        path = tmp_path / f"{router}.parquet"
        rc, out, err = _apekit(capsys, "predict", "--checkpoint", run["out"] / "last.ckpt", "--data", HIGHWAY,
                               "--out", path, "--all-candidates", "--no-progress",
                               *(("--router", router) if router else ()))
        assert rc == 0, err
        got[router] = (read_predictions(path), out)
    default, out = got[None]
    assert default["metadata"]["apekit.router"] == "mix+cons@set-only" and "outside the support:" in out
    assert np.array_equal(default["modes"], got["mix+cons@set-only"][0]["modes"])
    mix = got["mix"][0]
    assert mix["metadata"]["apekit.router"] == "mix"
    cands = Candidates(torch.from_numpy(mix["candidate_modes"]), torch.from_numpy(mix["candidate_probabilities"]),
                       tuple(mix["experts"]))
    want = mix_candidates(cands, torch.from_numpy(mix["scores"]), 6)
    assert np.array_equal(mix["modes"], want.trajectories.numpy())
    assert np.allclose(mix["probabilities"], want.probabilities.numpy())
    assert np.array_equal(mix["expert_index"], np.argmax(mix["scores"], axis=1))  # the expert the mix leans on
    share = float(out.split("outside the support: ")[1].split("%")[0]) / 100
    n = len(default["expert_index"])
    if share > 0.45 + 0.005:
        assert (default["expert_index"] == 1).all()
        assert np.array_equal(default["modes"], default["candidate_modes"][:, 1])
    elif share < 0.45 - 0.005:
        assert np.array_equal(default["modes"], mix["modes"])
    assert default["modes"].shape == (n, 6, 80, 2)


def test_predict_without_a_support_to_calibrate_routes_with_the_checkpoints_router(run, capsys, tmp_path,
                                                                                   monkeypatch):
    """Where the training source gives no validation split to calibrate the ``cons`` support on,
    the default output is the checkpoint's router, said on stderr; asking for the default APE by
    name is a one-line error naming what is available."""
    import apekit.commands.eval as eval_command
    from apekit.commands.predict import read_predictions
    from apekit.registry import create_router

    monkeypatch.setattr(eval_command, "eval_routers",
                        lambda ape, run, progress, support=None: {"learned": ape.router,
                                                                  "oracle": create_router("oracle")})
    path = tmp_path / "p.parquet"
    rc, out, err = _apekit(capsys, "predict", "--checkpoint", run["out"] / "last.ckpt", "--data", HIGHWAY,
                           "--out", path, "--all-candidates", "--no-progress")
    assert rc == 0, err
    assert "routing with the checkpoint's router" in err
    p = read_predictions(path)
    assert p["metadata"]["apekit.router"] == "learned"
    assert np.array_equal(p["modes"], p["candidate_modes"][np.arange(len(p["modes"])), p["expert_index"]])
    line = _one_line_error(*_apekit(capsys, "predict", "--checkpoint", run["out"] / "last.ckpt", "--data", HIGHWAY,
                                    "--out", path, "--router", "mix+cons@set-only", "--no-progress")[::2])
    assert "mix+cons@set-only" in line and "not available" in line and "mix" in line


# --------------------------------------------------------------------------- errors
def test_missing_files_are_one_line_errors(capsys, tmp_path):
    line = _one_line_error(*_apekit(capsys, "train", "--config", tmp_path / "nope.yaml")[::2])
    assert "nope.yaml" in line and "does not exist" in line
    line = _one_line_error(*_apekit(capsys, "eval", "--checkpoint", tmp_path / "gone.ckpt", "--data", URBAN)[::2])
    assert "gone.ckpt" in line and "does not exist" in line
    line = _one_line_error(*_apekit(capsys, "predict", "--checkpoint", tmp_path / "gone.ckpt", "--data", URBAN,
                                    "--out", tmp_path / "p.parquet")[::2])
    assert "gone.ckpt" in line and not (tmp_path / "p.parquet").exists()


def test_bad_config_key_names_it_with_close_matches(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("lerning_rate: 0.001\n")
    line = _one_line_error(*_apekit(capsys, "train", "--config", bad)[::2])
    assert "bad.yaml" in line and "'lerning_rate'" in line and "did you mean 'learning_rate'" in line
    line = _one_line_error(*_apekit(capsys, "train", "--set", "num_workers=2")[::2])
    assert "'num_workers'" in line and "'load_num_workers'" in line
    line = _one_line_error(*_apekit(capsys, "train", "--set", "max_epochs=two")[::2])
    assert "'max_epochs'" in line and "integer" in line
    line = _one_line_error(*_apekit(capsys, "train", "--set", "learning_rate=-1")[::2])
    assert "'learning_rate'" in line


def test_incompatible_checkpoint_names_what_differs(run, capsys, tmp_path):
    ckpt = run["out"] / "last.ckpt"
    line = _one_line_error(*_apekit(capsys, "eval", "--checkpoint", ckpt, "--data", URBAN,
                                    "--set", "future_len=60")[::2])
    assert "future_len" in line and "80" in line and "60" in line
    line = _one_line_error(*_apekit(capsys, "train", "--config", run["config"], "--out", run["out"], "--resume",
                                    "--set", "past_len=21", "--set", "experts=[wayformer,constvel]")[::2])
    assert "past_len" in line and "experts" in line and "wayformer" in line
    # a run directory is never overwritten without --resume; --resume needs a checkpoint
    line = _one_line_error(*_apekit(capsys, "train", "--config", run["config"], "--out", run["out"])[::2])
    assert "--resume" in line and "last.ckpt" in line
    line = _one_line_error(*_apekit(capsys, "train", "--config", run["config"], "--out", tmp_path / "new",
                                    "--resume")[::2])
    assert "does not exist" in line
    old = tmp_path / "old.pt"
    torch.save({"format": "apekit-ape/9", "spec": {}}, old)
    line = _one_line_error(*_apekit(capsys, "eval", "--checkpoint", old, "--data", URBAN)[::2])
    assert "'apekit-ape/9'" in line and "format" in line


# --------------------------------------------------------------------------- the config
def test_config_resolution_and_key_table(tmp_path):
    from apekit.routing.config import TrainingConfig

    cfg = tmp_path / "ape.yaml"
    cfg.write_text(CONFIG)
    run = RunConfig.load(cfg, ["expert_config.mtr.d_model=64", "experts=mtr,constacc", "past_len=21"])
    assert run.training().lr == pytest.approx(1e-3)
    assert run.bench().expert_config["mtr"]["d_model"] == 64
    assert run.bench().expert_config["mtr"]["variant"] == "small"  # mappings merge into the defaults
    assert run.bench().experts == ("mtr", "constacc")
    assert run.builder().past_len == 21 and run.builder().future_len == 80  # the rest from the preset
    again = tmp_path / "again.yaml"
    again.write_text(run.to_yaml(["header"]))
    assert RunConfig.load(again).values == run.values
    # every TrainingConfig field has a key; docs/cli.md holds the table generated from KEYS
    reachable = {s.field for s in KEYS.values() if s.target == "training"} | {"seed"}
    assert {f.name for f in dataclasses.fields(TrainingConfig)} <= reachable
    assert key_table_markdown() in (ROOT / "docs" / "cli.md").read_text()


def test_compact_map_encodings_train_the_same_numbers(tmp_path, monkeypatch):
    """``--set map_encoding=type_index`` / ``point_index``: smaller batches, the same training
    (the experts gather and expand the map back to UniTraj's layout bit for bit)."""
    torch.set_num_threads(1)
    monkeypatch.setenv("APEKIT_CACHE", str(tmp_path / "cache"))
    cfg = tmp_path / "ape.yaml"
    cfg.write_text(CONFIG)
    states = {}
    for encoding in ("onehot", "type_index", "point_index"):
        out = tmp_path / encoding
        assert cli.main(["train", "--config", str(cfg), "--out", str(out), "--no-progress",
                         "--set", f"map_encoding={encoding}"]) == 0
        assert f"map_encoding: {encoding}" in (out / "config.yaml").read_text()
        states[encoding] = _state(out / "last.ckpt")
    a = states["onehot"]
    assert a["steps_done"] > 0
    for b in (states["type_index"], states["point_index"]):
        assert a["history"] == b["history"] and a["val_history"] == b["val_history"]
    # eval reads the run's encoding back: a point_index run scores the same table
    rows = {}
    for encoding in ("onehot", "point_index"):
        ev = tmp_path / f"eval-{encoding}"
        assert cli.main(["eval", "--checkpoint", str(tmp_path / encoding / "last.ckpt"), "--data", HIGHWAY,
                         "--out", str(ev), "--format", "json", "--no-progress"]) == 0
        rows[encoding] = json.loads((ev / "results.json").read_text())["rows"]
    assert rows["onehot"] == rows["point_index"] and rows["onehot"]
