"""Case studies built on sarpdsl: real data, trained models and end-to-end pipelines.

* `sarpdsl.casestudies.prosthesis`: the lower-leg prosthesis case on real gait data
  (the paper's real-world case study; ``sarp demo prosthesis`` runs it), one module per stage;
* `sarpdsl.casestudies.harness`: what the case studies share (progress, timing, model cache,
  seeded MLP fitting, certificate digests, report skeleton).
"""

__all__: list[str] = []
