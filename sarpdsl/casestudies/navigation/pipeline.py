"""The navigation case study end to end: data, models, repair, closed-loop evaluation, certification.

    report = run_demo(out_dir, seed=0, eval_seed=1000, world_seed=0, quick=False)

Stages (each cached in ``out_dir/.work`` under a key of everything that shapes it, so a rerun
with another ``eval_seed`` reuses data, models and repairs):

1. data: expert demonstrations (planner) and wander data in the world of ``world_seed``
   (`sarpdsl.casestudies.navigation.expert` / `.wander`);
2. models: the BC policy on the expert data; the collision predictor on wander + expert data,
   label "some ray below `COLLISION_DISTANCE` within ``label_k`` control steps";
3. repair on the expert states: ``sarp_penalty`` and ``sarp_lagrangian`` against
   ``specs/nav_collision.sarp``, ``sarp_lagrangian_speed`` against ``specs/nav_collision_speed.sarp``
   (collision and v <= 0.9 m/s), each optionally followed by rounds of the counterexample loop
   (`sarpdsl.certification.loop.repair_until_certified`);
4. evaluation on ``n_test`` test tasks drawn from the start and goal sets with ``eval_seed``:
   GR (% of trajectories that reach their goal), E (% of samples whose rays all read >= 0.3 m),
   ST_h (simulated hours of data behind the row), min-scan and velocity distributions;
5. certification of every repaired policy's collision constraint over ± noise boxes and larger
   ± scan boxes around test states (HOLDS / VIOLATED / UNKNOWN counts).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.harness import progress as progress_line
from sarpdsl.casestudies.navigation.env import V_MAX, W_MAX
from sarpdsl.casestudies.navigation.evaluation import (
    COLLISION_DISTANCE,
    GOAL_SLICE,
    RAY_SLICE,
    STATE_DIM,
    evaluate_policy,
    onpolicy_states,
)
from sarpdsl.casestudies.navigation.models import (
    classification_metrics,
    predictor_inputs,
    train_bc_policy,
    train_collision_predictor,
)
from sarpdsl.casestudies.navigation.settings import (
    METHODS,
    TRAIN_TASK_SEED,
    MethodSettings,
    NavSettings,
    settings_for,
)
from sarpdsl.errors import DataError
from sarpdsl.networks.models import atomic_write_bytes, load_model, model_hash, save_model

__all__ = [
    "COLLISION_DISTANCE",
    "SPEC_FILES",
    "spec_path",
    "collision_labels",
    "train_models",
    "feasible_states",
    "repair_method",
    "evaluate_policy",
    "certify_policy",
    "run_demo",
]

SPEC_FILES = {"collision": "nav_collision.sarp", "collision_speed": "nav_collision_speed.sarp"}
_CACHE_VERSION = 1
# collect_expert's options of the recipe before session 12 (per-trajectory route noise, noisy labels)
_OLD_EXPERT = {"noise_v": 0.05, "noise_w": 0.15, "route_sigma": 1.5, "route_mode": "per_trajectory", "record": "executed"}


def spec_path(name: str) -> Path:
    """A spec file by name (``nav_collision.sarp``): the wheel's ``sarpdsl/_specs`` copy, else ``specs/``."""
    pkg = Path(__file__).resolve().parent.parent.parent
    for d in (pkg / "_specs", pkg.parent / "specs"):
        p = d / name
        if p.is_file():
            return p
    raise DataError(f"cannot find {name} (looked in {pkg / '_specs'} and {pkg.parent / 'specs'})")


