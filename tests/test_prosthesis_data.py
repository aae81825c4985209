"""Prosthesis case study, phase 1: data loading, windowing (which rows go where), training."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from sarpdsl.casestudies import harness
from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis import replay
from sarpdsl.casestudies.prosthesis.data import TUNE_FRAC
from sarpdsl.casestudies.prosthesis.settings import GUARD_LAYER_CASE_SETTINGS
from sarpdsl.errors import DataError
from sarpdsl.networks.models import load_model, save_model


def test_shipped_splits_shapes() -> None:
    tr = P.load_walk("train")
    va = P.load_walk("validation")
    assert (tr.rows, va.rows) == (1000, 900)
    full = P.window_walk(tr, "full")
    part = P.window_walk(tr, "partial")
    assert full.states.shape == (1000 - 39, 80)
    assert part.states.shape == (961, 40)
    assert full.actions.shape == (961, 30) and full.features.shape == (961, 240)
    assert len(P.load_windows("validation")) == 861
    for arr in (full.states, full.actions, full.features):
        assert arr.dtype == np.float32 and np.isfinite(arr).all()


def test_window_rows_exact() -> None:
    """Window i: state = rows i..i+9 (t*C + ch), action = ankle rows i+10..i+39, feature = rows i+10..i+39."""
    walk = P.load_walk("validation")
    ch = walk.channels
    w = P.window_walk(walk, "full")
    wp = P.window_walk(walk, "partial")
    for i in (0, 17, len(w) - 1):
        for t in (0, 9):
            for c in (0, 3, 4, 7):
                assert w.states[i, t * 8 + c] == ch[i + t, c]
            assert wp.states[i, t * 4 + 2] == ch[i + t, 2]
        assert np.array_equal(w.actions[i], walk.ankle[i + 10 : i + 40])
        assert w.features[i, 0 * 8 + 5] == ch[i + 10, 5]
        assert w.features[i, 29 * 8 + 7] == ch[i + 39, 7]
        assert w.last_ankle[i] == walk.ankle[i + 9]
    # the last window uses the very last row
    assert w.features[-1, -1] == ch[-1, -1]


def _write_split(d: Path, split: str, ankle: np.ndarray, limbs: np.ndarray, forces: np.ndarray) -> None:
    d.mkdir(parents=True, exist_ok=True)
    np.save(d / f"dankle_{split}.npy", ankle)
    np.save(d / f"dfemur_dtibia_{split}.npy", limbs)
    np.save(d / f"force_{split}.npy", forces)


def test_bad_data_gives_data_errors(tmp_path: Path) -> None:
    va = P.load_walk("validation")
    a, li, f = va.ankle[:100, None], va.limbs[:100], va.forces[:100]
    with pytest.raises(DataError, match="no such data file"):
        P.load_walk("test", tmp_path)
    _write_split(tmp_path / "cols", "test", a, li[:, :3], f)
    with pytest.raises(DataError, match=r"expected shape \(T, 4\), got \(100, 3\)"):
        P.load_walk("test", tmp_path / "cols")
    _write_split(tmp_path / "rows", "test", a, li, f[:90])
    with pytest.raises(DataError, match="mismatched row counts"):
        P.load_walk("test", tmp_path / "rows")
    bad = f.copy()
    bad[7, 2] = np.nan
    _write_split(tmp_path / "nan", "test", a, li, bad)
    with pytest.raises(DataError, match=r"non-finite values \(first at row 7"):
        P.load_walk("test", tmp_path / "nan")
    _write_split(tmp_path / "short", "test", a[:20], li[:20], f[:20])
    with pytest.raises(DataError, match="H \\+ Q = 40"):
        P.load_walk("test", tmp_path / "short")
    d = tmp_path / "pickle"
    _write_split(d, "test", a, li, f)
    np.save(d / "force_test.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DataError, match="pickled"):
        P.load_walk("test", d)
    with pytest.raises(DataError, match="observation"):
        P.window_walk(va, "half")  # type: ignore[arg-type]
    # values past float32's range are finite in float64 but inf once read: refused before any training
    huge = li.astype(np.float64)
    huge[3, 1] = 1e39
    _write_split(tmp_path / "huge", "test", a, huge, f)
    with pytest.raises(DataError, match=r"beyond float32's range .*first at row 3"):
        P.load_walk("test", tmp_path / "huge")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(DataError, match="is a file, expected a data directory"):
        P.load_walk("test", tmp_path / "afile")
    dird = tmp_path / "dirfile"
    _write_split(dird, "test", a, li, f)
    (dird / "force_test.npy").unlink()
    (dird / "force_test.npy").mkdir()
    with pytest.raises(DataError, match=r"is a directory, expected a \.npy data file"):
        P.load_walk("test", dird)


def test_holdout_is_disjoint_tail() -> None:
    w = P.load_windows("train")
    fit, hold = P.split_holdout(w, 0.2)
    assert fit.start.max() + P.H + P.Q - 1 < hold.start.min()
    assert hold.start.max() == w.start.max()


def test_quick_training_folds_normalisation_and_roundtrips(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = dataclasses.replace(P.TrainConfig.quick(), max_epochs=4, patience=2)
    policy, predictor, info = P.train_models("full", seed=3, config=cfg, cache_dir=tmp_path)
    assert [type(m).__name__ for m in policy] == ["Linear", "ReLU", "Linear", "ReLU", "Linear"]
    assert policy[0].in_features == 80 and policy[2].in_features == 512 and policy[-1].out_features == 30
    assert predictor[0].in_features == 110 and predictor[-1].out_features == 240
    val = P.load_windows("validation")
    with torch.no_grad():
        a = policy(torch.from_numpy(val.states)).numpy()
    # raw units: the predicted ankle angles live in degrees around the data's mean, not around 0
    assert abs(float(a.mean()) - float(val.actions.mean())) < 10.0
    acc = info["predictor_accuracy"]["validation"]
    assert set(acc) >= {"limbs", "forces", "per_channel"} and acc["forces"]["var"] > 100
    save_model(policy, tmp_path / "p.sarpmodel")
    again = load_model(tmp_path / "p.sarpmodel")
    x = torch.from_numpy(val.states[:5])
    assert torch.equal(again(x), policy(x))
    # the cache returns the very same models
    p2, _f2, info2 = P.train_models("full", seed=3, config=cfg, cache_dir=tmp_path)
    assert info2["from_cache"] and torch.equal(p2(x), policy(x))


def test_skip_mlp_rewrite_is_exact() -> None:
    torch.manual_seed(0)
    m = harness.SkipMLP(7, [16, 16], 3)
    with torch.no_grad():
        m.skip.weight.normal_()
    seq = m.to_sequential()
    x = torch.randn(50, 7)
    assert torch.allclose(seq(x), m(x), atol=1e-5)


def test_training_is_deterministic_given_seed() -> None:
    torch.set_num_threads(1)
    w = P.load_windows("train", "partial")
    fit, hold = P.split_holdout(w)
    cfg = dataclasses.replace(P.TrainConfig.quick(), max_epochs=2, patience=2)
    p1, _ = P.train_policy(fit.subset(slice(0, 200)), hold, seed=5, config=cfg)
    p2, _ = P.train_policy(fit.subset(slice(0, 200)), hold, seed=5, config=cfg)
    x = torch.from_numpy(hold.states)
    assert torch.equal(p1(x), p2(x))


def test_sensor_noise_recovers_white_noise_and_eps_covers_it() -> None:
    """On a smooth walk plus white noise of known std, the estimator finds that std; the certify
    eps is never below the estimate and is rounded up to 3 significant digits."""
    rng = np.random.default_rng(0)
    t = np.arange(5000, dtype=np.float64)
    sig = np.array([0.02, 0.05, 0.03, 0.04, 0.6, 0.5, 0.3, 0.4])
    smooth = np.stack([np.sin(t / 200.0 + k) * (1 + 40 * (k >= 4)) for k in range(8)], axis=1)
    x = smooth + rng.normal(size=smooth.shape) * sig
    walk = P.Walk("syn", x[:, 0].astype(np.float32), x[:, :4].astype(np.float32), x[:, 4:].astype(np.float32), "syn")
    est = P.sensor_noise(walk)
    assert est == pytest.approx(sig, rel=0.06)
    eps = P.certify_eps(est)
    assert np.all(eps >= est) and np.all(eps - est <= est * 0.011)
    assert P.certify_eps(np.array([0.012341, 1.0, 0.5, 2e-4, 0.0, 3.0, 0.1, 0.7]))[[0, 1, 3, 4]] == pytest.approx(
        [0.0124, 1.0, 2e-4, 0.0])
    with pytest.raises(DataError):
        P.certify_eps(np.array([np.nan] * 8))


def test_certify_domains_replace_eps_per_channel() -> None:
    from sarpdsl.language.spec import load_spec
    eps8 = np.arange(1, 9, dtype=np.float64) / 100
    for case in P.CASES:
        obs = P.CASE_OBSERVATION[case]
        spec = load_spec(str(P.spec_path(case)))
        (dom,) = P.certify_domains(spec, eps8, obs)
        c = P.state_channels(obs)
        assert dom.eps.shape == (10 * c,)
        # state[t*C + ch] gets the eps of channel ch at every history step t
        assert np.array_equal(dom.eps.reshape(10, c), np.tile(eps8[:c], (10, 1)))
        assert dom.constraints == spec.domains[0].constraints


def _const_linear(in_dim: int, out_dim: int, bias: float, pick: int | None = None) -> torch.nn.Sequential:
    lin = torch.nn.Linear(in_dim, out_dim)
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.fill_(bias)
        if pick is not None:
            lin.weight[:, pick] = 1.0
    return torch.nn.Sequential(lin)


def test_pd_tracking_has_no_overshoot() -> None:
    g = P.PDGains()
    out = replay._pd_track(0.0, 0.0, np.full(40, 10.0), g)
    assert np.all(np.diff(out) >= -1e-12) and out.max() <= 10.0 + 1e-9 and abs(out[-1] - 10.0) < 1e-6


def test_closed_loop_replay_feeds_predicted_forces_back() -> None:
    """Policy = last state row's force1 (on every planned step); predictor = constant forces 7.
    From the second step on, the state's last row holds the fed-back prediction, so the command is 7."""
    walk = P.load_walk("validation")
    policy = _const_linear(80, 30, 0.0, pick=9 * 8 + 4)
    predictor = _const_linear(110, 240, 7.0)
    rp = P.closed_loop_replay(policy, predictor, walk, "full", steps=50)
    assert rp["ankle_command"][0] == pytest.approx(float(walk.forces[9, 0]))
    assert np.allclose(rp["ankle_command"][1:], 7.0)
    s = rp["summary"]
    assert s["steps"] == 50 and s["max_predicted_force"] == pytest.approx(7.0) and s["max_plan_rate"] == 0.0
    assert s["pct_steps_force_ge_50"] == 0.0
    # partial observation: limb channels only, nothing fed back; a constant policy is tracked smoothly
    rp2 = P.closed_loop_replay(_const_linear(40, 30, 20.0), _const_linear(70, 240, 60.0), walk, "partial")
    assert rp2["summary"]["steps"] == walk.rows - P.H and rp2["summary"]["pct_steps_force_ge_50"] == 100.0
    assert abs(rp2["ankle_executed"][-1] - 20.0) < 1e-6


