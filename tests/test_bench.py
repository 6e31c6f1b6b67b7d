"""apekit bench / ablate / viz end to end on a tiny synthetic run, and the CLI's error handling."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from apekit.bench.ablations import horizon_curve, ood_mix_curve
from apekit.bench.config import BenchConfig
from apekit.bench.report import render, write_outputs
from apekit.bench.runner import run_bench
from apekit.routing.persistence import load_ape, save_ape

TINY_MTR = {"variant": "small", "d_model": 32, "num_encoder_layers": 1, "num_decoder_layers": 1,
            "num_intention_points": 16, "num_attn_neighbors": 8}


@pytest.fixture(scope="module")
def tiny_result(tmp_path_factory):
    torch.set_num_threads(1)
    cache = tmp_path_factory.mktemp("cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("APEKIT_CACHE", str(cache))
    cfg = BenchConfig(synthetic_scenarios=8, epochs=1, routers=("learned", "bootstrap"), bootstrap_members=2,
                      expert_config={"mtr": TINY_MTR}, workers=1)
    try:
        yield run_bench(cfg, progress=False)
    finally:
        mp.undo()


def test_table_rows_both_ways(tiny_result, tmp_path):
    rows = tiny_result.rows
    methods = {(r["method"], r["test"], r["train"]) for r in rows}
    for train, other in (("urban", "highway"), ("highway", "urban")):
        assert ("mtr (in-distribution)", train, train) in methods
        assert ("mtr (zero-shot)", other, train) in methods
        for test in (train, other):
            for m in ("constvel", "APE (mtr)", "APE (mtr-bs)", "Oracle (mtr)"):
                assert (m, test, train) in methods
    for r in rows:
        assert r["convention"] == "waymo" and r["num_samples"] > 0
        assert r["minADE"] is not None and np.isfinite(r["minADE"])
    # The oracle is never worse than any candidate on the ranking metric it minimises (per-sample
    # minADE_K over every valid step; the table's Waymo-convention minADE samples 2 Hz points,
    # so it may rank two close candidates the other way).
    for test in ("urban", "highway"):
        data = tiny_result.directions[0].collected[("mtr", test)]
        ok = np.isfinite(data.min_ade).all(axis=1)
        ade, choice = data.min_ade[ok], data.choices["oracle"][ok]
        routed = ade[np.arange(ade.shape[0]), choice]
        assert np.all(routed <= ade.min(axis=1) + 1e-6)
        for e in range(ade.shape[1]):
            assert routed.mean() <= ade[:, e].mean() + 1e-6
    text = render(tiny_result)
    assert "Method" in text and "Miss Rate" in text and "routing accuracy" in text
    paths = write_outputs(tiny_result, str(tmp_path))
    payload = json.loads(paths[0].read_text())
    assert payload["config"]["seed"] == 0 and "torch" in payload["meta"]["versions"]
    assert (tmp_path / "results.md").read_text().startswith("# apekit bench")


def test_ablations_from_the_same_pass(tiny_result):
    d = tiny_result.directions[0]
    id_data, ood_data = d.collected[("mtr", "urban")], d.collected[("mtr", "highway")]
    rows = ood_mix_curve(id_data, ood_data, router="learned", deep="mtr", repeats=2)
    assert [r["ood_share"] for r in rows] == pytest.approx(list(np.linspace(0, 1, 11)))
    assert all(np.isfinite(r["gain_minADE"]) for r in rows)
    h = horizon_curve(ood_data, router="learned", deep="mtr")
    assert [r["horizon_steps"] for r in h] == list(range(1, 81))
    # the minADEs the gain comes from: over the whole horizon they are the table's per-sample
    # minADE_K of the deep expert, the rule expert and the routed choice
    ok = np.isfinite(ood_data.min_ade).all(axis=1)
    ade = ood_data.min_ade[ok]
    routed = ade[np.arange(ade.shape[0]), ood_data.choices["learned"][ok]]
    last = h[-1]
    assert last["deep_minADE"] == pytest.approx(ade[:, 0].mean(), rel=1e-5)
    assert last["rule_minADE"] == pytest.approx(ade[:, -1].mean(), rel=1e-5)
    assert last["ape_minADE"] == pytest.approx(routed.mean(), rel=1e-5)
    for r in (h[0], h[39], last):
        assert r["gain_minADE"] == pytest.approx(100.0 * (1.0 - r["ape_minADE"] / r["deep_minADE"]), abs=1e-6)
    # APE routes per sample: choosing the deep expert everywhere gains exactly 0 at every
    # horizon; the oracle's choice (lowest minADE over the whole horizon) gains >= 0 there.
    import copy

    forced = copy.copy(ood_data)
    forced.choices = {**ood_data.choices, "learned": np.zeros_like(ood_data.choices["learned"])}
    assert all(abs(r["gain_minADE"]) < 1e-9 for r in horizon_curve(forced, router="learned", deep="mtr"))
    forced.choices = {**ood_data.choices, "learned": ood_data.choices["oracle"]}
    assert horizon_curve(forced, router="learned", deep="mtr")[-1]["gain_minADE"] >= -1e-9


def test_the_set_level_row_is_its_support_row_or_the_rule_everywhere(tiny_result):
    """``learned+cons@set`` (the default APE) takes ``learned+cons``'s choices on a set at most
    ``set_fallback_share`` of which is outside the support, the rule expert everywhere on the
    others; its table row is scored from those choices."""
    cfg = BenchConfig(**{k: v for k, v in tiny_result.config.items() if k != "training"})
    share = cfg.set_fallback_share
    for d in tiny_result.directions:
        for (deep, test), data in d.collected.items():
            outside = data.outside_support["learned+cons"]
            assert outside.dtype == bool and outside.shape == (len(data),)
            at_set, base = data.choices["learned+cons@set"], data.choices["learned+cons"]
            if outside.mean() > share:
                assert (at_set == len(data.names) - 1).all()
            else:
                assert np.array_equal(at_set, base)
            row = next(r for r in d.rows if r["method"] == f"APE ({deep}, learned+cons@set)" and r["test"] == test)
            from apekit.bench.runner import _metrics_row

            again = _metrics_row("x", test, d.source, *data.routed("learned+cons@set"), data, cfg)
            assert row["minADE"] == pytest.approx(again["minADE"]) and row["router"] == "learned+cons@set"


def test_the_set_only_row_is_the_plain_learned_router_or_the_rule_everywhere(tiny_result):
    """``learned+cons@set-only`` reads ``learned+cons``'s outside-the-support
    flags but keeps the plain learned router's choices on a set that does not fall back."""
    cfg = BenchConfig(**{k: v for k, v in tiny_result.config.items() if k != "training"})
    assert "cons@set-only" in cfg.support
    for d in tiny_result.directions:
        for (deep, test), data in d.collected.items():
            only, learned = data.choices["learned+cons@set-only"], data.choices["learned"]
            if data.outside_support["learned+cons"].mean() > cfg.set_fallback_share:
                assert (only == len(data.names) - 1).all()
            else:
                assert np.array_equal(only, learned)
            methods = [r["method"] for r in d.rows if r["test"] == test]
            assert f"APE ({deep}, learned+cons@set-only)" in methods
    from apekit.bench.commands import default_router

    assert default_router(tiny_result.directions[0].collected[("mtr", "urban")]) == "mix+cons@set-only"