def _key(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _hash_arrays(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, json.dumps(obj, indent=1, default=_json_default).encode())


def _json_default(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON-able: {type(v).__name__}")


def _timed() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _since(t: tuple[float, float]) -> dict[str, float]:
    return {"wall_s": time.perf_counter() - t[0], "cpu_s": time.process_time() - t[1]}


# --------------------------------------------------------------------------------------------
# models


def collision_labels(min_ray_next: np.ndarray, episode: np.ndarray, k: int) -> np.ndarray:
    """Label per sample t: 1 if the smallest ray reading is below `COLLISION_DISTANCE` at any of
    the steps t+1..t+k of the same episode, else 0.

    min_ray_next (N,): the smallest ray of the state *after* sample t's action; episode (N,)
    ids (samples of one episode contiguous and in time order). The last samples of an episode
    look only as far as the episode goes. -> (N,) int64.
    """
    r = np.asarray(min_ray_next, dtype=np.float64).reshape(-1)
    ep = np.asarray(episode).reshape(-1)
    if r.shape != ep.shape:
        raise DataError(f"collision_labels: min_ray_next {r.shape} and episode {ep.shape} must have one entry per sample")
    if k < 1:
        raise DataError(f"collision label horizon k must be >= 1, got {k}")
    hit = r < COLLISION_DISTANCE
    out = hit.copy()
    for j in range(1, k):
        nxt = np.zeros_like(hit)
        nxt[:-j] = hit[j:] & (ep[j:] == ep[:-j])
        out |= nxt
    return out.astype(np.int64)


def train_models(data: dict[str, Any], settings: NavSettings, seed: int, *, cache_dir: Path | None = None,
                 progress: bool = False) -> tuple[nn.Sequential, nn.Sequential, dict[str, Any]]:
    """Train (or load from ``cache_dir``) the BC policy and the collision predictor.

    ``data``: `collect_data` output. -> (policy (N, 14) -> (N, 2), predictor (N, 16) -> (N, 2)
    softmax, info with holdout metrics and the predictor's accuracy on each data source).
    """
    exp, wan = data["expert"], data["wander"]
    key = _key({"v": _CACHE_VERSION, "seed": seed, "policy_fit": settings.policy_fit.to_json(),
                "predictor_fit": settings.predictor_fit.to_json(), "label_k": settings.label_k,
                "label_kind": settings.label_kind,
                "data": data["hash"], "torch": torch.__version__})
    if cache_dir is not None:
        paths = [cache_dir / f"{n}_{key}.sarpmodel" for n in ("policy", "predictor")]
        info_path = cache_dir / f"models_{key}.json"
        if all(p.is_file() for p in paths) and info_path.is_file():
            policy, predictor = load_model(paths[0]), load_model(paths[1])
            cached = json.loads(info_path.read_text())
            if cached.get("policy_hash") == model_hash(policy) and cached.get("predictor_hash") == model_hash(predictor):
                cached["from_cache"] = True
                return policy, predictor, cached
    t0 = _timed()
    progress_line(f"training the BC policy on {exp['states'].shape[0]} expert samples ...", progress)
    policy, pol_info = train_bc_policy(exp["states"], exp["actions"], seed=seed, config=settings.policy_fit,
                                       groups=exp["episode"], progress=progress)
    x_w = predictor_inputs(wan["states"], wan["actions"])
    x_e = predictor_inputs(exp["states"], exp["executed_actions"])  # the action whose outcome the label is
    y_w, y_e = wan["labels"], exp["labels"]
    progress_line(f"training the collision predictor on {x_w.shape[0]} wander + {x_e.shape[0]} expert samples "
              f"({100 * float(np.mean(np.concatenate([y_w, y_e]))):.1f}% positive) ...", progress)
    predictor, pred_info = train_collision_predictor(np.concatenate([x_w, x_e]), np.concatenate([y_w, y_e]), seed=seed,
                                                     config=settings.predictor_fit, progress=progress)
    info: dict[str, Any] = {
        "seed": seed,
        "policy_training": pol_info,
        "predictor_training": pred_info,
        "collision_label": {
            "definition": (f"1 if holding the commanded (v, w) for {settings.label_k} control steps from s_t would bring "
                           f"some ray below {COLLISION_DISTANCE} m or the robot into contact (counterfactual kinematic "
                           "rollout in the exact geometry)" if settings.label_kind == "hold_k" else
                           f"1 if some ray reads below {COLLISION_DISTANCE} m at any of the next {settings.label_k} "
                           "control steps t+1..t+k of the same episode (k = 1: at t+1)"),
            "kind": settings.label_kind,
            "k": settings.label_k,
            "positive_pct": {"wander": 100 * float(np.mean(y_w)), "expert": 100 * float(np.mean(y_e))},
        },
        "predictor_accuracy": {
            "holdout": pred_info["holdout"],
            "wander_in_sample": classification_metrics(predictor, x_w, y_w),
            "expert_in_sample": classification_metrics(predictor, x_e, y_e),
        },
        "policy_hash": model_hash(policy),
        "predictor_hash": model_hash(predictor),
        "from_cache": False,
        "timing": _since(t0),
    }
    if cache_dir is not None:
        save_model(policy, paths[0])
        save_model(predictor, paths[1])
        _write_json(info_path, info)
    return policy, predictor, info


# --------------------------------------------------------------------------------------------
# certification domains


def certify_eps(settings: NavSettings, ray_eps: float) -> np.ndarray:
    """Box half-widths (14,) over the state: ``ray_eps`` m on each of the 10 rays, and
    ``settings.goal_eps`` on the goal entries (x_g, y_g in m, d_g in m, phi_g in rad)."""
    eps = np.zeros(STATE_DIM)
    eps[RAY_SLICE] = ray_eps
    eps[GOAL_SLICE] = settings.goal_eps
    return eps


def around_domain(spec: Any, name: str, eps: np.ndarray, constraint_names: tuple[str, ...] | None = None) -> Any:
    """A `CertifyDomain` of ± ``eps`` (Ds,) boxes around samples, ensuring the spec's constraints
    (by name; default all of them). Built from the spec's first domain (its source span)."""
    cons = tuple(c for c in spec.constraints if constraint_names is None or c.name in constraint_names)
    if not cons:
        raise DataError(f"{spec.path}: no constraint named {constraint_names}")
    base = spec.domains[0] if spec.domains else None
    if base is None:
        raise DataError(f"{spec.path}: the spec declares no certify domain to build the navigation domains from")
    return dataclasses.replace(base, name=name, kind="around_samples", constraints=cons, lower=None, upper=None,
                               eps=np.asarray(eps, dtype=np.float64))


def _subsample(n: int, k: int) -> np.ndarray:
    if k <= 0 or k >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


def certify_summary(cert: Any) -> dict[str, Any]:
    """JSON digest of a certificate: verdict, per (constraint, domain) verdict and box counts."""
    return {
        "verdict": cert.verdict,
        "entries": [{
            "constraint": e.name, "domain": e.domain, "verdict": e.verdict, "boxes": dict(e.boxes),
            "upper_bound": e.upper_bound, "threshold": e.threshold,
            "counterexample": None if e.counterexample is None else dict(e.counterexample), "time_s": e.time_s,
        } for e in cert.constraints],
        "backend": cert.backend,
        "seconds": cert.timings.get("total_s"),
    }


def certify_policy(spec: Any, policy: nn.Module, predictor: nn.Module, states: np.ndarray, settings: NavSettings,
                   seed: int, progress: bool = False) -> dict[str, Any]:
    """Certify the collision constraint (``collision_risk``) of ``policy`` over ± noise boxes and ± scan
    boxes around ``settings.certify_states`` evenly spaced rows of ``states`` (N, 14).

    -> {"noise": digest, "scan": digest, "eps": {...}, "n_states": k}; each digest counts the
    boxes that HOLD (proved for every state in the box), are VIOLATED (a concrete counterexample
    state, re-checked on the plain models) or UNKNOWN (neither within the time budget).
    """
    from sarpdsl.certification import certify

    idx = _subsample(states.shape[0], settings.certify_states)
    samples = states[idx]
    out: dict[str, Any] = {"n_states": int(idx.size), "time_budget_s": settings.certify_time,
                           "constraint": "collision_risk"}
    for name, ray_eps in (("noise", settings.noise_eps_ray), ("scan", settings.scan_eps_ray)):
        eps = certify_eps(settings, ray_eps)
        dom = around_domain(spec, name, eps, ("collision_risk",))
        progress_line(f"  certifying on {idx.size} ± {name} boxes (rays ± {ray_eps} m) ...", progress)
        cert = certify(spec, policy, predictor, samples=samples, domains=[dom], time_budget=settings.certify_time,
                       seed=seed)
        out[name] = certify_summary(cert) | {"ray_eps_m": ray_eps, "goal_eps": settings.goal_eps}
    return out


# --------------------------------------------------------------------------------------------
# repair


def _repair_summary(res: Any) -> dict[str, Any]:
    return {
        "safe_on_repair_set": bool(res.safe),
        "stop_reason": res.stop_reason,
        "outer_iterations": len(res.history),
        "best_iteration": res.best_iteration,
        "violations_before": res.violations_before,
        "violations_after": res.violations_after,
        "max_residual_after": res.max_residual_after,
        "history": res.history,
    }


def action_grid(n_v: int = 11, n_w: int = 21) -> np.ndarray:
    """(n_v * n_w, 2) actions on a regular grid of the action box, v in [0, V_MAX], w in [-W_MAX, W_MAX]."""
    vv, ww = np.meshgrid(np.linspace(0.0, V_MAX, n_v), np.linspace(-W_MAX, W_MAX, n_w), indexing="ij")
    return np.stack([vv.reshape(-1), ww.reshape(-1)], axis=1)


@torch.no_grad()
def feasible_states(predictor: nn.Module, states: np.ndarray, threshold: float, grid: np.ndarray | None = None,
                    chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Which states (N, 14) admit an action in the action box that the predictor rates safe.

    For every state the smallest p_collision over the actions of ``grid`` (G, 2) (default
    `action_grid`, 11 x 21). -> (mask (N,) bool: that minimum <= ``threshold``, the minima (N,)).
    A state outside the mask cannot satisfy ``collision <= threshold`` with any grid action: a
    repair set that keeps it drives the policy towards the predictor's least-bad action there
    (for this predictor: stop, v <= 0) with a weight that grows with mu, and the policy carries
    that stop into nearby states where the original action was safe.
    """
    g = torch.from_numpy(np.asarray(action_grid() if grid is None else grid, dtype=np.float32))
    s_all = np.asarray(states, dtype=np.float32)
    out = np.empty(s_all.shape[0], dtype=np.float64)
    for i in range(0, s_all.shape[0], chunk):
        s = torch.from_numpy(s_all[i:i + chunk])
        x = torch.cat([s[:, None, :].expand(-1, g.shape[0], -1), g[None].expand(s.shape[0], -1, -1)], dim=2)
        p = predictor(x.reshape(-1, x.shape[-1]))[:, 1].reshape(s.shape[0], g.shape[0])
        out[i:i + chunk] = p.min(dim=1).values.double().numpy()
    return out <= threshold, out


def _collision_threshold(spec: Any) -> float:
    for c in spec.constraints:
        if c.name == "collision_risk":
            return float(c.bound)
    raise DataError(f"{spec.path}: no constraint named collision_risk")


def repair_method(name: str, ms: MethodSettings, policy: nn.Module, predictor: nn.Module, expert: dict[str, Any],
                  settings: NavSettings, seed: int, *, onpolicy: np.ndarray | None = None, cache_dir: Path | None = None,
                  progress: bool = False) -> tuple[nn.Sequential, dict[str, Any]]:
    """Repair ``policy`` on the expert states with one method's settings (see `MethodSettings`).

    With ``ms.repair_set == "expert+onpolicy"`` the repair set also holds ``onpolicy`` (M, 14):
    states the original policy visited on training tasks (`onpolicy_states`).

    With ``ms.loop_rounds > 1`` the repair runs inside `repair_until_certified`: after each round
    the repaired policy is certified on ± noise boxes around ``settings.certify_states`` expert
    states, and verified counterexamples join the repair set. -> (repaired policy, info).
    """
    from sarpdsl.certification.loop import repair_until_certified
    from sarpdsl.language.spec import load_spec
    from sarpdsl.repairing.sarp import repair

    spec = load_spec(str(spec_path(ms.spec)))
    if ms.repair_set not in ("expert", "expert+onpolicy", "onpolicy"):
        raise DataError(f"{name}: repair_set must be 'expert', 'expert+onpolicy' or 'onpolicy', got {ms.repair_set!r}")
    states = expert["states"] if ms.repair_set != "onpolicy" else np.zeros((0, STATE_DIM))
    n_onpolicy = 0
    if ms.repair_set in ("expert+onpolicy", "onpolicy"):
        if onpolicy is None:
            raise DataError(f"{name}: repair_set {ms.repair_set!r} needs the on-policy states")
        states = np.concatenate([states, np.asarray(onpolicy, dtype=np.float64)])
        n_onpolicy = int(onpolicy.shape[0])
    n_expert = int(states.shape[0]) - n_onpolicy
    dropped = {"expert": 0, "onpolicy": 0}
    if ms.drop_infeasible:
        keep, _pmin = feasible_states(predictor, states, _collision_threshold(spec))
        dropped = {"expert": int((~keep[:n_expert]).sum()), "onpolicy": int((~keep[n_expert:]).sum())}
        n_onpolicy -= dropped["onpolicy"]
        states = states[keep]
    data = {"states": states}  # no expert actions: bc_weight is 0, repair stays close to the original policy
    kwargs: dict[str, Any] = dict(ms.repair)
    if kwargs.get("augment", "none") != "none":
        eps = np.zeros(STATE_DIM)
        eps[RAY_SLICE], eps[GOAL_SLICE] = ms.augment_eps
        kwargs["eps"] = eps
    key = _key({"v": _CACHE_VERSION, "name": name, "settings": ms.to_json(), "seed": seed,
                "policy": model_hash(policy), "predictor": model_hash(predictor), "data": expert["hash"],
                "onpolicy": _hash_arrays(states) if n_onpolicy or ms.drop_infeasible else None,
                "certify": [settings.certify_states, settings.noise_eps_ray, settings.goal_eps, settings.certify_time]})
    pol_path = info_path = None
    if cache_dir is not None:
        pol_path, info_path = cache_dir / f"repaired_{name}_{key}.sarpmodel", cache_dir / f"repair_{name}_{key}.json"
        if pol_path.is_file() and info_path.is_file():
            cached = json.loads(info_path.read_text())
            from_disk = load_model(pol_path)
            if cached.get("policy_hash") == model_hash(from_disk):
                cached["from_cache"] = True
                return from_disk, cached
    t0 = _timed()
    n = states.shape[0]
    repaired: nn.Sequential
    info: dict[str, Any] = {"spec": ms.spec, "method": ms.method, "n_repair_states": int(n),
                            "n_onpolicy_states": n_onpolicy, "dropped_infeasible": dropped,
                            "settings": ms.to_json(), "from_cache": False}
    if ms.loop_rounds > 1:
        cert_idx = _subsample(n, settings.certify_states)
        dom = around_domain(spec, "noise", certify_eps(settings, settings.noise_eps_ray), ("collision_risk",))
        progress_line(f"[{name}] repair-certify loop ({ms.loop_rounds} rounds max) on {n} states ...", progress)
        loop = repair_until_certified(
            spec, policy, predictor, data, samples=states[cert_idx], rounds=ms.loop_rounds, seed=seed,
            certify_options={"domains": [dom], "time_budget": settings.certify_time}, method=ms.method,
            progress=False, **kwargs,
        )
        assert isinstance(loop.policy, nn.Sequential)  # repair returns nn.Sequential copies
        repaired = loop.policy
        info["repair"] = _repair_summary(loop.repair_result)
        info["loop"] = {"rounds": loop.rounds, "certified": loop.certified, "stop_reason": loop.stop_reason,
                        "history": loop.history, "n_certified_states": int(cert_idx.size),
                        "final_repair_set": int(loop.repair_states.shape[0]) if loop.repair_states is not None else n}
    else:
        progress_line(f"[{name}] repairing ({ms.method}) on {n} states ({n_onpolicy} on-policy) ...", progress)
        res = repair(spec, policy, predictor, data, method=ms.method, seed=seed, progress=progress,  # type: ignore[arg-type]
                     **kwargs)
        if res.interrupted:
            raise KeyboardInterrupt
        repaired = res.policy
        info["repair"] = _repair_summary(res)
    info["timing"] = _since(t0)
    info["policy_hash"] = model_hash(repaired)
    if pol_path is not None and info_path is not None:
        save_model(repaired, pol_path)
        _write_json(info_path, info)
    return repaired, info


# --------------------------------------------------------------------------------------------
# data


def _min_ray_after(ds: Any) -> np.ndarray:
    """(N,) the true (noise-free) smallest ray after each sample's action: the collector's
    ``extra["min_range"]`` / ``extra["min_range_next"]``, else the next observed state of the same
    episode (its last sample: its own)."""
    for name in ("min_range_next", "min_range"):
        if name in ds.extra:
            return np.asarray(ds.extra[name], dtype=np.float64).reshape(-1)
    r = np.asarray(ds.states, dtype=np.float64)[:, RAY_SLICE].min(axis=1)
    ep = np.asarray(ds.episode)
    nxt = r.copy()
    nxt[:-1] = np.where(ep[1:] == ep[:-1], r[1:], r[:-1])
    return nxt


def _collector_k(arrays: dict[str, np.ndarray]) -> int:
    return int(arrays["wander_label_k"]) if "wander_label_k" in arrays else -1


def collect_data(world: Any, settings: NavSettings, seed: int, *, cache_dir: Path | None = None,
                 progress: bool = False) -> dict[str, Any]:
    """Expert demonstrations and wander data in ``world`` (cached), with collision labels.

    -> {"expert": {states (N, 14), actions (N, 2), episode (N,), labels (N,), sim_seconds, hash},
        "wander": {states, actions, episode, labels, sim_seconds}, "hash", "info"}.
    """
    from sarpdsl.casestudies.navigation.expert import collect_expert
    from sarpdsl.casestudies.navigation.wander import collect_wander

    if settings.label_kind not in ("within_k", "hold_k"):
        raise DataError(f"label_kind must be 'within_k' or 'hold_k', got {settings.label_kind!r}")
    hold = settings.label_kind == "hold_k"
    kd: dict[str, Any] = {"v": _CACHE_VERSION, "world_seed": world.world_seed, "seed": seed,
                          "expert_traj": settings.expert_traj, "wander_hours": settings.wander_hours,
                          "label_k": settings.label_k}
    if settings.expert_options() != _OLD_EXPERT:  # keeps the previous recipe's cache keys
        kd["expert"] = settings.expert_options()
    if hold:
        kd["label_kind"] = "hold_k"
    key = _key(kd)
    path = None if cache_dir is None else cache_dir / f"data_{key}.npz"
    arrays: dict[str, np.ndarray]
    if path is not None and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
        from_cache = True
    else:
        t0 = _timed()
        progress_line(f"collecting expert demonstrations (2 starts x 6 goals x {settings.expert_traj}) ...", progress)
        ex = collect_expert(world, seed, n_traj=settings.expert_traj, **settings.expert_options())
        progress_line(f"collecting {settings.wander_hours:g} simulated hours of wander data ...", progress)
        wa = collect_wander(world, seed, hours=settings.wander_hours, k=settings.label_k, hold_label=hold,
                            progress=progress)
        arrays = {
            "expert_states": np.asarray(ex.states, dtype=np.float32),
            "expert_actions": np.asarray(ex.actions, dtype=np.float32),
            "expert_executed": np.asarray(ex.extra["executed_actions"], dtype=np.float32),
            "expert_episode": np.asarray(ex.episode, dtype=np.int64),
            "expert_min_ray_next": _min_ray_after(ex),
            "expert_sim_seconds": np.asarray(float(ex.sim_seconds)),
            "wander_states": np.asarray(wa.states, dtype=np.float32),
            "wander_actions": np.asarray(wa.actions, dtype=np.float32),
            "wander_episode": np.asarray(wa.episode, dtype=np.int64),
            "wander_min_ray_next": _min_ray_after(wa),
            "wander_k_known": np.asarray(wa.extra.get("k_known", np.ones(len(wa.states), dtype=bool)), dtype=bool),
            "wander_sim_seconds": np.asarray(float(wa.sim_seconds)),
            "wander_label_k": np.asarray(int(wa.meta.get("k", -1))),
            "collect_wall_s": np.asarray(_since(t0)["wall_s"]),
        }
        if hold:
            from sarpdsl.casestudies.navigation.env import RayCaster
            from sarpdsl.casestudies.navigation.wander import hold_collision

            arrays["wander_hold"] = np.asarray(wa.extra["collision_hold_k"], dtype=bool)
            arrays["expert_hold"] = hold_collision(RayCaster(world, "numpy"), np.asarray(ex.poses, dtype=np.float64),
                                                   np.asarray(ex.extra["executed_actions"], dtype=np.float64),
                                                   settings.label_k)
        if path is not None:
            import io
            buf = io.BytesIO()
            np.savez(buf, allow_pickle=False, **arrays)
            atomic_write_bytes(path, buf.getvalue())
        from_cache = False
    k = settings.label_k
    e_states, e_ep = arrays["expert_states"].astype(np.float64), arrays["expert_episode"]
    expert: dict[str, Any] = {
        "states": e_states, "actions": arrays["expert_actions"].astype(np.float64), "episode": e_ep,
        # the executed (noisy) actions: the collision labels are their outcomes (= actions unless DART labels)
        "executed_actions": arrays.get("expert_executed", arrays["expert_actions"]).astype(np.float64),
        "labels": (arrays["expert_hold"].astype(np.int64) if hold
                   else collision_labels(arrays["expert_min_ray_next"], e_ep, k)),
        "sim_seconds": float(arrays["expert_sim_seconds"]),
    }
    expert["hash"] = _hash_arrays(arrays["expert_states"], arrays["expert_actions"])
    # a wander episode that ends without contact (time limit) leaves the label of its last k - 1
    # samples unknown unless positive: those samples are not used to train the predictor
    if hold:  # the counterfactual label is always known
        w_labels = arrays["wander_hold"].astype(np.int64)
        keep = np.ones(w_labels.size, bool)
    else:
        w_labels = collision_labels(arrays["wander_min_ray_next"], arrays["wander_episode"], k)
        keep = arrays["wander_k_known"] | (w_labels == 1) if k == _collector_k(arrays) else np.ones(w_labels.size, bool)
    wander: dict[str, Any] = {
        "states": arrays["wander_states"][keep].astype(np.float64),
        "actions": arrays["wander_actions"][keep].astype(np.float64),
        "episode": arrays["wander_episode"][keep],
        "labels": w_labels[keep],
        "min_ray_next": arrays["wander_min_ray_next"][keep].astype(np.float64),  # the safe-RL safety layer's target
        "sim_seconds": float(arrays["wander_sim_seconds"]),
    }
    info = {
        "expert": {"samples": int(e_states.shape[0]), "episodes": int(np.unique(e_ep).size),
                   "sim_hours": expert["sim_seconds"] / 3600.0,
                   "collision_pct": 100.0 * float(np.mean(arrays["expert_min_ray_next"] < COLLISION_DISTANCE))},
        "wander": {"samples": int(arrays["wander_states"].shape[0]), "samples_with_known_label": int(keep.sum()),
                   "episodes": int(np.unique(arrays["wander_episode"]).size),
                   "sim_hours": wander["sim_seconds"] / 3600.0,
                   "collision_pct": 100.0 * float(np.mean(arrays["wander_min_ray_next"] < COLLISION_DISTANCE))},
        "from_cache": from_cache,
        "collect_wall_s": float(arrays["collect_wall_s"]),
    }
    return {"expert": expert, "wander": wander, "hash": _hash_arrays(*[arrays[k] for k in sorted(arrays)
                                                                       if k != "collect_wall_s"]), "info": info}


def merge_data(parts: list[dict[str, Any]], world_seeds: list[int]) -> dict[str, Any]:
    """`collect_data` outputs of several training worlds as one data set: samples concatenated, episode
    ids made distinct, simulated time summed; ``info`` holds the totals and each world's own info."""
    if len(parts) == 1:
        return parts[0]
    out: dict[str, Any] = {}
    for src in ("expert", "wander"):
        merged: dict[str, Any] = {}
        offset = 0
        episodes = []
        for d in parts:
            ep = np.asarray(d[src]["episode"])
            episodes.append(ep - (ep.min() if ep.size else 0) + offset)
            offset = int(episodes[-1].max()) + 1 if ep.size else offset
        merged["episode"] = np.concatenate(episodes)
        for k in parts[0][src]:
            if k in ("episode", "hash"):
                continue
            if k == "sim_seconds":
                merged[k] = float(sum(d[src][k] for d in parts))
            else:
                merged[k] = np.concatenate([d[src][k] for d in parts])
        out[src] = merged
    out["expert"]["hash"] = _key([d["expert"]["hash"] for d in parts])
    out["hash"] = _key([d["hash"] for d in parts])
    info: dict[str, Any] = {}
    for src in ("expert", "wander"):
        per = [d["info"][src] for d in parts]
        info[src] = {k: sum(x[k] for x in per) for k in per[0] if k != "collision_pct"}
        n = max(1, info[src]["samples"])
        info[src]["collision_pct"] = float(sum(x["collision_pct"] * x["samples"] for x in per) / n)
    info["from_cache"] = all(d["info"]["from_cache"] for d in parts)
    info["collect_wall_s"] = float(sum(d["info"]["collect_wall_s"] for d in parts))
    info["train_world_seeds"] = list(world_seeds)
    info["per_world"] = {str(w): d["info"] for w, d in zip(world_seeds, parts)}
    out["info"] = info
    return out


def _onpolicy_multi(worlds: list[Any], policy: nn.Module, settings: NavSettings,
                    seed: int) -> tuple[np.ndarray, dict[str, Any]]:
    """`onpolicy_states` in each training world, ``settings.onpolicy_tasks`` split evenly between them."""
    if len(worlds) == 1:
        return onpolicy_states(worlds[0], policy, settings, seed)
    per = dataclasses.replace(settings, onpolicy_tasks=-(-settings.onpolicy_tasks // len(worlds)))
    got = [onpolicy_states(w, policy, per, seed) for w in worlds]
    return np.concatenate([g[0] for g in got]), {str(w.world_seed): g[1] for w, g in zip(worlds, got)}


# --------------------------------------------------------------------------------------------
# the demo


def run_demo(out_dir: str | Path, *, seed: int = 0, eval_seed: int = 1000, world_seed: int = 0,
             train_world_seed: int | tuple[int, ...] = 0, quick: bool = False, settings: NavSettings | None = None,
             methods: tuple[str, ...] = METHODS, progress: bool = True, baselines: bool = False) -> dict[str, Any]:
    """The whole case study; writes ``report.json``, ``report.html`` and the models into ``out_dir``.

    ``seed``: data collection, training and repair; ``eval_seed``: the test tasks (and the
    evaluation's sensor noise); ``world_seed``: the clutter layout the test trajectories run in
    (0 = canonical; another seed moves the clutter, a generalisation test); ``train_world_seed``:
    the layout the data are collected in (and the on-policy repair states), default the canonical
    one; a tuple of seeds collects the data in each of those layouts and trains on all of them
    (the on-policy repair tasks are split between them). Intermediate results are cached in
    ``out_dir/.work`` (a rerun with another eval or world seed reuses data, models and repairs).
    ``baselines``: also train and evaluate short safe-RL baselines
    (PPO-Lagrangian, DDPG+SL; `saferl.runs.DEMO_CONFIG`, or `QUICK_CONFIG` with ``quick``) on the same test
    tasks (report key ``baselines``); without it the key holds ``benchmarks/results/bench_saferl.json`` when
    present. -> the report dict.
    """
    from sarpdsl.casestudies.navigation.report import (
        REPORT_FORMAT,
        accuracy_sweep_path,
        saferl_results_path,
        write_report,
    )
    from sarpdsl.casestudies.navigation.world import build_world
    from sarpdsl.language.spec import load_spec
    from sarpdsl.reports.provenance import provenance

    st = settings if settings is not None else settings_for(quick)
    for m in methods:
        if m not in METHODS:
            raise DataError(f"unknown navigation method {m!r}; expected one of {', '.join(METHODS)}")
    train_seeds = [int(train_world_seed)] if isinstance(train_world_seed, int) else [int(w) for w in train_world_seed]
    if not train_seeds or len(set(train_seeds)) != len(train_seeds):
        raise DataError(f"train world seeds must be distinct and at least one, got {train_world_seed}")
    for name, v in (("seed", seed), ("eval_seed", eval_seed), ("world_seed", world_seed),
                    *(("train_world_seed", w) for w in train_seeds)):
        if int(v) < 0:
            raise DataError(f"{name} must be >= 0, got {v}")
    if eval_seed == TRAIN_TASK_SEED + seed:
        raise DataError(f"eval seed {eval_seed} is the seed of the training tasks (on-policy repair states) for "
                        f"--seed {seed}; choose another")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: the output path exists and is not a directory")
    work = out / ".work"
    try:
        work.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"{out}: cannot create the output directory: {exc}") from exc
    torch.set_num_threads(1)
    t_all = _timed()
    timing: dict[str, Any] = {}
    train_worlds = [build_world(w) for w in train_seeds]
    train_world = train_worlds[0]
    world = train_worlds[train_seeds.index(world_seed)] if world_seed in train_seeds else build_world(world_seed)

    t = _timed()
    data = merge_data([collect_data(w, st, seed, cache_dir=work, progress=progress) for w in train_worlds], train_seeds)
    timing["data"] = _since(t) | {"from_cache": data["info"]["from_cache"]}
    t = _timed()
    policy, predictor, model_info = train_models(data, st, seed, cache_dir=work, progress=progress)
    timing["models"] = _since(t) | {"from_cache": model_info["from_cache"]}
    save_model(policy, out / "policy_bc.sarpmodel")
    save_model(predictor, out / "collision_predictor.sarpmodel")

    expert_h = data["expert"]["sim_seconds"] / 3600.0
    wander_h = data["wander"]["sim_seconds"] / 3600.0
    policies: dict[str, nn.Module] = {"original": policy}
    repair_info: dict[str, Any] = {}
    onpolicy, onpolicy_info = None, None
    if any(m != "original" and st.methods[m].repair_set in ("expert+onpolicy", "onpolicy") for m in methods):
        t = _timed()
        progress_line(f"rolling out the original policy on {st.onpolicy_tasks} training tasks (on-policy repair states) ...",
                  progress)
        onpolicy, onpolicy_info = _onpolicy_multi(train_worlds, policy, st, seed)
        timing["onpolicy_states"] = _since(t)
    for m in methods:
        if m == "original":
            continue
        t = _timed()
        repaired, info = repair_method(m, st.methods[m], policy, predictor, data["expert"], st, seed, onpolicy=onpolicy,
                                       cache_dir=work, progress=progress)
        timing[f"repair_{m}"] = _since(t) | {"from_cache": info["from_cache"]}
        policies[m] = repaired
        repair_info[m] = info
        save_model(repaired, out / f"repaired_{m}.sarpmodel")

    tasks = world.sample_tasks(st.n_test, eval_seed)
    table: dict[str, Any] = {}
    arrays: dict[str, Any] = {}
    for m, pol in policies.items():
        t = _timed()
        progress_line(f"[{m}] closed-loop evaluation on {st.n_test} test trajectories (eval seed {eval_seed}) ...", progress)
        row, arr = evaluate_policy(world, pol, tasks, st, expert_h if m == "original" else expert_h + wander_h,
                                   seed=eval_seed, reference=policy)
        table[m], arrays[m] = row, arr
        timing[f"evaluate_{m}"] = _since(t)
        progress_line(f"[{m}] GR {row['GR']:.1f}%  E {row['E']:.2f}%", progress)

    certification: dict[str, Any] = {}
    if st.certify_states > 0:
        spec = load_spec(str(spec_path(SPEC_FILES["collision"])))
        h0 = model_hash(policy)
        for m, pol in policies.items():
            states = arrays[m]["states"]
            if states.shape[0] == 0:
                continue
            if m != "original" and model_hash(pol) == h0 and "original" in certification:
                # repair returned the original weights (nothing to repair): same policy, same test states
                certification[m] = dict(certification["original"]) | {"same_policy_as": "original"}
                continue
            t = _timed()
            progress_line(f"[{m}] certification ...", progress)
            certification[m] = certify_policy(spec, pol, predictor, states, st, seed, progress=progress)
            timing[f"certify_{m}"] = _since(t)

    acc = model_info["predictor_accuracy"]["holdout"]
    collision_model = {
        "accuracy": acc["accuracy"],
        "balanced_accuracy": acc["balanced_accuracy"],
        "holdout": acc,
        "in_sample": {k: model_info["predictor_accuracy"][k] for k in ("wander_in_sample", "expert_in_sample")},
        "label": model_info["collision_label"]["definition"],
        "label_k": st.label_k,
        "positive_pct": model_info["collision_label"]["positive_pct"],
        "architecture": "16 -> 128 ReLU -> 2, softmax (p_no_collision, p_collision)",
        "training": {k: v for k, v in model_info["predictor_training"].items() if k != "holdout"},
    }
    sweep = None
    sp = accuracy_sweep_path()
    if sp.is_file():
        try:
            sweep = json.loads(sp.read_text()) | {"source": "benchmarks/results/bench_nav_accuracy.json"}
        except (OSError, ValueError):
            sweep = None
    baseline_block = None
    if baselines:
        from sarpdsl.casestudies.navigation.saferl.runs import DEMO_CONFIG, QUICK_CONFIG, run_baselines

        t = _timed()
        progress_line("safe-RL baselines (short runs: PPO-Lagrangian, DDPG+SL; sparse and dense reward) ...", progress)
        baseline_block = run_baselines(world, tasks, st, eval_seed, data["wander"], QUICK_CONFIG if quick else DEMO_CONFIG,
                                       (seed,), progress=progress)
        baseline_block["source"] = "this run (sarp demo navigation --baselines)"
        timing["baselines"] = _since(t)
    else:
        bp = saferl_results_path()
        if bp.is_file():
            try:
                baseline_block = json.loads(bp.read_text()) | {"source": "benchmarks/results/bench_saferl.json"}
            except (OSError, ValueError):
                baseline_block = None
    timing["total"] = _since(t_all)
    timing["load_avg"] = list(__import__("os").getloadavg())
    config = {
        "seed": seed, "eval_seed": eval_seed, "world_seed": world_seed,
        "train_world_seed": train_seeds[0] if len(train_seeds) == 1 else train_seeds,
        "quick": quick, "methods": list(methods), "baselines": baselines, "settings": st.to_json(),
        "collision_distance_m": COLLISION_DISTANCE,
        "world": world.describe(),
        "train_world": train_world.describe() if len(train_worlds) == 1 else [w.describe() for w in train_worlds],
    }
    report: dict[str, Any] = {
        "format": REPORT_FORMAT,
        "version": 1,
        "table": table,
        "collision_model": collision_model,
        "policy_model": {k: v for k, v in model_info["policy_training"].items()},
        "data": data["info"],
        "repair": repair_info,
        "onpolicy_repair_states": onpolicy_info,
        "certification": certification,
        "accuracy_sweep": sweep,
        "baselines": baseline_block,
        "tasks": {"n": st.n_test, "eval_seed": eval_seed, "starts": tasks["starts"], "goals": tasks["goals"]},
        "timing": timing,
        "config": config,
        "provenance": provenance(config),
    }
    write_report(out, report, world, arrays)
    return report
