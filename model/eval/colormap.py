"""Perceptual colour maps as small tables (no matplotlib at run time), for error heatmaps.

``viridis`` and ``inferno`` (Stéfan van der Walt and Nathaniel Smith's maps, released CC0) are kept as
33 evenly spaced sRGB stops, sampled once from matplotlib's 256-entry tables; linear interpolation
between the stops stays within 2.5/255 (viridis) and 4.2/255 (inferno) of matplotlib's own lookup, which
is itself quantised to 1/256 steps. Values map to [0, 1] through (value - vmin) / (vmax - vmin),
clipped, so everything above vmax shows the top colour.

    apply(values, vmin=0, vmax=15, name="viridis") -> (..., 3) sRGB in [0, 1]
    srgb_to_linear(rgb)                              -> scene-linear (what Blender colour attributes hold)
    legend(vmin, vmax, n, name)                      -> [(value, (r, g, b)), ...] for a colour bar
"""
from __future__ import annotations

import numpy as np
from ..errors import OptionError

DEFAULT_NAME = "viridis"
DEFAULT_RANGE_CM = (0.0, 15.0)

VIRIDIS = (
    (0.2670, 0.0049, 0.3294), (0.2770, 0.0503, 0.3757), (0.2823, 0.0950, 0.4173),
    (0.2829, 0.1359, 0.4534), (0.2788, 0.1755, 0.4834), (0.2706, 0.2141, 0.5071),
    (0.2590, 0.2515, 0.5247), (0.2450, 0.2877, 0.5373), (0.2297, 0.3224, 0.5457),
    (0.2143, 0.3556, 0.5512), (0.1994, 0.3876, 0.5546), (0.1856, 0.4186, 0.5568),
    (0.1727, 0.4488, 0.5579), (0.1607, 0.4785, 0.5581), (0.1490, 0.5081, 0.5573),
    (0.1378, 0.5375, 0.5549), (0.1276, 0.5669, 0.5506), (0.1206, 0.5964, 0.5436),
    (0.1206, 0.6258, 0.5335), (0.1323, 0.6550, 0.5197), (0.1579, 0.6838, 0.5017),
    (0.1966, 0.7118, 0.4792), (0.2461, 0.7389, 0.4520), (0.3041, 0.7647, 0.4199),
    (0.3692, 0.7889, 0.3829), (0.4401, 0.8111, 0.3410), (0.5160, 0.8312, 0.2943),
    (0.5958, 0.8487, 0.2433), (0.6785, 0.8637, 0.1895), (0.7624, 0.8764, 0.1371),
    (0.8456, 0.8873, 0.0997), (0.9261, 0.8973, 0.1041), (0.9932, 0.9062, 0.1439),
)
INFERNO = (
    (0.0015, 0.0005, 0.0139), (0.0140, 0.0112, 0.0719), (0.0423, 0.0281, 0.1411),
    (0.0820, 0.0433, 0.2153), (0.1293, 0.0473, 0.2908), (0.1834, 0.0403, 0.3550),
    (0.2383, 0.0366, 0.3964), (0.2908, 0.0456, 0.4186), (0.3415, 0.0623, 0.4294),
    (0.3915, 0.0809, 0.4331), (0.4412, 0.0993, 0.4316), (0.4910, 0.1172, 0.4256),
    (0.5409, 0.1347, 0.4151), (0.5907, 0.1526, 0.4003), (0.6401, 0.1714, 0.3811),
    (0.6887, 0.1922, 0.3576), (0.7357, 0.2159, 0.3302), (0.7805, 0.2433, 0.2995),
    (0.8224, 0.2752, 0.2661), (0.8605, 0.3119, 0.2306), (0.8943, 0.3534, 0.1936),
    (0.9232, 0.3994, 0.1552), (0.9470, 0.4492, 0.1153), (0.9654, 0.5022, 0.0739),
    (0.9784, 0.5579, 0.0349), (0.9860, 0.6158, 0.0256), (0.9879, 0.6753, 0.0653),
    (0.9841, 0.7361, 0.1295), (0.9746, 0.7977, 0.2063), (0.9606, 0.8591, 0.2980),
    (0.9476, 0.9174, 0.4107), (0.9545, 0.9659, 0.5404), (0.9884, 0.9984, 0.6449),
)
MAPS: dict[str, tuple[tuple[float, float, float], ...]] = {"viridis": VIRIDIS, "inferno": INFERNO}


def table(name: str = DEFAULT_NAME) -> np.ndarray:
    """(K, 3) sRGB stops of a named map (ValueError for an unknown name)."""
    try:
        return np.asarray(MAPS[name.lower()], dtype=np.float64)
    except KeyError:
        raise OptionError(f"unknown colour map {name!r} (choose from {', '.join(MAPS)})") from None


def normalise(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Values -> [0, 1] by the range, clipped; NaN counts as the bottom."""
    if not vmax > vmin:
        raise OptionError(f"colour range needs max > min, got {vmin} .. {vmax}")
    t = (np.asarray(values, dtype=np.float64) - vmin) / (vmax - vmin)
    return np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)


def apply(values: np.ndarray, vmin: float = DEFAULT_RANGE_CM[0], vmax: float = DEFAULT_RANGE_CM[1],
          name: str = DEFAULT_NAME) -> np.ndarray:
    """Values (any shape) -> sRGB colours (..., 3) in [0, 1], interpolated linearly between stops."""
    stops = table(name)
    t = normalise(values, vmin, vmax)
    pos = t * (len(stops) - 1)
    i0 = np.minimum(np.floor(pos).astype(np.int64), len(stops) - 2)
    w = (pos - i0)[..., None]
    return stops[i0] * (1.0 - w) + stops[i0 + 1] * w


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """The sRGB transfer function undone (IEC 61966-2-1), elementwise."""
    c = np.asarray(rgb, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(rgb: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_to_linear`."""
    c = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, None)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1.0 / 2.4) - 0.055)


def legend(vmin: float = DEFAULT_RANGE_CM[0], vmax: float = DEFAULT_RANGE_CM[1], n: int = 6,
           name: str = DEFAULT_NAME) -> list[tuple[float, tuple[float, float, float]]]:
    """n evenly spaced (value, sRGB colour) pairs from vmin to vmax, for a colour bar."""
    if n < 2:
        raise ValueError("a legend needs at least 2 entries")
    values = np.linspace(vmin, vmax, n)
    cols = apply(values, vmin, vmax, name)
    return [(float(v), (float(c[0]), float(c[1]), float(c[2]))) for v, c in zip(values, cols)]