def test_the_ood_mix_curve_of_a_set_level_router_decides_on_each_drawn_set(tiny_result):
    import copy

    d = tiny_result.directions[0]
    pools = []
    for test in ("urban", "highway"):
        data = copy.copy(d.collected[("mtr", test)])
        rule = np.full(len(data), len(data.names) - 1)
        data.choices = {**data.choices, "rule": rule}
        data.outside_support = {**data.outside_support, "learned+cons": np.ones(len(data), bool)}
        pools.append(data)
    everywhere = ood_mix_curve(*pools, router="rule", deep="mtr", repeats=2)
    at_set = ood_mix_curve(*pools, router="learned+cons@set", deep="mtr", repeats=2, max_share=0.5)
    assert [r["gain_minADE"] for r in at_set] == pytest.approx([r["gain_minADE"] for r in everywhere])
    never = ood_mix_curve(*pools, router="learned+cons@set", deep="mtr", repeats=2, max_share=1.0)
    base = ood_mix_curve(*pools, router="learned+cons", deep="mtr", repeats=2)
    assert [r["gain_minADE"] for r in never] == pytest.approx([r["gain_minADE"] for r in base], nan_ok=True)
    only = ood_mix_curve(*pools, router="learned+cons@set-only", deep="mtr", repeats=2, max_share=0.5)
    assert [r["gain_minADE"] for r in only] == pytest.approx([r["gain_minADE"] for r in everywhere])
    only_never = ood_mix_curve(*pools, router="learned+cons@set-only", deep="mtr", repeats=2, max_share=1.0)
    plain = ood_mix_curve(*pools, router="learned", deep="mtr", repeats=2)
    assert [r["gain_minADE"] for r in only_never] == pytest.approx([r["gain_minADE"] for r in plain], nan_ok=True)
    # the default APE's composed output decides the same way: the rule on a set that falls back, the mix else
    mix_only = ood_mix_curve(*pools, router="mix+cons@set-only", deep="mtr", repeats=2, max_share=0.5)
    assert [r["gain_minADE"] for r in mix_only] == pytest.approx([r["gain_minADE"] for r in everywhere])
    mix_never = ood_mix_curve(*pools, router="mix+cons@set-only", deep="mtr", repeats=2, max_share=1.0)
    mix = ood_mix_curve(*pools, router="mix", deep="mtr", repeats=2)
    assert [r["gain_minADE"] for r in mix_never] == pytest.approx([r["gain_minADE"] for r in mix], nan_ok=True)


