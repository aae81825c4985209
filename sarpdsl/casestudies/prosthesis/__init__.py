"""The lower-leg prosthesis case study on real walking-gait data (the paper's real-world case).

Modules, in pipeline order (each imports only the ones before it; none imports this package's
``__init__`` names back, so there is no import cycle):

* `data`: the walks, H = 10 / Q = 30 windows, the train holdout, warps, sensor noise, certify boxes;
* `settings`: the three cases (spec files, observation) and how each is repaired and certified;
* `models`: training the behaviour-cloning policy and the predictive model (cached by hash);
* `replay`: closed-loop replay of a walk with a PD-tracked ankle;
* `scoring`: per-window signals, the Table II row, constraint checks and witnesses through the
  predictor, E_witnessed, one split's score block and the report's digests;
* `report`: ``report.json`` and the self-contained ``report.html``;
* `case`: `run_case` (repair, with a predictor switch when the recipe names a fallback; score,
  certify, replay one case);
* `pipeline`: `run_demo` (training, every case in worker processes, the report).

The names below are re-exported so that ``from sarpdsl.casestudies import prosthesis as P;
P.run_demo(...)`` keeps working. Shared plumbing lives in `sarpdsl.casestudies.harness`.
"""

from sarpdsl.casestudies.prosthesis.case import run_case
from sarpdsl.casestudies.prosthesis.data import (
    CERTIFY_EPS_SCALE,
    CHANNELS,
    DATA_DIR,
    FORCE_CHANNELS,
    LIMB_CHANNELS,
    H,
    Observation,
    Q,
    Walk,
    Windows,
    certify_domains,
    certify_eps,
    head_walk,
    load_walk,
    load_windows,
    predictor_inputs,
    sensor_noise,
    split_holdout,
    split_tune_heldout,
    state_channels,
    state_eps,
    warp_walk,
    window_walk,
)
from sarpdsl.casestudies.prosthesis.models import (
    TrainConfig,
    policy_accuracy,
    predictor_accuracy,
    train_models,
    train_policy,
    train_predictor,
)
from sarpdsl.casestudies.prosthesis.pipeline import run_demo
from sarpdsl.casestudies.prosthesis.replay import PDGains, closed_loop_replay
from sarpdsl.casestudies.prosthesis.scoring import case_signals, signal_summary, table_row
from sarpdsl.casestudies.prosthesis.settings import (
    CASE_OBSERVATION,
    CASE_TITLES,
    CASES,
    CERTIFY_SAMPLES,
    CERTIFY_TIME,
    DEFAULT_SETTINGS,
    DEFAULT_VARIANT,
    PAPER_E,
    PAPER_SETTINGS,
    SPEC_FILES,
    VARIANT_SETTINGS,
    VARIANTS,
    CaseSettings,
    spec_path,
)

__all__ = [
    "H",
    "Q",
    "CHANNELS",
    "LIMB_CHANNELS",
    "FORCE_CHANNELS",
    "DATA_DIR",
    "Observation",
    "Walk",
    "Windows",
    "TrainConfig",
    "load_walk",
    "window_walk",
    "load_windows",
    "sensor_noise",
    "warp_walk",
    "state_channels",
    "state_eps",
    "predictor_inputs",
    "CERTIFY_EPS_SCALE",
    "certify_eps",
    "certify_domains",
    "split_holdout",
    "split_tune_heldout",
    "head_walk",
    "train_policy",
    "train_predictor",
    "train_models",
    "predictor_accuracy",
    "policy_accuracy",
    "PDGains",
    "closed_loop_replay",
    "CASES",
    "CASE_OBSERVATION",
    "CASE_TITLES",
    "SPEC_FILES",
    "PAPER_E",
    "CERTIFY_SAMPLES",
    "CERTIFY_TIME",
    "CaseSettings",
    "DEFAULT_SETTINGS",
    "PAPER_SETTINGS",
    "spec_path",
    "VARIANTS",
    "DEFAULT_VARIANT",
    "VARIANT_SETTINGS",
    "case_signals",
    "signal_summary",
    "table_row",
    "run_case",
    "run_demo",
]
