"""The twin's settings, declared once (issue 22; see :mod:`workbench.settings`).

:class:`TwinSettings`: the hybrid model's regression (seed Eqs. 1-6). Its defaults are the seed's
§3.3 settings (n_w = 30, n2 = 2, n3 = 30, λ = 0.01, f0 = 1) in the product's feature unit (mm: see
``docs/develop.md``, "The twin's feature unit"). The §3.1 study's own (n_w = 20, n3 = 20) are
``workbench.twin.sec31.SEC31_TWIN``.
"""

from __future__ import annotations

from workbench.settings import setting, settings

#: mm per unit of the regression's features, by ``feature_unit``
FEATURE_UNITS = {"mm": 1.0, "m": 1e3}


@settings
class TwinSettings:
    """The hybrid model's settings (units: the regression's features in ``feature_unit``)."""

    n_w: int = setting(30, "window: the samples the twin predicts and then learns at a time (the closed loop's committed window)", min=1)
    n2: int = setting(2, "past steps of x̂ in the features, plus the current one (the seed's 2; at most 1000)", min=0, max=1000)
    n3: int = setting(30, "past steps of e and ẽ in the features (at most 1000: RLS's P has (n2 + 2 n3 + 2)² entries, 32 MB there)", min=1, max=1000)
    ridge_lambda: float = setting(0.01, "ridge λ of the initialization", min=1e-12)
    forgetting: float = setting(1.0, "RLS forgetting factor f0", min=0.5, max=1.0)
    feed_harmonics: bool = setting(False, "feed-proportional harmonic features at the internal model's frequencies, (F / 30 mm/s) sin and cos of ωi t (issue 37: the cutting force's harmonics grow with the feed, which the LP can then trade against them; without an internal model, as in air or with spindle_harmonics = [], no effect; it slows the plans where they predict an excess); false: the seed's twin")
    friction_feature: bool = setting(False, "a Coulomb friction feature, tanh(v̂ / 1 mm/s) of the physics prediction's axis velocity (issue 37: the e lags can only extrapolate friction once it has shown, at the start of a motion and at each reversal); false: the seed's twin")
    feature_unit: str = setting("mm", "the length unit of the twin's regression (\"m\": the seed's SI; the ridge λ, the bias column and P weigh the position features differently in each)", choices=tuple(FEATURE_UNITS))


#: the product's twin settings
TWIN = TwinSettings()


@settings
class LpfbsSettings:
    """Limited-preview filtered B-splines (``workbench.twin.lpfbs``): the pre-compensated command of one axis."""

    degree: int = setting(5, "B-spline degree of the command", min=1, max=9)
    knot_spacing: int = setting(8, "samples between the command's knots", min=1)
    window: int = setting(30, "the committed window (samples)", min=1)
    ridge: float = setting(1e-9, "ridge of the normal equations, relative to their scale", min=0.0)


#: the product's LPFBS
LPFBS = LpfbsSettings()