def test_across_seeds_is_the_mean_and_spread_of_each_point():
    from apekit.bench.ablations import across_seeds

    a = [{"horizon_steps": 1, "gain_minADE": 10.0, "gain_minFDE": 4.0, "n": 5},
         {"horizon_steps": 2, "gain_minADE": None, "gain_minFDE": 6.0, "n": 0}]
    b = [{"horizon_steps": 1, "gain_minADE": 20.0, "gain_minFDE": 8.0, "n": 7},
         {"horizon_steps": 2, "gain_minADE": 30.0, "gain_minFDE": 2.0, "n": 3}]
    rows = across_seeds([a, b], "horizon_steps")
    assert rows[0] == {"horizon_steps": 1, "gain_minADE": 15.0, "gain_minADE_std": 5.0, "gain_minFDE": 6.0,
                       "gain_minFDE_std": 2.0, "n": 12, "seeds": 2}
    assert rows[1]["gain_minADE"] == 30.0 and rows[1]["gain_minADE_std"] == 0.0  # undefined points skipped
    assert across_seeds([a], "horizon_steps") == a
    with pytest.raises(ValueError, match="disagree"):
        across_seeds([a, b[::-1]], "horizon_steps")


def test_ablate_with_several_seeds_reports_every_seeds_curve(tiny_result, tmp_path, monkeypatch):
    """`apekit ablate --seeds` trains once per seed; the curve is the mean over every seed's own
    curve (it once reported the last seed's alone)."""
    import copy
    import csv

    import apekit.bench.runner as runner
    from apekit.bench.ablations import across_seeds
    from apekit.bench.commands import default_router
    from apekit.cli import main

    trained = tiny_result.directions[0]
    router = default_router(trained.collected[("mtr", "urban")])
    assert router == "mix+cons@set-only"
    first, second = copy.copy(trained), copy.copy(trained)
    for run, prefer in ((first, 0), (second, 1)):  # the first seed's router prefers mtr, the second's constvel
        ood = copy.copy(trained.collected[("mtr", "highway")])
        scores = np.full((len(ood), 2), -10.0, np.float32)
        scores[:, prefer] = 10.0
        ood.scores = {**ood.scores, "learned": scores}
        ood.outside_support = {**ood.outside_support, "learned+cons": np.zeros(len(ood), bool)}  # never falls back
        run.collected = {**trained.collected, ("mtr", "highway"): ood}
    fake = copy.copy(tiny_result)
    fake.seed_directions = [[first], [second]]
    monkeypatch.setattr(runner, "run_bench", lambda cfg, progress=True: fake)
    assert main(["ablate", "horizon", "--quick", "--seeds", "3,4", "--no-progress", "--out", str(tmp_path)]) == 0
    with open(next(tmp_path.glob("horizon-*.csv"))) as f:
        got = list(csv.DictReader(f))
    curves = [horizon_curve(d.collected[("mtr", "highway")], router=router, deep="mtr") for d in (first, second)]
    want = across_seeds(curves, "horizon_steps")
    assert len(got) == len(want) == 80 and got[0]["seeds"] == "2"
    assert max(w["gain_minADE_std"] for w in want) > 0.1  # the two seeds' curves differ
    for g, w in zip(got, want):
        assert float(g["gain_minADE"]) == pytest.approx(w["gain_minADE"])
        assert float(g["gain_minADE_std"]) == pytest.approx(w["gain_minADE_std"])
        assert float(g["ape_minADE"]) == pytest.approx(w["ape_minADE"])  # averaged, not the first seed's
    assert any(abs(a["ape_minADE"] - b["ape_minADE"]) > 1e-6 for a, b in zip(*curves))
    assert got[-1]["ape_minADE"] and float(got[-1]["ape_minADE"]) == pytest.approx(
        (curves[0][-1]["ape_minADE"] + curves[1][-1]["ape_minADE"]) / 2)


