"""Identification of the axis models from swept-sine FRF tests (seed §3.2, Eq. 16).

``frf`` (Welch H1/H2/coherence) -> ``tffit`` (discrete fit: SK + LM, stable poles, order scan) ->
``sampled`` (sampled-data output-error refinement) -> ``axis`` (the whole pipeline for one axis) ->
``model_io`` (model files) and ``plot`` (Bode figures).
"""

from workbench.errors import IdentificationError

__all__ = ["IdentificationError"]
