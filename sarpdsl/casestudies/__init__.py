"""Case studies built on sarpdsl: real data, trained models and end-to-end pipelines.

* `sarpdsl.casestudies.prosthesis`: the lower-leg prosthesis case on real gait data
  (the paper's real-world case study; ``sarp demo prosthesis`` runs it).
"""

__all__: list[str] = []
