"""FIRE-VLA's knobs and the paper's defaults, written once.

Every host reads them under these names: the recipe as ``algorithm.<name>``, verl as
``algorithm.fire.<name>``. The router, the PSD term and the hooks take their defaults from
:data:`PAPER`, so a default changed here changes everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

#: Which groups get PSD (Eq. 4 and its controls): ``unresolved``, the paper's gate; ``valid``, every
#: group with at least ``route_min_valid`` valid answers; ``random``, as many groups as the gate
#: routes in that batch, drawn at random among those valid ones (a control for *which* groups).
ROUTES = ("unresolved", "valid", "random")


@dataclass(frozen=True)
class FireSettings:
    route: str = "unresolved"  # ROUTES; the paper's is Eq. 4's unresolved-failure gate
    route_quantile: float = 0.3  # Eq. 4: q of the batch percentiles of group mean and std
    route_min_valid: float = 0.5  # Eq. 4: a routed group has at least this valid fraction
    top_k: int = 16  # Eq. 6: teacher tokens kept per answer token (+ a residual bucket)
    jsd_beta: float = 0.5  # Eq. 6: M = beta P_S + (1 - beta) P_T
    jsd_cap: float = 0.05  # Eq. 6: per-token cap of the JSD (nats)
    psd_lambda: float = 0.1  # Eq. 8: weight of the PSD term
    adv_eps: float = 1e-6  # Eq. 2: added to the group std (outside the square root)

    def __post_init__(self) -> None:
        if self.route not in ROUTES:
            raise ValueError(f"route: expected one of {', '.join(ROUTES)}, got {self.route!r}")
        check_range("route_quantile", self.route_quantile, 0.0, 1.0)
        check_range("route_min_valid", self.route_min_valid, 0.0, 1.0)
        check_range("top_k", self.top_k, 1, integer=True)
        check_range("jsd_beta", self.jsd_beta, 0.0, 1.0, open_low=True, open_high=True)  # 0 or 1: a KL, not a JSD
        check_range("jsd_cap", self.jsd_cap, 0.0, open_low=True)
        check_range("psd_lambda", self.psd_lambda, 0.0)
        check_range("adv_eps", self.adv_eps, 0.0)

    @classmethod
    def of(cls, section: Any) -> FireSettings:
        """The knobs a config section holds under their own names (attributes or a mapping; other
        keys of the section are not read), e.g. the recipe's ``algorithm``."""
        get = section.__getitem__ if isinstance(section, Mapping) else section.__getattribute__
        return cls(**{f.name: get(f.name) for f in fields(cls)})


def check_range(
    name: str, value, low=None, high=None, *, integer: bool = False, open_low: bool = False, open_high: bool = False
) -> None:
    """One ValueError naming ``name``, its value and the allowed range (``None``: unbounded)."""
    number = not isinstance(value, bool) and isinstance(value, int if integer else (int, float))
    inside = (
        number
        and math.isfinite(value)
        and (low is None or (value > low if open_low else value >= low))
        and (high is None or (value < high if open_high else value <= high))
    )
    if not inside:
        span = (
            f"{'(' if open_low else '['}{'-inf' if low is None else low}, "
            f"{'inf' if high is None else high}{')' if open_high or high is None else ']'}"
        )
        raise ValueError(f"{name}: expected {'an integer' if integer else 'a number'} in {span}, got {value!r}")


#: The paper's settings (Sec. 3.3-3.4, App. B).
PAPER = FireSettings()
