"""The identification stage's settings, declared once (issue 22; see :mod:`workbench.settings`).

:class:`IdentifySettings`: how an axis model Ĝ(z) is identified from a test log (``identify_axis``,
the ``axis_model`` step, ``workbench identify``). The defaults fit the seed's Eq. 16 orders over the
band its swept-sine test excites.
"""

from __future__ import annotations

from workbench.settings import setting, settings


@settings
class IdentifySettings:
    """The identification of one axis."""

    orders: tuple = setting((3, 4), "numerator and denominator orders [nb, na] in z (Eq. 16 is [3, 4])", kind="int[2]", min=0, max=20)
    band_hz: tuple = setting((2.0, 200.0), "the fitted band [lo, hi]", kind="float[2]", unit="Hz", min=0.0)
    segment_s: float = setting(4.0, "Welch segment length (frequency resolution 1/segment_s)", unit="s", min=0.01)
    overlap: float = setting(0.5, "Welch segment overlap, as a fraction", min=0.0, max=0.95)
    window: str = setting("hann", "Welch window (any scipy.signal window name)")
    min_coherence: float = setting(0.8, "points with a lower coherence are left out of the fit", min=0.0, max=0.999)
    weighting: str = setting("auto", "weights of the FRF fit: coherence (even relative error where coherent), inverse-variance (favours the cleanest points), standard-error (maximum likelihood, for a feed-chirp test's FRF, which carries its standard error); auto: standard-error when the FRF has one, else coherence", choices=("auto", "coherence", "inverse-variance", "standard-error"))
    method: str = setting("auto", "final model: sampled-data refinement when it applies (auto), forced (sampled), or the FRF fit (frf)", choices=("auto", "sampled", "frf"))
    clock_drift_ppm: float = setting(None, "hold the accelerometer clock drift fixed instead of estimating it", kind="float", unit="ppm")
    encoder_resolution_mm: float = setting(1e-3, "the encoders' quantization step: their noise in the sampled-data refinement and the floor of their noise in a feed-chirp FRF", unit="mm", min=1e-9)
    max_gap_s: float = setting(0.0, "longest gap allowed in either stream", unit="s", min=0.0)
    static_gain: float = setting(None, "hold the model's static gain Ĝ(1) at this value (1: a position loop with integral action; the acceleration FRF of a plain chirp does not fix it); none: free for a plain chirp, measured by the encoders for a feed-chirp test", kind="float")


#: the product's identification
IDENTIFY = IdentifySettings()


@settings
class OrderScanSettings:
    """The FRF-fit error against model order (the ``order_scan`` step, ``workbench identify --scan``)."""

    max_order: int = setting(8, "fit orders (n-1, n) and (n, n) for n = 1 .. max_order", min=1, max=16)


#: the product's order scan
ORDER_SCAN = OrderScanSettings()
