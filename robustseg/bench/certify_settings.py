"""The bench's ``certify`` table: the settings of its ``certified`` family.

In a TOML config::

    certify = { sigma = 0.25, n0 = 100, n = 1000, alpha = 0.001, radii = [0.0, 0.12, 0.25, 0.5] }

adds one ``certified`` cell per training and ``sigma`` (``sigma`` may be a list), certified
by ``segcertify`` (:mod:`robustseg.certify.segcertify`) at every radius of ``radii``
(the columns). Every key is optional: ``sigma`` 0.25, ``n0`` 100, ``n`` 1000, ``alpha``
0.001, ``radii`` ``[0.0, 0.12, 0.25, 0.5]``, ``correction`` ``"holm"``. The samples per
forward pass and the memory budget are the bench's ``eval_batch_size`` and
``max_memory``. :func:`parse_certify` checks the table and stores it normalised (``sigma``
and ``radii`` as sorted lists without repeats).

Example:
    >>> parse_certify("certify", {"sigma": [0.5, 0.25], "radii": 0.25})["sigma"]
    [0.25, 0.5]
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from robustseg.errors import ConfigError
from robustseg.validation import close_names

__all__ = ["CERTIFIER", "DEFAULT_CERTIFY", "parse_certify", "segcertify_args"]

#: The certifier of the bench's ``certified`` family.
CERTIFIER = "segcertify"
#: The values of the keys a ``certify`` table leaves out.
DEFAULT_CERTIFY: dict[str, Any] = {
    "sigma": [0.25],
    "n0": 100,
    "n": 1000,
    "alpha": 0.001,
    "radii": [0.0, 0.12, 0.25, 0.5],
    "correction": "holm",
}
#: Keys that belong elsewhere in the config, with where.
_ELSEWHERE = {
    "batch_size": "the bench's `eval_batch_size` sets the noisy samples per forward pass",
    "max_memory": "the bench's `max_memory` is the budget of certification too",
    "seed": "the bench's `seed` seeds the noise",
}


def _numbers(name: str, value: Any) -> list[Any]:
    values = value if isinstance(value, (list, tuple)) else [value]
    if not values:
        raise ConfigError(f"Expected `{name}` to list at least one number, but got []")
    for item in values:
        if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
            raise ConfigError(f"Expected each of `{name}` to be a finite number, but got {item!r}")
    return list(values)


def _sigmas(name: str, value: Any) -> list[float]:
    sigmas = _numbers(name, value)
    bad = [s for s in sigmas if s <= 0]
    if bad:
        raise ConfigError(
            f"Expected `{name}` to be a float > 0 (or a list of them), but got {bad[0]!r}",
            hint="sigma is the noise's standard deviation in pixel space [0, 1], e.g. 0.25",
        )
    return sorted({float(s) for s in sigmas})


def _radii(name: str, value: Any) -> list[float]:
    radii = _numbers(name, value)
    bad = [r for r in radii if r < 0]
    if bad:
        raise ConfigError(
            f"Expected `{name}` to list L2 radii >= 0, but got {bad[0]!r}",
            hint="radius 0 certifies the smoothed model's class itself",
        )
    return sorted({float(r) for r in radii})


def _count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"Expected `{name}` to be an int >= 1, but got {value!r}")
    return value


def _alpha(name: str, value: Any) -> float:
    number = not isinstance(value, bool) and isinstance(value, (int, float))
    if not number or not 0.0 < float(value) < 1.0:
        raise ConfigError(
            f"Expected `{name}` to be a float in (0, 1), but got {value!r}",
            hint="alpha is the family-wise error of an image's certificate, e.g. 0.001",
        )
    return float(value)


def _correction(name: str, value: Any) -> str:
    from robustseg.certify.stats import CORRECTIONS

    if value not in CORRECTIONS:
        close = close_names(str(value), list(CORRECTIONS), n=1)
        more = f" Did you mean '{close[0]}'?" if close else ""
        raise ConfigError(
            f"Expected `{name}` to be one of {', '.join(CORRECTIONS)}, but got {value!r}.{more}"
        )
    return str(value)


_CHECKS = {
    "sigma": _sigmas,
    "n0": _count,
    "n": _count,
    "alpha": _alpha,
    "radii": _radii,
    "correction": _correction,
}


def parse_certify(name: str, value: Any) -> dict[str, Any]:
    """``certify``: a table of the keys of :data:`DEFAULT_CERTIFY`, checked and normalised
    (the keys it leaves out get their defaults).

    Raises:
        ConfigError: not a table, an unknown key (with the closest), or a bad value: one
            message naming ``certify.<key>`` and the value.
    """
    if not isinstance(value, Mapping):
        raise ConfigError(
            f"Expected `{name}` to be a table, but got {value!r}",
            hint="e.g. certify = { sigma = 0.25, n0 = 100, n = 1000, alpha = 0.001, "
            "radii = [0.0, 0.25] }",
        )
    out = dict(DEFAULT_CERTIFY)
    for key, item in value.items():
        where = f"{name}.{key}"
        if key in _ELSEWHERE:
            raise ConfigError(f"Unknown key `{where}`: {_ELSEWHERE[key]}")
        if key not in _CHECKS:
            close = close_names(str(key), list(_CHECKS), n=1)
            more = f" Did you mean `{name}.{close[0]}`?" if close else ""
            raise ConfigError(
                f"Unknown key `{where}`.{more}", hint=f"`{name}` takes {', '.join(_CHECKS)}"
            )
        out[key] = _CHECKS[key](where, item)
    return out


def segcertify_args(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The ``segcertify`` arguments of a parsed table but ``sigma`` (a cell's column)."""
    return {k: settings[k] for k in ("n0", "n", "alpha", "correction")}