def test_interrupted_repair_stops_the_demo_without_a_report(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import types

    import sarpdsl.repairing.sarp as R

    def fake_train(obs: str, *a: object, **k: object) -> tuple[torch.nn.Sequential, torch.nn.Sequential, dict]:
        c = P.state_channels(obs)  # type: ignore[arg-type]
        acc = {"holdout": {}, "validation": {}}
        return (_const_linear(10 * c, 30, 0.0), _const_linear(10 * c + 30, 240, 0.0),
                {"policy_training": {}, "predictor_training": {}, "policy_accuracy": acc, "predictor_accuracy": acc})

    monkeypatch.setattr(P, "train_models", fake_train)
    monkeypatch.setattr(R, "repair", lambda *a, **k: types.SimpleNamespace(interrupted=True))
    with pytest.raises(KeyboardInterrupt):
        P.run_demo(tmp_path / "out", quick=True, cases=("pressure_partial",), progress=False)
    assert not (tmp_path / "out" / "report.json").exists() and not (tmp_path / "out" / "report.html").exists()


def test_run_demo_rejects_bad_arguments_before_training(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(DataError, match="not a directory"):
        P.run_demo(f, quick=True, progress=False)
    with pytest.raises(DataError, match="unknown prosthesis case 'pressure'"):
        P.run_demo(tmp_path / "o", quick=True, cases=("pressure",), progress=False)
    with pytest.raises(DataError, match="no such data file"):
        P.run_demo(tmp_path / "o", quick=True, eval_data=tmp_path, progress=False)
    with pytest.raises(DataError, match="workers must be an integer >= 1, got 0"):
        P.run_demo(tmp_path / "o", quick=True, workers=0, progress=False)


def test_demo_workers_at_most_one_per_case_and_core() -> None:
    from sarpdsl.casestudies.prosthesis.pipeline import demo_workers
    from sarpdsl.casestudies.prosthesis.settings import DEMO_WORKERS

    cores = os.cpu_count() or 1
    assert demo_workers(None, 1) == 1 and demo_workers(1, 3) == 1
    assert demo_workers(None, 3) == min(DEMO_WORKERS, 3, cores)
    assert demo_workers(8, 2) == min(2, cores)
    with pytest.raises(DataError, match="workers"):
        demo_workers(-1, 3)


def test_tune_heldout_split_shares_no_row() -> None:
    va = P.load_windows("validation", "full")
    tune, held = P.split_tune_heldout(va)
    assert (len(tune), len(held)) == (411, 411)
    assert int(tune.start.max()) + P.H + P.Q - 1 < int(held.start.min())


def test_head_walk_is_the_tuning_part_and_never_reaches_the_heldout_rows() -> None:
    vw = P.load_walk("validation")
    tune, held = P.split_tune_heldout(P.window_walk(vw, "full"))
    head = P.window_walk(P.head_walk(vw, TUNE_FRAC), "full")
    np.testing.assert_array_equal(head.states, tune.states)
    np.testing.assert_array_equal(head.actions, tune.actions)
    quarter = P.head_walk(vw, TUNE_FRAC * 0.5)
    assert quarter.rows == 225 and quarter.rows <= int(held.start.min())
    np.testing.assert_array_equal(quarter.forces, vw.forces[:225])
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(DataError, match="frac"):
            P.head_walk(vw, bad)
    with pytest.raises(DataError, match="fewer than one window"):
        P.head_walk(vw, 0.01)


def test_run_case_rejects_a_bad_tune_repair_frac() -> None:
    st = dataclasses.replace(GUARD_LAYER_CASE_SETTINGS["action_rate"], tune_repair_frac=1.5)
    with pytest.raises(DataError, match="tune_repair_frac"):
        P.run_case("action_rate", torch.nn.Sequential(), torch.nn.Sequential(), settings=st)


def test_witness_scores_count_only_witnessed_unsafe_windows() -> None:
    from sarpdsl.casestudies.prosthesis.scoring import witness_scores

    before = np.array([True, False, False, False, False, True])
    after = np.array([True, True, False, True, False, False])
    wit = np.array([False, True, True, False, False, True])
    out = witness_scores(before, after, wit)
    # unsafe before: rows 1-4; witnessed among them: rows 1, 2 (row 1 fixed); unwitnessed: 3 (fixed), 4
    assert out["n_unsafe_before"] == 4 and out["n_witnessed"] == 2
    assert out["witnessed_pct"] == pytest.approx(50.0) and out["E_witnessed"] == pytest.approx(50.0)
    assert out["safe_after_unwitnessed_pct"] == pytest.approx(50.0)
    assert witness_scores(before, after, None)["E_witnessed"] is None
    assert witness_scores(np.ones(3, bool), np.ones(3, bool), np.ones(3, bool))["witnessed_pct"] is None


@pytest.mark.parametrize("case", ["pressure_full", "pressure_partial"])
def test_guard_constants_match_the_guarded_specs(case: str) -> None:
    """`signal_summary`'s inside-guards share uses the same limits as the guarded spec's constraints."""
    from sarpdsl.casestudies.prosthesis.scoring import case_signals, constraint_safe, signal_summary
    from sarpdsl.language.spec import load_spec

    spec = load_spec(str(P.spec_path(case, "guarded")))
    obs = P.CASE_OBSERVATION[case]
    w = P.load_windows("validation", obs).subset(slice(0, 400))
    torch.manual_seed(0)
    policy = torch.nn.Sequential(torch.nn.Linear(w.state_dim, 30))
    with torch.no_grad():  # plan_t = 25 + x0 (20 + 6 (-1)^t): rate 12 |x0| (> 8 for |x0| > 2/3), > 70 deg for x0 > 1.73
        policy[0].weight.zero_()
        policy[0].weight[:, 0] = 20.0 + 6.0 * torch.tensor([(-1.0) ** t for t in range(30)])
        policy[0].bias.fill_(25.0)
    predictor = torch.nn.Sequential(torch.nn.Linear(w.state_dim + 30, 240))
    masks = constraint_safe(spec, policy, predictor, w.states)
    inside = masks["ankle_range"] & masks["ankle_rate"]
    assert 0 < inside.sum() < len(w)  # the test can tell the two sides apart
    got = signal_summary(case_signals(policy, predictor, w))["pct_windows_inside_guards"]
    assert got == pytest.approx(100.0 * inside.mean())


def test_pressure_full_default_layer_is_smooth_by_construction() -> None:
    """The default pressure_full recipe's layer enforces the rate guard at its margin: steps <= 5 deg
    for any input, while the spec's rate guard stays 8 deg; the range stays the spec's -20..70 deg."""
    from sarpdsl.language.spec import load_spec
    from sarpdsl.repairing.guard_layer import action_guard, guard_layers

    st = P.DEFAULT_SETTINGS["pressure_full"]
    js = st.to_json()
    assert js["repair"]["guard_margin"] is True and js["target_aims"]["ankle_rate"] == 3.5
    assert "target_aims" not in P.DEFAULT_SETTINGS["pressure_partial"].to_json()  # older checkpoint names stay valid
    spec = load_spec(str(P.spec_path("pressure_full", "guarded")))
    margins = {"ankle_range.1": st.repair["margins"]["ankle_range"], "ankle_range.2": st.repair["margins"]["ankle_range"],
               "ankle_rate": st.repair["margins"]["ankle_rate"]}
    g = action_guard(spec, st.repair["guard_slack"], margins=margins)
    layer = torch.nn.Sequential(*guard_layers(g, torch.float32))
    x = torch.from_numpy(np.random.default_rng(0).normal(20.0, 300.0, (2000, 30)).astype(np.float32))
    out = layer(x).detach()
    assert st.repair["margins"]["ankle_range"] == 0.0
    assert float(torch.diff(out, dim=1).abs().max()) <= 5.0 and float(out.min()) >= -20.0 and float(out.max()) <= 70.0
    assert float(torch.diff(out, dim=1).abs().max()) > 4.9  # the input is wild: the rate clip is active
    assert [float(v.max()) for v in g.spec_bounds[1:2]] == [70.0]


def test_the_demo_cli_offers_every_variant() -> None:
    """`sarp demo --variant` keeps its own list (the CLI parses arguments without importing the case study): the same
    variants as the settings, in the same order."""
    import argparse

    from sarpdsl.casestudies.prosthesis.settings import VARIANTS
    from sarpdsl.cli.commands import demo

    p = argparse.ArgumentParser()
    demo.add_arguments(p)
    (action,) = [a for a in p._actions if "--variant" in a.option_strings]
    assert tuple(action.choices or ()) == VARIANTS