def test_ape_checkpoint_round_trip_and_viz(tiny_result, tmp_path):
    from apekit.bench.viz import draw_cases

    d = tiny_result.directions[0]
    ape = d.apes["mtr"]
    path = save_ape(ape, tmp_path / "ape.pt")
    again = load_ape(path)
    batch = d.test_sets["urban"].batch(list(range(min(4, len(d.test_sets["urban"])))))
    a, b = ape.predict(batch), again.predict(batch)
    assert torch.allclose(a.prediction.trajectories, b.prediction.trajectories)
    assert torch.equal(a.choice, b.choice)
    png = draw_cases(ape, d.test_sets["urban"], str(tmp_path / "cases.png"), per_kind=1)
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "apekit.cli", *args], capture_output=True, text=True)


def test_cli_bad_file_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "broken.tfrecord"
    bad.write_bytes(b"\x00" * 5)
    proc = _cli("data", "inspect", str(bad))
    assert proc.returncode == 2
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "broken.tfrecord" in err[0] and "Traceback" not in proc.stderr
    proc = _cli("--debug", "data", "inspect", str(bad))
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_cli_inspect_json_on_real_files(shared_data):
    proc = _cli("data", "inspect", str(shared_data / "womd"), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    (sc,) = out["scenarios"]
    assert sc["scenario_id"] == "637f20cafde22ff8" and sc["steps"] == 91 and sc["tracks"] == 83
    assert len(sc["tracks_to_predict"]) == 3 and sc["samples"] == 3
    assert sc["map_features"] == 301


def test_cli_unknown_expert_is_a_clear_error():
    proc = _cli("bench", "--experts", "nope,constvel", "--quick", "--no-progress")
    assert proc.returncode == 2 and "unknown expert 'nope'" in proc.stderr


def test_several_deep_experts_give_one_ape_each_plus_ape_over_all(tmp_path, monkeypatch):
    monkeypatch.setenv("APEKIT_CACHE", str(tmp_path))
    cfg = BenchConfig(experts=("mtr", "wayformer", "constvel"), train="synthetic:urban?n=6&seed=0",
                      test=("synthetic:highway?n=6&seed=0",), epochs=1, max_train_batches=2, workers=1,
                      expert_config={"mtr": TINY_MTR, "wayformer": {"variant": "small"}})
    res = run_bench(cfg, progress=False)
    methods = {r["method"] for r in res.rows}
    assert {"APE (mtr)", "APE (wayformer)", "APE (all)", "Oracle (all)", "wayformer (zero-shot)"} <= methods
    all_data = res.directions[0].collected[("all", "highway")]
    assert all_data.names == ("mtr", "wayformer", "constvel")
    assert all_data.scores["learned"].shape[1] == 3


def test_config_file_routers_and_experts_hold_unless_the_command_line_names_them(tmp_path):
    """`--config` sets any BenchConfig field; the CLI's --router / --experts override it only when
    given (a config's routers were once silently replaced by the CLI default)."""
    from apekit.bench.commands import _config_from_args
    from apekit.cli import build_parser

    cfg_file = tmp_path / "c.json"
    cfg_file.write_text(json.dumps({"routers": ["learned"], "experts": ["wayformer", "constvel"]}))
    parser = build_parser()
    for command in ("bench", "ablate"):
        extra = ["horizon"] if command == "ablate" else []
        cfg = _config_from_args(parser.parse_args([command, *extra, "--config", str(cfg_file)]),
                                one_direction=command == "ablate")
        assert cfg.routers == ("learned",) and cfg.experts == ("wayformer", "constvel")
        cfg = _config_from_args(parser.parse_args([command, *extra, "--config", str(cfg_file), "--router",
                                                   "learned,bootstrap", "--experts", "mtr,constvel"]),
                                one_direction=command == "ablate")
        assert cfg.routers == ("learned", "bootstrap") and cfg.experts == ("mtr", "constvel")
        plain = _config_from_args(parser.parse_args([command, *extra]), one_direction=command == "ablate")
        assert plain.routers == ("learned", "bootstrap") and plain.experts == ("mtr", "constvel")
    with pytest.raises(ValueError, match="--router accepts"):
        _config_from_args(parser.parse_args(["bench", "--router", "oracle"]))


def test_mix_under_a_set_level_entry_is_the_rule_where_it_falls_back_and_the_mix_elsewhere(tiny_result):
    """``APE (mtr, mix, cons@set[-only])``: a set that falls back as a whole scores as the rule
    expert's row; under ``@set-only`` a set that stays scores as the plain ``mix`` row; under
    ``@set`` a set that stays and has no sample outside the support, too."""
    from apekit.routing.set_fallback import set_falls_back

    metrics = ("minADE", "minFDE", "miss_rate", "mAP")
    compared = 0
    for d in tiny_result.directions:
        rows = {(r["method"], r["test"]): r for r in d.rows}
        for (deep, test), data in d.collected.items():
            outside = data.outside_support["learned+cons"]
            falls = set_falls_back(outside, max_share=tiny_result.config["set_fallback_share"])
            for entry, per_sample in (("cons@set", True), ("cons@set-only", False)):
                hybrid = rows[(f"APE ({deep}, mix, {entry})", test)]
                assert hybrid["router"] == f"mix+{entry}" and hybrid["num_samples"] == rows[("constvel", test)]["num_samples"]
                if falls:
                    expected = rows[("constvel", test)]
                elif not per_sample or not outside.any():
                    expected = rows[(f"APE ({deep}, mix)", test)]
                else:
                    continue
                assert all(hybrid[m] == expected[m] for m in metrics), (entry, test, falls)
                compared += 1
    assert compared >= 2


def test_the_composed_rows_intervals_and_gap_closed_come_from_the_one_output_function(tiny_result):
    """Every ``APE (<deep>, mix[, <entry>])`` row scores :meth:`Collected.output` (the function
    ``apekit predict`` and the ablations call), reports its gap closed from its own per-sample
    minADE, and the default APE's row has a paired interval; for an argmax router the per-sample
    minADE and gap closed are the routing diagnostics' own."""
    from apekit.bench.runner import composed_outputs
    from apekit.bench.seeds import per_sample_difference
    from apekit.evaluation import score
    from apekit.metrics import min_ade
    from apekit.routing.diagnostics import prediction_gap_closed, routing_diagnostics

    cfg = BenchConfig(**{k: v for k, v in tiny_result.config.items() if k != "training"})
    d = tiny_result.directions[0]
    rows = {(r["method"], r["test"]): r for r in d.rows}
    for (deep, test), data in d.collected.items():
        names = composed_outputs(cfg, data)
        assert names == ["mix", "mix+cons@set", "mix+cons@set-only"]
        for name in names:
            traj, probs = data.output(name, k=cfg.k, max_share=cfg.set_fallback_share)
            row = rows[(f"APE ({deep}, {name.replace('+', ', ', 1)})", test)]
            assert row["minADE"] == score(traj, probs, data, k=cfg.k).minADE
            ade = data.per_sample_min_ade(name, k=cfg.k, max_share=cfg.set_fallback_share)
            assert np.allclose(ade, min_ade(traj, data.gt, data.gt_valid), equal_nan=True, atol=1e-5)
            assert row["gap_closed_minADE"] == prediction_gap_closed(data.min_ade, ade)
        ok = np.isfinite(data.min_ade).all(axis=1)
        diag = routing_diagnostics(data.min_ade[ok], data.choices["learned"][ok], data.scores["learned"][ok])
        assert prediction_gap_closed(data.min_ade, data.per_sample_min_ade("learned")) == diag.overall.gap_closed
        diff = per_sample_difference(data, "mix+cons@set-only", k=cfg.k, max_share=cfg.set_fallback_share)
        assert diff.shape == (int(ok.sum()),)
    iv = [i for i in tiny_result.meta["intervals"] if i["router"] == "mix+cons@set-only"]
    assert len(iv) == sum(len(dr.collected) for dr in tiny_result.directions)
    assert all(np.isfinite(i["ape_minus_best_minADE"]) for i in iv)
